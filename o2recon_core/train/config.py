"""Typed settings of the reconstruction stage; the presets `paper`, `extended` and `fast` are data.

The defaults are the `extended` preset: the paper's networks, rays and 50k-iteration budget
(the authors' release where the paper is silent) with the depth-supervised terms this project
trains with (see PRESETS for each difference from the paper). A preset is a table of dotted
overrides on top of them, and so is every `--set key=value` from the command line, so
`o2recon train WORK --preset fast --set renderer.n_samples=24` means what it says.
Each config builds its component (`FieldConfig.build()` -> `NeuSField`, ...).

The tree also holds the in-painting stage's settings (`inpaint`, an `InpaintConfig`) and the
frame selection's (`selection`, an `objects.ObjectSelection`), so one `--set inpaint.depth_samples=4`
or `--set selection.min_frames=10` reaches a whole `o2recon run`; training itself ignores them.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from dataclasses import field as _field
from pathlib import Path
from typing import Any, Literal

from o2recon_core.errors import ConfigError
from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.encoding import PositionalEncoding
from o2recon_core.field.grid import FeatureGrid
from o2recon_core.field.model import NeuSField, SingleVariance
from o2recon_core.field.sdf import CascadedSDF, PlainSDF
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.objects import ObjectSelection
from o2recon_core.render import NeuSRenderer


@dataclass
class SDFConfig:
    cascade: bool = True  # False: the ablation's single MLP
    coarse_freqs: int = 3  # 0.5x NeuS's 6 bands
    # the cascade's fine block reads a 6-band encoding (the paper: no detail under ~1/5 of the
    # object's radius) or a multi-resolution feature grid (field/grid.py)
    fine: Literal["mlp", "grid"] = "mlp"
    fine_freqs: int = 6
    grid_levels: int = 6
    grid_min_res: int = 16  # vertices per axis over [-1, 1]; 128: ~1 cm cells on a 60 cm-radius chair
    grid_max_res: int = 128
    grid_features: int = 2  # per level; the default grid is 5.9 M parameters (23 MB)
    hidden: int = 64
    coarse_layers: int = 4
    coarse_skip: tuple[int, ...] = (3,)
    fine_layers: int = 2
    feature_dims: int = 64
    init_radius: float = 0.5
    weight_norm: bool = True
    # the single MLP; NeuS's own is 6 bands, 8 x 256 (~16x the cascade's cost per point)
    plain_freqs: int = 6
    plain_hidden: int = 256
    plain_layers: int = 8
    plain_skip: tuple[int, ...] = (4,)


@dataclass
class FieldConfig:
    sdf: SDFConfig = _field(default_factory=SDFConfig)
    color_hidden: int = 64
    color_layers: int = 2
    view_freqs: int = 4
    variance_init: float = 0.3
    gradient: Literal["autograd", "finite_difference"] = "autograd"
    fd_eps: float = 5e-3  # finite-difference step (normalised units)
    grid_lr_scale: float = 10.0  # the feature grid's learning rate relative to the schedule's

    def build(self) -> NeuSField:
        s = self.sdf
        if s.cascade:
            fine = (FeatureGrid(s.grid_levels, s.grid_min_res, s.grid_max_res, s.grid_features) if s.fine == "grid"
                    else PositionalEncoding(s.fine_freqs))
            sdf = CascadedSDF(s.coarse_freqs, fine, s.hidden, s.coarse_layers, tuple(s.coarse_skip),
                              s.fine_layers, s.feature_dims, s.init_radius, s.weight_norm)
        elif s.fine == "grid":
            raise ConfigError("field.sdf.fine=grid is the cascade's fine block; it needs field.sdf.cascade=true")
        else:
            sdf = PlainSDF(s.plain_freqs, s.plain_hidden, s.plain_layers, tuple(s.plain_skip), s.feature_dims,
                           s.init_radius, s.weight_norm)
        color = ColorNetwork(s.feature_dims, self.color_hidden, self.color_layers, self.view_freqs, s.weight_norm)
        return NeuSField(sdf, color, SingleVariance(self.variance_init), self.gradient, self.fd_eps)


@dataclass
class RendererConfig:
    n_samples: int = 64
    n_importance: int = 64
    up_sample_steps: int = 4
    n_depth_samples: int = 0  # depth-guided samples where the object's own depth is observed
    depth_band: float = 0.1
    radius: float = 1.0

    def build(self, perturb: bool = True) -> NeuSRenderer:
        return NeuSRenderer(self.n_samples, self.n_importance, self.up_sample_steps, self.n_depth_samples,
                            self.depth_band, self.radius, perturb)


@dataclass
class RayConfig:
    rays_per_iter: int = 512  # from one image
    mask_fraction: float = 0.5  # share drawn inside the updated mask; the rest uniform


@dataclass
class LossConfig:
    color: float = 1.0
    silhouette: float = 5.0
    eikonal: float = 0.1
    depth: float = 1.0
    sdf: float = 1.0
    free_space: float = 1.0
    normal: float = 1.0
    normal_warmup: int = 20000  # linear ramp of the normal weight (the release's; the paper has none)
    # without --normal-model the normal term's targets are normals from the sensor depth (and the
    # in-painting's level-range depth); the paper predicts them from the in-painted colour (SNU).
    # False: without a normal model there is no normal term
    depth_normals: bool = True
    truncation: float = 0.16  # normalised units
    free_space_all_rays: bool = True  # free space in front of every observed depth, not only the object's
    # observed-space SDF targets: the fused TSDF of the visible masks at every sample (train/observed.py);
    # not in the paper (0 = off)
    observed_sdf: float = 0.0
    # shape priors for what nobody saw (o2recon_core/priors/; settings under `priors`), not in the paper:
    # a confident vertical mirror plane's SDF and colour symmetry, and support on the floor (0 = off).
    # Off by default until the fidelity ablation shows they pay (docs/reconstruction.md, "Priors");
    # the ablation ran them at 1.0 / 0.5 / 1.0
    symmetry: float = 0.0
    symmetry_color: float = 0.0
    support: float = 0.0


@dataclass
class PriorConfig:
    """How the priors find their evidence (their weights are `loss.symmetry*`, `loss.support`)."""

    symmetry_min_confidence: float = 0.85  # share of reflected points the views allow
    symmetry_min_support: float = 0.3  # share landing on a visible point (both halves seen)
    symmetry_tolerance_m: float = 0.03  # "lands on a visible point"
    symmetry_color_tolerance: float = 0.08  # median per-channel L1 of supported pairs' colours
    symmetry_samples: int = 512  # point pairs per iteration, half near the visible surface
    symmetry_noise: float = 0.03  # spread of those around the visible points (normalised units)
    support_max_gap_m: float = 0.35  # a visible bottom higher above the floor stands only where the masks reach it
    support_samples: int = 1024  # candidate points per iteration, contact and below the floor each
    # planes (priors/planes.py): the visible faces continued into the hidden pixels as depth and
    # normal targets, weighted by each plane's confidence x `planes_weight`; off for an object
    # with no confident plane, or none with the object behind it. On: +0.05 F@5cm on the demo
    # cabinet, off by that evidence on a chair and a bookshelf (docs/reconstruction.md, "Planes")
    planes: bool = True
    planes_weight: float = 0.1  # the low prior weight, on the depth and the normal term alike
    plane_tolerance_m: float = 0.015  # a visible point lies on a plane
    plane_angle_deg: float = 20.0  # and its normal agrees with the plane's
    plane_min_confidence: float = 0.6  # flatness x min(1, area / 0.09 m^2)
    plane_min_area_m2: float = 0.04
    plane_grow: float = 1.0  # how far a face continues past its visible extent, in its own sizes
    plane_max_unbacked: float = 0.05  # share of a plane's hidden hits with seen-empty space behind
    # the learned shape prior (priors/learned.py, docs/shape-prior.md): a small 3D network's
    # occupancy from the object's evidence grid, as SDF targets in unseen voxels only, weighted by
    # its confidence x `shape_prior_weight`. 'off', 'on' (the shipped weights) or a weights file;
    # off for an object whose hull is less than `shape_prior_min_unknown` unseen
    shape_prior: str = "off"
    shape_prior_weight: float = 0.1
    shape_prior_min_unknown: float = 0.1
    shape_prior_samples: int = 1024  # target points per iteration


@dataclass
class ScheduleConfig:
    iters: int = 50000
    stage1_iters: int = 20000  # coarse block alone until here (cascade only)
    lr: float = 2e-4
    warmup_iters: int = 5000
    decay: Literal["step", "cosine"] = "step"  # step: the paper's x0.5 every 20k; cosine: the release
    step_every: int = 20000
    step_gamma: float = 0.5
    cosine_min: float = 0.05
    anneal_end: int = 25000  # NeuS cos-annealing


@dataclass
class SemanticConfig:
    clip_path: str | None = None  # no CLIP model: the semantic loss is off
    start: int = 10000
    every: int = 5
    weight: float = 1.0
    scale: float = 0.25  # render resolution relative to the training images
    size: int = 224
    n_samples: int = 32


@dataclass
class TrainConfig:
    preset: str = "extended"
    field: FieldConfig = _field(default_factory=FieldConfig)
    renderer: RendererConfig = _field(default_factory=RendererConfig)
    rays: RayConfig = _field(default_factory=RayConfig)
    loss: LossConfig = _field(default_factory=LossConfig)
    schedule: ScheduleConfig = _field(default_factory=ScheduleConfig)
    semantic: SemanticConfig = _field(default_factory=SemanticConfig)
    priors: PriorConfig = _field(default_factory=PriorConfig)
    inpaint: InpaintConfig = _field(default_factory=InpaintConfig)  # `o2recon run`'s in-painting stage
    selection: ObjectSelection = _field(default_factory=ObjectSelection)  # which frames an object's views use
    normal_model: str | None = None  # None: normals from the sensor depth
    fit_bounds: bool = True  # re-normalise to the updated masks' bounding sphere (train/bounds.py)
    seed: int = 0
    device: str = "cpu"
    checkpoint_every: int = 1000
    log_every: int = 10
    extract_resolution: int = 512  # marching-cubes samples along the bounding cube's side, about
    # at least (on the fusion's lattice: the nearest whole fraction of its voxel), and enough that
    # a voxel is at most this in the world: at 128 samples a 2.4 m bookshelf's cube had 1.85 cm
    # voxels, and its shelves' visible faces fell out of 2 cm (train/extract.py)
    extract_voxel_m: float = 0.01
    # the mesh keeps the fused depth where the object's own depth saw the surface (fusion/blend.py)
    extract_observed: bool = True
    fusion_voxel_m: float = 0.01  # the object's TSDF (observed SDF targets, extraction); truncation 4 voxels
    fusion_free_space_m: float = 0.15  # how far in front of the seen surface extraction knows space is empty
    # frames that must have seen a voxel for extraction to take the fused distance outright
    # (fewer share it with the field in proportion; fusion/blend.py). One look of the sensor is
    # closer than the field: at 3, the visible legs of a chair seen by 1-2 frames went to the
    # field and recall@2cm fell below TSDF's (docs/reconstruction.md)
    fusion_full_weight: float = 1.0
    # no surface where two of the scan's frames saw through (fusion/carve.py), beyond this margin
    # plus the sensor's noise; False keeps the field's level set there
    extract_carve: bool = True
    carve_margin_m: float = 0.02
    keep_unseen: bool = False  # keep faces no training camera sees

    def validate(self) -> None:
        """Raise ConfigError naming every setting that cannot work (a non-finite number anywhere in
        the tree, a count or size out of range, the `selection` section's own ranges): called
        before anything is written, so that a bad --set costs no file (`train/config.json`
        included). The `inpaint` section is checked by its stage (`InpaintConfig.validate`)."""
        problems = [f"{key} = {value!r} is not a finite number" for key, value in _numbers(self)
                    if isinstance(value, float) and not math.isfinite(value)]
        for key, rule, ok in _RULES:
            value = _get(self, key)
            if not (isinstance(value, float) and not math.isfinite(value)) and not ok(value):
                problems.append(f"{key} = {value!r} must be {rule}")
        from o2recon_core.priors.learned import weights_path

        weights = weights_path(self.priors.shape_prior)
        if weights is not None and not weights.is_file():
            problems.append(f"priors.shape_prior = {self.priors.shape_prior!r}: no such weights file")
        if problems:
            raise ConfigError("bad setting(s): " + "; ".join(problems))
        self.selection.validate()


def _numbers(cfg: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every (dotted key, value) of the tree's int and float settings."""
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += _numbers(value, f"{prefix}{f.name}.")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out.append((prefix + f.name, value))
    return out


def _get(cfg: Any, key: str) -> Any:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _at_least(n: float) -> tuple[str, Any]:
    return f">= {n:g}", lambda v: v >= n


_POSITIVE = ("> 0", lambda v: v > 0)
_FRACTION = ("in [0, 1]", lambda v: 0 <= v <= 1)
_OPEN_FRACTION = ("in (0, 1]", lambda v: 0 < v <= 1)

#: The ranges the training settings need (the inpaint and selection sections check their own).
_RULES: tuple[tuple[str, str, Any], ...] = tuple((key, *rule) for key, rule in (
    ("field.sdf.coarse_freqs", _at_least(0)), ("field.sdf.fine_freqs", _at_least(0)),
    ("field.sdf.grid_levels", _at_least(1)), ("field.sdf.grid_min_res", _at_least(2)),
    ("field.sdf.grid_max_res", _at_least(2)), ("field.sdf.grid_features", _at_least(1)),
    ("field.sdf.hidden", _at_least(1)), ("field.sdf.coarse_layers", _at_least(1)),
    ("field.sdf.fine_layers", _at_least(1)), ("field.sdf.feature_dims", _at_least(1)),
    ("field.sdf.init_radius", _POSITIVE), ("field.sdf.plain_freqs", _at_least(0)),
    ("field.sdf.plain_hidden", _at_least(1)), ("field.sdf.plain_layers", _at_least(1)),
    ("field.color_hidden", _at_least(1)), ("field.color_layers", _at_least(1)), ("field.view_freqs", _at_least(0)),
    ("field.variance_init", _POSITIVE), ("field.fd_eps", _POSITIVE), ("field.grid_lr_scale", _POSITIVE),
    ("renderer.n_samples", _at_least(1)), ("renderer.n_importance", _at_least(0)),
    ("renderer.up_sample_steps", _at_least(0)), ("renderer.n_depth_samples", _at_least(0)),
    ("renderer.depth_band", _POSITIVE), ("renderer.radius", _POSITIVE),
    ("rays.rays_per_iter", _at_least(1)), ("rays.mask_fraction", _FRACTION),
    *((f"loss.{name}", _at_least(0)) for name in ("color", "silhouette", "eikonal", "depth", "sdf", "free_space",
                                                 "normal", "normal_warmup", "observed_sdf", "symmetry",
                                                 "symmetry_color", "support")),
    ("loss.truncation", _POSITIVE),
    ("priors.symmetry_min_confidence", _FRACTION), ("priors.symmetry_min_support", _FRACTION),
    ("priors.symmetry_tolerance_m", _POSITIVE), ("priors.symmetry_color_tolerance", _POSITIVE),
    ("priors.symmetry_samples", _at_least(1)), ("priors.symmetry_noise", _at_least(0)),
    ("priors.support_max_gap_m", _at_least(0)), ("priors.support_samples", _at_least(1)),
    ("priors.shape_prior_weight", _at_least(0)), ("priors.shape_prior_min_unknown", _FRACTION),
    ("priors.shape_prior_samples", _at_least(1)),
    ("schedule.iters", _at_least(0)), ("schedule.stage1_iters", _at_least(0)), ("schedule.lr", _POSITIVE),
    ("schedule.warmup_iters", _at_least(0)), ("schedule.step_every", _at_least(1)),
    ("schedule.step_gamma", _OPEN_FRACTION), ("schedule.cosine_min", _FRACTION), ("schedule.anneal_end", _at_least(0)),
    ("semantic.start", _at_least(0)), ("semantic.every", _at_least(1)), ("semantic.weight", _at_least(0)),
    ("semantic.scale", _OPEN_FRACTION), ("semantic.size", _at_least(1)), ("semantic.n_samples", _at_least(1)),
    ("checkpoint_every", _at_least(0)), ("log_every", _at_least(1)), ("extract_resolution", _at_least(2)),
    ("extract_voxel_m", _POSITIVE), ("fusion_voxel_m", _POSITIVE), ("fusion_free_space_m", _at_least(0)),
    ("fusion_full_weight", _POSITIVE), ("carve_margin_m", _at_least(0)),
))


PRESETS: dict[str, dict[str, Any]] = {
    # The paper's losses and schedule exactly (Sec. "Loss Functions" and the implementation
    # details): colour L1, normal, depth L1, eikonal, silhouette BCE (+ the semantic loss with a
    # CLIP model) at 1, 1, 1, 0.1, 5 (1); Adam at 2e-4 halved every 20k, no warm-up; the coarse
    # block alone to 20k of 50k; semantic from 10k, every 5th. The normal term's targets are a
    # learned estimator's (--normal-model; the paper uses SNU on the in-painted colour): without
    # one it is off. Kept from the release where the paper is silent: 64 + 64 importance samples
    # per ray (the paper says 64 points), NeuS's cos-annealing to 25k. Not the paper's either,
    # and kept because they are not losses or schedule: the z-depth depth loss (the release
    # compares ray distance with z-depth), the depth test of the mask projection, re-fitting the
    # bounding sphere to the updated masks, the mesh keeping the fused depth where it was seen
    # and losing what the scan's frames saw through (`fit_bounds`, `extract_observed`,
    # `extract_carve`; docs/reconstruction.md).
    "paper": {
        "loss.sdf": 0.0, "loss.free_space": 0.0, "loss.normal_warmup": 0, "loss.depth_normals": False,
        "schedule.warmup_iters": 0,
    },
    # The defaults: the paper's budget with what this project adds to its losses and schedule,
    # all of it the release's or depth-based: an SDF band term and a free-space term from the
    # sensor depth (truncation 0.16, weight 1 each; free space in front of every observed depth,
    # the occluder's too), the release's 5k-iteration learning-rate warm-up and 20k-iteration
    # ramp of the normal weight, and normals from the sensor depth when no normal model is given.
    "extended": {},
    # `extended` at ~1/400 of the paper's field evaluations: fewer rays, samples concentrated at the observed
    # depth, a short schedule with a larger learning rate. Autograd gradients: on CPU the
    # tetrahedral finite differences measured 2x slower for these small MLPs (bench_train.py).
    "fast": {
        "rays.rays_per_iter": 192,
        "renderer.n_samples": 8, "renderer.n_depth_samples": 12, "renderer.n_importance": 8,
        "renderer.up_sample_steps": 1,
        "schedule.iters": 2000, "schedule.stage1_iters": 1000, "schedule.lr": 1e-3,
        "schedule.warmup_iters": 100, "schedule.step_every": 800, "schedule.anneal_end": 500,
        "loss.normal_warmup": 400,
        "semantic.start": 400, "semantic.every": 5,
        "checkpoint_every": 250, "extract_resolution": 128,
    },
}


def make_config(preset: str = "extended", overrides: dict[str, Any] | list[str] | None = None) -> TrainConfig:
    """The preset's config with `overrides` ({"a.b": value} or ["a.b=value", ...]) applied."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    cfg = TrainConfig(preset=preset)
    apply_overrides(cfg, PRESETS[preset])
    apply_overrides(cfg, overrides or {})
    return cfg


#: Settings counted in iterations: `schedule_for` scales them with the iteration budget.
ITERATION_KEYS = ("schedule.stage1_iters", "schedule.warmup_iters", "schedule.step_every", "schedule.anneal_end",
                  "loss.normal_warmup", "semantic.start", "checkpoint_every")


def schedule_for(preset: str, iterations: int) -> dict[str, int]:
    """Overrides giving `preset` a budget of `iterations` with the same shape: every
    iteration-counted setting scales by iterations / the preset's (the fine block still trains
    the second half of the run, the semantic step still starts after a fifth of it...)."""
    base = make_config(preset)
    ratio = iterations / base.schedule.iters
    out = {"schedule.iters": int(iterations)}
    for key in ITERATION_KEYS:
        section, name = key.split(".") if "." in key else (None, key)
        value = getattr(getattr(base, section) if section else base, name)
        if value > 0:
            out[key] = max(1, round(value * ratio))
    return out


def apply_overrides(cfg: Any, overrides: dict[str, Any] | list[str]) -> None:
    if isinstance(overrides, list):
        pairs = {}
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected key=value")
            k, v = item.split("=", 1)
            pairs[k.strip()] = v.strip()
        overrides = pairs
    for key, value in overrides.items():
        *path, name = key.split(".")
        target = cfg
        for part in path:
            if not dataclasses.is_dataclass(target) or not hasattr(target, part):
                raise ConfigError(f"unknown setting {key!r}")
            target = getattr(target, part)
        fields = {f.name: f for f in dataclasses.fields(target)} if dataclasses.is_dataclass(target) else {}
        if name not in fields or dataclasses.is_dataclass(getattr(target, name)):
            raise ConfigError(f"unknown setting {key!r}")
        hint = typing.get_type_hints(type(target))[name]
        setattr(target, name, _coerce(key, value, hint))


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Turn a command-line string (or a Python value) into the field's declared type."""
    args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if type(None) in args:  # Optional[...]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "")):
            return None
        hint = next(a for a in args if a is not type(None))
        args, origin = typing.get_args(hint), typing.get_origin(hint)
    try:
        if origin is Literal:
            if value not in args:
                raise ValueError(f"expected one of {args}")
            return value
        if origin is tuple:
            items = value.split(",") if isinstance(value, str) else list(value)
            return tuple(int(i) for i in items if str(i).strip() != "")
        if hint is bool:
            if isinstance(value, str):
                if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError("expected true or false")
                return value.lower() in ("1", "true", "yes")
            return bool(value)
        if hint is int:
            number = float(value) if isinstance(value, str) else value
            if isinstance(number, float) and not number.is_integer():  # inf and nan too
                raise ValueError("expected a whole number")
            return int(number)
        if hint is float:
            number = float(value)
            if not math.isfinite(number):
                raise ValueError("expected a finite number")
            return number
        if hint is Path:
            return Path(value)
        return str(value)
    except ValueError as exc:
        raise ConfigError(f"setting {key}={value!r}: {exc}") from exc


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """Plain JSON values (paths as strings)."""
    return dataclasses.asdict(cfg, dict_factory=lambda items: {k: str(v) if isinstance(v, Path) else v
                                                               for k, v in items})


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Inverse of `config_to_dict` (JSON turns tuples into lists; they come back as tuples)."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, d: dict[str, Any]) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[prefix + k] = v

    walk("", data)
    cfg = TrainConfig()
    apply_overrides(cfg, flat)
    return cfg
