"""What the trainer's loop calls at defined points, as in nerfstudio's training callbacks.

The loop (`trainer.Trainer`) draws a batch, renders, sums the loss terms, steps the optimiser,
logs and checkpoints; everything that changes how an iteration runs over the schedule is a
callback here, called in the order the trainer lists them:

    before_step(trainer)    before the batch is drawn: the cascade's stage, the learning rate
    losses(trainer)         after the batch's own terms, before the backward pass: the CLIP step
    during(trainer)         a context around the whole loop: SIGINT/SIGTERM handling

Hooks run in a fixed order and draw from the trainer's generators in that order, so a resumed
run still continues bit for bit.
"""

from __future__ import annotations

import math
import signal
import threading
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np
import torch

from o2recon_core.progress import Reporter
from o2recon_core.render import RenderResult

if TYPE_CHECKING:
    from o2recon_core.config import Config
    from o2recon_core.train.trainer import Trainer


def learning_rate(cfg: Config, iteration: int) -> float:
    """Linear warm-up, then x`step_gamma` every `step_every` (the paper) or cosine (the release)."""
    s = cfg.schedule
    if s.warmup_iters > 0 and iteration < s.warmup_iters:
        return s.lr * (iteration + 1) / s.warmup_iters
    if s.decay == "step":
        return s.lr * s.step_gamma ** (iteration // max(1, s.step_every))
    progress = (iteration - s.warmup_iters) / max(1, s.iters - s.warmup_iters)
    return s.lr * ((math.cos(math.pi * min(1.0, progress)) + 1.0) * 0.5 * (1 - s.cosine_min) + s.cosine_min)


def stage_at(cfg: Config, iteration: int) -> int:
    return 2 if cfg.field.sdf.cascade and iteration >= cfg.schedule.stage1_iters else 1


class TrainingCallback:
    """A hook of the training loop; each point does nothing unless a callback overrides it."""

    def before_step(self, trainer: Trainer) -> None:
        pass

    def losses(self, trainer: Trainer) -> dict[str, torch.Tensor]:
        return {}

    @contextmanager
    def during(self, trainer: Trainer) -> Iterator[None]:
        yield


class StageSwitch(TrainingCallback):
    """The cascade's coarse block alone until `schedule.stage1_iters`, then the fine block too."""

    def before_step(self, trainer: Trainer) -> None:
        trainer.field.sdf.set_stage(stage_at(trainer.config, trainer.iteration))


class LearningRateSchedule(TrainingCallback):
    """The schedule's learning rate, times each optimiser group's own scale (the feature grid's)."""

    def __init__(self, scales: list[float]) -> None:
        self.scales = scales

    def before_step(self, trainer: Trainer) -> None:
        lr = learning_rate(trainer.config, trainer.iteration)
        for group, scale in zip(trainer.optimizer.param_groups, self.scales):
            group["lr"] = lr * scale


class StopOnSignals(TrainingCallback):
    """While training, SIGINT/SIGTERM only set `trainer.stop_requested`: the loop saves and stops
    cleanly. Outside the main thread (where signals cannot be handled) it does nothing."""

    @contextmanager
    def during(self, trainer: Trainer) -> Iterator[None]:
        trainer.stop_requested = False
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: object) -> None:
            trainer.stop_requested = True

        previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


class SemanticStep(TrainingCallback):
    """The CLIP step: a novel view's colour and normal images against the reference view and the
    label's text (paper eq. L_se, `semantic.SemanticTargets`). Exists only with a CLIP model."""

    def __init__(self, trainer: Trainer) -> None:
        from o2recon_core.train import semantic

        self.trainer = trainer
        cfg = trainer.config.semantic
        views = trainer.views
        self.clip = semantic.ClipBackend.from_pretrained(Path(cfg.clip_path), trainer.device)
        self.targets = semantic.SemanticTargets.build(self.clip, views, trainer.sampler.normals,
                                                      trainer.sampler.normal_valid)
        self.poses_norm = views.poses_normalized()
        self.up_norm = views.directions_to_normalized(views.up)  # +z in the canonical object frame
        r = trainer.config.renderer
        # the views are normalised to the updated masks' bounding sphere: its cube is the object's box
        self.corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * r.radius
        self.radius = r.radius
        # a novel view has no observed depth to guide samples: stratified ones only, no up-sampling
        self.renderer = replace(trainer.renderer, n_samples=cfg.n_samples, n_importance=0, up_sample_steps=0,
                                n_depth_samples=0)

    @classmethod
    def create(cls, trainer: Trainer, reporter: Reporter) -> "SemanticStep | None":
        cfg = trainer.config.semantic
        if not cfg.clip_path or cfg.weight <= 0:
            reporter.log("semantic loss off (no CLIP model given; use --clip PATH)")
            return None
        step = cls(trainer)
        reporter.log(f"semantic loss on from iteration {cfg.start}, every {cfg.every}; prompt "
                     f"{step.targets.prompt!r}, reference view: frame "
                     f"{trainer.views.frame_ids[step.targets.reference_index]}")
        return step

    def due(self, iteration: int) -> bool:
        cfg = self.trainer.config.semantic
        return iteration >= cfg.start and (iteration - cfg.start) % max(1, cfg.every) == 0

    def losses(self, trainer: Trainer) -> dict[str, torch.Tensor]:
        if not self.due(trainer.iteration):
            return {}
        return {"semantic": trainer.config.semantic.weight * self.loss()}

    def loss(self) -> torch.Tensor:
        from o2recon_core.train.novel_views import render_novel_view, sample_novel_pose

        t = self.trainer
        cfg = t.config.semantic
        pose = sample_novel_pose(t.rng, self.poses_norm, self.radius, up=self.up_norm)

        def render_rays(origins: torch.Tensor, dirs: torch.Tensor) -> RenderResult:
            return self.renderer.render(t.field, origins, dirs, generator=t.generator)

        color, normal = render_novel_view(render_rays, pose, t.views.intrinsics, self.corners, cfg.scale,
                                          cfg.size, t.device)
        return self.targets.loss(self.clip, color, normal)
