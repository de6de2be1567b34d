"""The learned methods: v1..full (in-painting stage per variant -> trainer -> mesh extraction)
and `o2recon` (the default `o2recon run` pipeline, `pipeline.run_object`).

The iteration budget of a suite is applied with `train.config.schedule_for`, which scales every
iteration-counted setting of the preset's schedule, so a short run keeps the preset's shape:
the cascade's fine block still trains for the second half, the semantic step still starts
after a fifth of the run. Without a budget (the fidelity suite) the preset runs as it is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from o2recon_core.benchmark.methods import RunSettings, UnitInputs, Variant
from o2recon_core.contract import MESH_PLY
from o2recon_core.inpaint.config import SketchLevel
from o2recon_core.progress import timed
from o2recon_core.train.config import TrainConfig, make_config, schedule_for


def _config(settings: RunSettings, switches: dict[str, Any]) -> TrainConfig:
    """The run's preset at its budget, then the suite's settings, then the method's `switches`."""
    overrides: dict[str, Any] = {}
    if settings.iterations is not None:
        overrides.update(schedule_for(settings.preset, settings.iterations))
    overrides.update(settings.train_overrides)
    overrides.update(switches)
    return make_config(settings.preset, overrides)


def train_config(variant: Variant, settings: RunSettings) -> TrainConfig:
    return _config(settings, {
        "field.sdf.cascade": variant.cascade, "device": settings.device, "seed": settings.seed,
        "semantic.clip_path": str(settings.clip_path) if variant.semantic else None,
    })


def pipeline_config(settings: RunSettings, sketch_level: SketchLevel = "tidy") -> TrainConfig:
    """What `o2recon run --simulate-sketch LEVEL --preset P [--iters N] [--set K=V ...] --device D`
    runs with: the in-painting's defaults, no CLIP (so no semantic loss), the cascade."""
    return _config(settings, {"device": settings.device, "inpaint.device": settings.device,
                              "inpaint.sketch_level": sketch_level})


def reconstruct(inputs: UnitInputs, variant: Variant) -> Path:
    """One object through the variant's stages; returns the world-space mesh."""
    from o2recon_core.inpaint.config import InpaintConfig
    from o2recon_core.inpaint.stage import run_inpaint_stage
    from o2recon_core.train.extract import extract_mesh
    from o2recon_core.train.trainer import Trainer

    settings, views = inputs.settings, inputs.views
    with timed(inputs.stage_times, "inpaint_s"):
        if variant.inpaints:
            config = InpaintConfig(seed=settings.seed, sketch_views=max(1, len(inputs.sketches)),
                                   project_masks=variant.project_masks, inpaint_color=variant.inpaint_color)
            views = run_inpaint_stage(views, inputs.sketches, inputs.work, config, inputs.reporter,
                                      amodal=inputs.amodal)
        else:
            views.save(inputs.work)
    with timed(inputs.stage_times, "train_s"):
        # force: the runner runs a unit again only when its earlier result is stale or failed
        result = Trainer(views, train_config(variant, settings), inputs.work, inputs.reporter).train(force=True)
    inputs.reporter.log(f"trained {result.iteration} iterations in {result.seconds:.0f} s")
    with timed(inputs.stage_times, "extract_s"):
        mesh = extract_mesh(inputs.work, inputs.work / MESH_PLY, device=settings.device,
                            reporter=inputs.reporter, views=views)
    return mesh


def run_pipeline(inputs: UnitInputs) -> Path:
    """`o2recon run SCENE --object ID --simulate-sketch` through the code `o2recon run` calls: views
    reloaded from the scene, sketches simulated, in-painting, training, default extraction. Its
    own TSDF baseline and scoring are off: `tsdf` is a method and the runner scores every mesh."""
    from o2recon_core.errors import O2ReconError
    from o2recon_core.pipeline import RunOptions, run_object

    config = pipeline_config(inputs.settings, inputs.sketch_level)
    summary = run_object(inputs.scene, inputs.object_id, inputs.work, config,
                         RunOptions(simulate_sketch=True, baseline=False, metrics=False, force=True), inputs.reporter)
    if summary.get("interrupted"):
        raise O2ReconError(f"training stopped at iteration {summary['iterations']}")
    inputs.stage_times.update(summary["timings"])
    inputs.reporter.log(f"trained {summary['iterations']} iterations; stages "
                        + ", ".join(f"{k} {v:.0f}" for k, v in summary["timings"].items()))
    return Path(summary["mesh"])
