"""The reconstruction loop: losses, checkpoints, resume, progress.

One iteration = one ray batch from one image (plus, every `semantic.every` iterations after
`semantic.start` and only with a CLIP model, a CLIP-supervised novel view). What changes over
the schedule is the callbacks' (`callbacks.py`): the cascade's stage switch, the learning rate,
the semantic step, and signal handling, under which Ctrl-C and SIGTERM finish the current
iteration, save a checkpoint and then stop. All state that decides the next iteration (field,
Adam, the numpy and torch generators, the iteration) lives in the checkpoint (`checkpoint.py`),
so stopping and resuming gives the same result as training straight through.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from o2recon_core.config import Config, config_to_dict
from o2recon_core.contract import TRAIN_DIR, checkpoint_path
from o2recon_core.errors import ConfigError
from o2recon_core.field.grid import param_groups
from o2recon_core.field.model import NeuSField
from o2recon_core.fileio import write_json
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.render import RenderResult
from o2recon_core.train import losses as L
from o2recon_core.train.bounds import fit_bounding_sphere
from o2recon_core.train.callbacks import LearningRateSchedule, SemanticStep, StageSwitch, StopOnSignals, TrainingCallback
from o2recon_core.train.checkpoint import TrainingParts, refuse_to_start_over, resume_checkpoint, save_checkpoint
from o2recon_core.train.observed import ObservedSDF
from o2recon_core.train.prior_terms import ShapePriors
from o2recon_core.train.rays import RayBatch, RaySampler
from o2recon_core.views import ObjectViews
from o2recon_core.workfolder import claim_work_folder

CONFIG_JSON = "config.json"


def resolve_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: no CUDA device is available here; use --device cpu")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise ConfigError(f"--device {name}: expected cpu or cuda[:N]")
    return torch.device(name)


@dataclass
class TrainResult:
    iteration: int
    seconds: float
    checkpoint: Path
    losses: dict[str, float] = field(default_factory=dict)
    interrupted: bool = False


class Trainer:
    """Trains one object's field from its `ObjectViews`; writes `work/train/`."""

    def __init__(self, views: ObjectViews, config: Config, work: Path, reporter: Reporter = QUIET,
                 normal_prior: object | None = None) -> None:
        config.validate()  # before anything is built or written
        self.config, self.work, self.reporter = config, Path(work), reporter
        self.views = fit_bounding_sphere(views) if config.fit_bounds else views
        if config.fit_bounds:
            reporter.log(f"bounding sphere: radius {self.views.scale:.3f} m "
                         f"({self.views.scale / views.scale:.2f}x the visible part's)")
        self.device = resolve_device(config.device)
        torch.manual_seed(config.seed)
        self.field: NeuSField = config.field.build().to(self.device)
        self.renderer = config.renderer.build(perturb=True)
        groups = param_groups(self.field, config.field.grid_lr_scale)
        self.optimizer = torch.optim.Adam([group for group, _ in groups], lr=config.schedule.lr)
        self.rng = np.random.default_rng(config.seed)
        self.generator = torch.Generator(self.device).manual_seed(config.seed)
        self.iteration = 0
        normals, valid = self._normal_prior(normal_prior)
        self.normal_weight = config.loss.normal if normals is not None else 0.0
        self.priors = ShapePriors.create(self.views, config, self.work, self.device, reporter)
        self.sampler = RaySampler(self.views, config.rays, normals, valid, self.priors.hidden)
        self.observed = (ObservedSDF.fuse(self.views, config.fusion.voxel_m, self.device)
                         if config.loss.observed_sdf > 0 else None)
        self.semantic = SemanticStep.create(self, reporter)
        # in the order they are called at each point; the learning rate's scales are per optimiser group
        self.callbacks: list[TrainingCallback] = [
            StageSwitch(), LearningRateSchedule([scale for _, scale in groups]),
            *([self.semantic] if self.semantic is not None else []), StopOnSignals()]
        self.stop_requested = False  # set by `StopOnSignals`

    def _normal_prior(self, prior: object | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self.config.loss.normal <= 0:
            return None, None
        if prior is None and self.config.normal_model is None and not self.config.loss.depth_normals:
            self.reporter.log("normal term off: it needs a normal model (--normal-model), "
                              "and loss.depth_normals is off")
            return None, None
        from o2recon_core.train.normals import load_normal_prior

        if prior is None:
            prior = load_normal_prior(Path(self.config.normal_model) if self.config.normal_model else None,
                                      self.device)
        normals, valid = prior.normals(self.views)  # world frame: independent of the normalisation
        self.reporter.log(f"normal prior: {getattr(prior, 'name', type(prior).__name__)}, "
                          f"{int(valid.sum())} valid pixels")
        return normals, valid

    # --- one iteration ------------------------------------------------------------------------

    def render_batch(self, batch: RayBatch) -> RenderResult:
        ratio = min(1.0, self.iteration / max(1, self.config.schedule.anneal_end))
        guide_t, guide_valid = batch.guide_t, batch.depth_valid
        if batch.plane_weight is not None:  # hidden pixels with a plane target: samples near the plane too
            planar = batch.plane_weight > 0
            guide_t = torch.where(planar, batch.plane_depth / batch.z_scale.clamp_min(1e-6), guide_t)
            guide_valid = guide_valid | planar
        return self.renderer.render(self.field, batch.origins, batch.dirs, cos_anneal_ratio=ratio,
                                    guide_t=guide_t, guide_valid=guide_valid,
                                    z_scale=batch.z_scale, generator=self.generator)

    def compute_losses(self, batch: RayBatch, out: RenderResult) -> dict[str, torch.Tensor]:
        w = self.config.loss
        hit = out.hit_index
        surface_t = batch.guide_t[hit]
        free_rays = batch.depth > 0 if w.free_space_all_rays else batch.depth_valid
        sdf_l = L.sdf_band_loss(out.sdf, out.t, surface_t, batch.depth_valid[hit], w.truncation)
        free_l = L.free_space_loss(out.sdf, out.t, surface_t, free_rays[hit], w.truncation)
        terms = {
            "color": (w.color, L.color_loss(out.color, batch.color, batch.updated)),
            "silhouette": (w.silhouette, L.silhouette_loss(out.opacity, batch.updated)),
            "eikonal": (w.eikonal, L.eikonal_loss(out.gradient)),
            "depth": (w.depth, L.depth_loss(out.depth, batch.depth, batch.depth_valid)),
            "sdf": (w.sdf, sdf_l),
            "free_space": (w.free_space, free_l),
            "normal": (self.normal_weight * L.linear_warmup(self.iteration, w.normal_warmup),
                       L.normal_loss(out.normal, batch.normal, batch.updated & batch.normal_valid)),
        }
        if self.observed is not None:
            pts = batch.origins[hit, None] + batch.dirs[hit, None] * out.t[..., None]
            target, valid = self.observed(pts.reshape(-1, 3))
            terms["observed_sdf"] = (w.observed_sdf, L.observed_sdf_loss(out.sdf.reshape(-1), target, valid))
        if batch.plane_weight is not None:
            # the planes prior: separate targets in hidden pixels, through the same depth and normal terms
            weight = self.config.priors.planes_weight
            terms["plane_depth"] = (weight, L.depth_loss(out.depth, batch.plane_depth, batch.plane_weight))
            terms["plane_normal"] = (weight, L.normal_loss(out.normal, batch.plane_normal, batch.plane_weight))
        if self.priors.shape is not None:  # the learned shape prior: SDF targets in unseen voxels
            terms["shape_prior"] = (self.config.priors.shape_prior_weight,
                                    self.priors.shape.loss(self.field, self.config.priors.shape_prior_samples,
                                                           self.generator))
        for name, value in self.priors.terms(self.field, self.config, self.generator).items():
            terms[name] = (getattr(w, name), value)
        return {k: weight * value for k, (weight, value) in terms.items() if weight > 0}

    def step(self) -> dict[str, float]:
        """One optimisation step; returns the weighted loss terms and their total."""
        for callback in self.callbacks:
            callback.before_step(self)
        batch = self.sampler.sample(self.rng, self.device)
        terms = self.compute_losses(batch, self.render_batch(batch))
        for callback in self.callbacks:
            terms.update(callback.losses(self))
        total = torch.stack(list(terms.values())).sum()
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.iteration += 1
        logged = {k: float(v.detach()) for k, v in terms.items()}
        logged["total"] = float(total.detach())
        return logged

    # --- the loop -------------------------------------------------------------------------------

    def train(self, resume: bool = False, force: bool = False) -> TrainResult:
        """Train to the schedule's end, or until SIGINT/SIGTERM; `resume` continues the work
        folder's checkpoint, `force` discards it (without either, one is refused). Claims the
        work folder meanwhile (`workfolder.claim_work_folder`)."""
        with claim_work_folder(self.work):
            return self._train(resume, force)

    def _train(self, resume: bool, force: bool) -> TrainResult:
        cfg = self.config
        ckpt = checkpoint_path(self.work)
        if resume:
            if ckpt.is_file():
                self.load_checkpoint(ckpt)
                self.reporter.log(f"resumed from {ckpt} at iteration {self.iteration}")
            else:
                self.reporter.log(f"no checkpoint at {ckpt}: starting from scratch")
        elif force:
            ckpt.unlink(missing_ok=True)  # a kill before the first new save must not resume the old one
        else:
            refuse_to_start_over(self.work)
        write_json(self.work / TRAIN_DIR / CONFIG_JSON, config_to_dict(cfg))
        total = cfg.schedule.iters
        start, logged, interrupted = time.monotonic(), {}, False
        self.reporter.progress("train", self.iteration, total)  # starts the ETA clock
        with ExitStack() as during:
            for callback in self.callbacks:
                during.enter_context(callback.during(self))
            while self.iteration < total:
                logged = self.step()
                it = self.iteration
                if it % cfg.log_every == 0 or it == total:
                    self.reporter.progress("train", it, total, logged)
                if self.stop_requested:
                    interrupted = True
                    break
                if cfg.checkpoint_every > 0 and it % cfg.checkpoint_every == 0 and it < total:
                    self.save_checkpoint(logged)
            # inside: a second signal (run-scene's SIGTERM after the Ctrl-C) must not kill the save
            self.save_checkpoint(logged)
        if interrupted:
            self.reporter.log(f"stopped at iteration {self.iteration}; checkpoint saved to {ckpt} "
                              "(continue with --resume)")
        return TrainResult(self.iteration, time.monotonic() - start, ckpt, logged, interrupted)

    # --- checkpoints ----------------------------------------------------------------------------

    def _parts(self) -> TrainingParts:
        return TrainingParts(self.field, self.optimizer, self.rng, self.generator)

    def save_checkpoint(self, losses: dict[str, float] | None = None) -> Path:
        return save_checkpoint(checkpoint_path(self.work), self._parts(), self.iteration, self.config, self.views,
                               losses)

    def load_checkpoint(self, path: Path) -> None:
        self.iteration = resume_checkpoint(path, self._parts(), self.config, self.views, self.device)
