"""The learned methods: v1..full (the variant's in-painting of the shared prepared views, then
training and extraction) and `o2recon` (the default `o2recon run` pipeline, `run.object.run_object`);
both through the stage functions of `o2recon_core/run/object.py`.

The iteration budget of a suite is applied with `config.schedule_for`, which scales every
iteration-counted setting of the preset's schedule, so a short run keeps the preset's shape:
the cascade's fine block still trains for the second half, the semantic step still starts
after a fifth of the run. Without a budget (the fidelity suite) the preset runs as it is.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from o2recon_core.benchmark.inputs import RunSettings, UnitInputs, Variant
from o2recon_core.config import Config, make_config, schedule_for
from o2recon_core.errors import O2ReconError
from o2recon_core.inpaint.config import InpaintConfig, SketchLevel


def _config(settings: RunSettings, switches: dict[str, Any]) -> Config:
    """The run's preset at its budget, then the suite's settings, then the method's `switches`."""
    overrides: dict[str, Any] = {}
    if settings.iterations is not None:
        overrides.update(schedule_for(settings.preset, settings.iterations))
    overrides.update(settings.train_overrides)
    overrides.update(switches)
    return make_config(settings.preset, overrides)


def train_config(variant: Variant, settings: RunSettings) -> Config:
    return _config(settings, {
        "field.sdf.cascade": variant.cascade, "device": settings.device, "seed": settings.seed,
        "semantic.clip_path": str(settings.clip_path) if variant.semantic else None,
    })


def pipeline_config(settings: RunSettings, sketch_level: SketchLevel = "tidy") -> Config:
    """What `o2recon run --simulate-sketch LEVEL --preset P [--iters N] [--set K=V ...] --device D`
    runs with: the in-painting's defaults, no CLIP (so no semantic loss), the cascade."""
    return _config(settings, {"device": settings.device, "inpaint.device": settings.device,
                              "inpaint.sketch_level": sketch_level})


def reconstruct(inputs: UnitInputs, variant: Variant) -> Path:
    """One object through the variant's stages; returns the world-space mesh. Forced: the runner
    runs a unit again only when its earlier result is stale or failed."""
    from o2recon_core.run.object import complete_views

    settings = inputs.settings
    config = train_config(variant, settings)
    if variant.inpaints:
        config = replace(config, inpaint=InpaintConfig(seed=settings.seed, sketch_views=max(1, len(inputs.sketches)),
                                                       project_masks=variant.project_masks,
                                                       inpaint_color=variant.inpaint_color))
        summary = complete_views(inputs.views, inputs.sketches, inputs.work, config, inputs.reporter,
                                 inputs.stage_times, amodal=inputs.amodal, force=True)
    else:  # v1: the views as seen
        summary = complete_views(inputs.views, {}, inputs.work, config, inputs.reporter, inputs.stage_times,
                                 inpaint=False, force=True)
    return _mesh(summary, inputs)


def _mesh(summary: dict[str, Any], inputs: UnitInputs) -> Path:
    """The mesh of a finished run's summary; a training stopped early fails the unit."""
    if summary.get("interrupted"):
        raise O2ReconError(f"training stopped at iteration {summary['iterations']}")
    inputs.reporter.log(f"trained {summary['iterations']} iterations; stages "
                        + ", ".join(f"{k} {v:.0f}" for k, v in inputs.stage_times.items()))
    return Path(summary["mesh"])


def run_pipeline(inputs: UnitInputs) -> Path:
    """`o2recon run SCENE --object ID --simulate-sketch` through the code `o2recon run` calls: views
    reloaded from the scene, sketches simulated, in-painting, training, default extraction. Its
    own TSDF baseline and scoring are off: `tsdf` is a method and the runner scores every mesh."""
    from o2recon_core.run.object import RunOptions, run_object

    config = pipeline_config(inputs.settings, inputs.sketch_level)
    summary = run_object(inputs.scene, inputs.object_id, inputs.work, config,
                         RunOptions(simulate_sketch=True, baseline=False, metrics=False, force=True), inputs.reporter)
    if not summary.get("interrupted"):
        inputs.stage_times.update(summary["timings"])
    return _mesh(summary, inputs)
