"""The learned methods v1..full: in-painting stage (per variant) -> trainer -> mesh extraction.

The iteration budget of a suite is applied with `train.config.schedule_for`, which scales every
iteration-counted setting of the preset's schedule, so a short run keeps the preset's shape:
the cascade's fine block still trains for the second half, the semantic step still starts
after a fifth of the run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from o2recon_core.benchmark.methods import RunSettings, UnitInputs, Variant
from o2recon_core.train.config import TrainConfig, make_config, schedule_for


def train_config(variant: Variant, settings: RunSettings) -> TrainConfig:
    overrides: dict[str, Any] = {}
    if settings.iterations is not None:
        overrides.update(schedule_for(settings.preset, settings.iterations))
    overrides.update(settings.train_overrides)
    overrides.update({
        "field.sdf.cascade": variant.cascade, "device": settings.device, "seed": settings.seed,
        "semantic.clip_path": str(settings.clip_path) if variant.semantic else None,
    })
    return make_config(settings.preset, overrides)


def reconstruct(inputs: UnitInputs, variant: Variant) -> Path:
    """One object through the variant's stages; returns the world-space mesh."""
    from o2recon_core.inpaint.config import InpaintConfig
    from o2recon_core.inpaint.stage import run_inpaint_stage
    from o2recon_core.train.extract import extract_mesh
    from o2recon_core.train.trainer import Trainer

    settings, views = inputs.settings, inputs.views
    if variant.inpaints:
        config = InpaintConfig(seed=settings.seed, sketch_views=max(1, len(inputs.sketches)),
                               project_masks=variant.project_masks, inpaint_color=variant.inpaint_color)
        views = run_inpaint_stage(views, inputs.sketches, inputs.work, config, inputs.reporter,
                                  amodal=inputs.amodal)
    else:
        views.save(inputs.work)
    result = Trainer(views, train_config(variant, settings), inputs.work, inputs.reporter).train()
    inputs.reporter.log(f"trained {result.iteration} iterations in {result.seconds:.0f} s")
    return extract_mesh(inputs.work, inputs.work / "mesh.ply", device=settings.device,
                        reporter=inputs.reporter, views=views)
