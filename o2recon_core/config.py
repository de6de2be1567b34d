"""The settings tree of a whole run, above the stages; the presets `paper`, `extended` and `fast` are data.

`Config` assembles each stage's own section, every one defined next to the component it
configures (nerfstudio's pattern): `selection` (objects.ObjectSelection, the frames of an
object's views), `inpaint` (inpaint/config.py), the reconstruction's `field`, `renderer`,
`rays`, `loss`, `priors`, `schedule`, `semantic` (train/config.py) with the training-wide
settings as plain fields, `extract` (train/config.py) and `fusion` (fusion/config.py). Each
stage reads its own sections, so one `--set inpaint.depth_samples=4` or `--set
selection.min_frames=10` reaches a whole `o2recon run` and training ignores it.

The defaults are the `extended` preset: the paper's networks, rays and 50k-iteration budget
(the authors' release where the paper is silent) with the depth-supervised terms this project
trains with (see PRESETS for each difference from the paper). A preset is a table of dotted
overrides on top of them, and so is every `--set section.key=value` from the command line, so
`o2recon train WORK --preset fast --set renderer.n_samples=24` means what it says.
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
from o2recon_core.fusion.config import FusionConfig
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.objects import ObjectSelection
from o2recon_core.train.config import (TRAIN_RULES, ExtractConfig, FieldConfig, LossConfig, PriorConfig, RayConfig,
                                       RendererConfig, ScheduleConfig, SemanticConfig)


@dataclass
class Config:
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
    extract: ExtractConfig = _field(default_factory=ExtractConfig)  # the mesh from the trained field
    fusion: FusionConfig = _field(default_factory=FusionConfig)  # the object's TSDF volume

    def validate(self) -> None:
        """Raise ConfigError naming every setting that cannot work (a non-finite number anywhere in
        the tree, a count or size out of range, the `selection` section's own ranges): called
        before anything is written, so that a bad --set costs no file (`train/config.json`
        included). The `inpaint` section is checked by its stage (`InpaintConfig.validate`)."""
        problems = [f"{key} = {value!r} is not a finite number" for key, value in _numbers(self)
                    if isinstance(value, float) and not math.isfinite(value)]
        for key, rule, ok in TRAIN_RULES:
            value = _get(self, key)
            if not (isinstance(value, float) and not math.isfinite(value)) and not ok(value):
                problems.append(f"{key} = {value!r} must be {rule}")
        from o2recon_core.priors.shape_net import weights_path

        weights = weights_path(self.priors.shape_prior)
        if weights is not None and not weights.is_file():
            problems.append(f"priors.shape_prior = {self.priors.shape_prior!r}: no such weights file")
        if problems:
            raise ConfigError("bad setting(s): " + "; ".join(problems))
        self.selection.validate()


#: The flat root settings of earlier versions, by the key that holds each now.
RENAMED: dict[str, str] = {
    "extract_resolution": "extract.resolution", "extract_voxel_m": "extract.voxel_m",
    "extract_observed": "extract.observed", "extract_carve": "extract.carve",
    "carve_margin_m": "extract.carve_margin_m", "keep_unseen": "extract.keep_unseen",
    "fusion_voxel_m": "fusion.voxel_m", "fusion_free_space_m": "fusion.free_space_m",
    "fusion_full_weight": "fusion.full_weight",
}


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
    # and losing what the scan's frames saw through (`fit_bounds`, `extract.observed`,
    # `extract.carve`; docs/reconstruction.md).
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
        "checkpoint_every": 250, "extract.resolution": 128,
    },
}


def make_config(preset: str = "extended", overrides: dict[str, Any] | list[str] | None = None) -> Config:
    """The preset's config with `overrides` ({"a.b": value} or ["a.b=value", ...]) applied."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    cfg = Config(preset=preset)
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
        value = _get(base, key)
        if value > 0:
            out[key] = max(1, round(value * ratio))
    return out


def apply_overrides(cfg: Any, overrides: dict[str, Any] | list[str]) -> None:
    """Set dotted `section.key` settings of `cfg`; a name of earlier versions (`extract_resolution`)
    is refused naming the key that holds it now."""
    if isinstance(overrides, list):
        pairs = {}
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected key=value")
            k, v = item.split("=", 1)
            pairs[k.strip()] = v.strip()
        overrides = pairs
    for key, value in overrides.items():
        if key in RENAMED:
            raise ConfigError(f"setting {key!r} is now {RENAMED[key]!r}: --set {RENAMED[key]}={value}")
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


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain JSON values (paths as strings)."""
    return dataclasses.asdict(cfg, dict_factory=lambda items: {k: str(v) if isinstance(v, Path) else v
                                                               for k, v in items})


def config_from_dict(data: dict[str, Any]) -> Config:
    """Inverse of `config_to_dict` (JSON turns tuples into lists; they come back as tuples). The
    JSON of an earlier version's flat names is a ConfigError naming the first of them."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, d: dict[str, Any]) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[prefix + k] = v

    walk("", data)
    cfg = Config()
    apply_overrides(cfg, flat)
    return cfg
