"""The benchmark's method registry: each method turns one prepared object into a world-space mesh.

Methods are the paper's ablation ladder (Table 3) plus the visible-only baseline:

    tsdf  visible-only TSDF fusion of the object's masked depth
    v1    the trainer on the original (incomplete) masks: no projection, no in-painting
    v2    + projected masks (in-painted depth re-projected from the sketched views)
    v3    + colour in-painting and mask refinement, single-MLP SDF
    v4    + cascaded SDF
    full  + semantic (CLIP) consistency loss; needs a CLIP model folder (--clip PATH)

and the product itself:

    o2recon  the default `o2recon run --simulate-sketch` pipeline (`pipeline.run_object`), no CLIP

Each method that reads sketches (v2 and up, o2recon) also runs as `NAME@rough` on the rough
simulated sketches (`inpaint.sketch_level=rough`); the plain names use the tidy ones. `o2recon@exact`
runs the pipeline on exact sketches (the amodal ground truth's hidden part: a careful user), the
case a sketch trim must not make worse (issue 23).

Every method of a run gets the same `UnitInputs`: the same views, the same simulated sketches
(drawn once per object with a fixed seed), the same settings. `o2recon` reads none of them: it
reloads the object from the scene and simulates its sketches itself, as `o2recon run` does (with
the in-painting's default count and seed, every suite's, they are the shared ones). `register`
adds a method (the tests use it for a fake one).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from o2recon_core.contract import MESH_PLY
from o2recon_core.errors import ConfigError
from o2recon_core.inpaint.config import SketchLevel
from o2recon_core.progress import Reporter
from o2recon_core.views import ObjectViews


@dataclass(frozen=True)
class RunSettings:
    """What the command line and the suite chose for every learned method of a run."""

    preset: str = "fast"  # TrainConfig preset
    iterations: int | None = None  # overrides the preset's iteration count (the suite's budget)
    device: str = "cpu"
    clip_path: Path | None = None
    seed: int = 0
    train_overrides: dict = field(default_factory=dict)  # dotted TrainConfig settings of the suite

    def to_json(self) -> dict:
        return {"preset": self.preset, "iterations": self.iterations, "device": self.device,
                "clip_path": None if self.clip_path is None else str(self.clip_path), "seed": self.seed,
                "train_overrides": dict(self.train_overrides)}

    @classmethod
    def from_json(cls, d: dict) -> "RunSettings":
        clip = d.get("clip_path")
        return cls(preset=d["preset"], iterations=d.get("iterations"), device=d["device"],
                   clip_path=None if clip is None else Path(clip), seed=int(d.get("seed", 0)),
                   train_overrides=dict(d.get("train_overrides", {})))


@dataclass
class UnitInputs:
    """One object as every method sees it. The prepared arrays are read on first use, so a method
    that reloads the object from the scene (`o2recon`) holds no second copy in its peak memory."""

    folder: Path  # the prepared object: views/, sketches[-LEVEL].npz, amodal.npz
    scene: Path  # the generated scene it comes from
    object_id: int
    work: Path  # the method's own folder for this object
    settings: RunSettings
    reporter: Reporter
    sketch_level: SketchLevel = "tidy"  # which of the shared simulated sketches `sketches` reads
    #: Seconds per stage, filled by the method as it runs (in-painting, training, extraction), so
    #: that a unit's time can be taken apart without a profiler.
    stage_times: dict[str, float] = field(default_factory=dict)

    @cached_property
    def views(self) -> ObjectViews:
        return ObjectViews.load(self.folder / "views")

    @cached_property
    def sketches(self) -> dict[int, np.ndarray]:
        """Frame id -> sketched (hidden-part) mask at `sketch_level`, shared by all methods."""
        with np.load(self.folder / sketch_file(self.sketch_level)) as data:
            return {int(k): data[k] for k in data.files}

    @cached_property
    def amodal(self) -> np.ndarray:
        """(N, H, W) amodal gt: the in-painting stage reports mask IoU with it, never trains on it."""
        with np.load(self.folder / "amodal.npz") as data:
            return data["amodal"]


MethodFn = Callable[[UnitInputs], Path]


def sketch_file(level: SketchLevel) -> str:
    """The prepared object's file of shared sketches at `level` (tidy keeps the original name)."""
    return "sketches.npz" if level == "tidy" else f"sketches-{level}.npz"


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    run: MethodFn  # returns the path of the world-space mesh it wrote
    needs_clip: bool = False
    details: dict = field(default_factory=dict)  # the switches, for results.json
    sketch_level: SketchLevel | None = None  # the simulated sketches it uses (None: none)


@dataclass(frozen=True)
class Variant:
    """One rung of the ablation ladder: which stage switches are on."""

    project_masks: bool
    inpaint_color: bool
    cascade: bool
    semantic: bool

    @property
    def inpaints(self) -> bool:
        return self.project_masks or self.inpaint_color


def _run_tsdf(inputs: UnitInputs) -> Path:
    from o2recon_core.fusion.tsdf import fuse_object
    from o2recon_core.mesh import export_mesh

    path = inputs.work / MESH_PLY
    export_mesh(fuse_object(inputs.views), path)
    return path


def _learned(variant: Variant) -> MethodFn:
    def run(inputs: UnitInputs) -> Path:
        from o2recon_core.benchmark.learned import reconstruct

        return reconstruct(inputs, variant)
    return run


def _run_pipeline(inputs: UnitInputs) -> Path:
    from o2recon_core.benchmark.learned import run_pipeline

    return run_pipeline(inputs)


def level_name(method: str, level: SketchLevel) -> str:
    """The name of `method` run on `level` simulated sketches (tidy: the plain name)."""
    return method if level == "tidy" else f"{method}@{level}"


def rough_name(method: str) -> str:
    """The name of `method` run on the rough simulated sketches."""
    return level_name(method, "rough")


METHODS: dict[str, Method] = {}


def register(method: Method) -> None:
    METHODS[method.name] = method


def _register_defaults() -> None:
    register(Method("tsdf", "visible-only TSDF fusion", _run_tsdf))
    ladder = [
        ("v1", "original masks only (no projection, no in-painting)", Variant(False, False, False, False)),
        ("v2", "+ projected masks", Variant(True, False, False, False)),
        ("v3", "+ colour in-painting (single-MLP SDF)", Variant(True, True, False, False)),
        ("v4", "+ cascaded SDF", Variant(True, True, True, False)),
        ("full", "+ semantic loss (CLIP)", Variant(True, True, True, True)),
    ]
    for name, summary, variant in ladder:
        for level in ("tidy", "rough") if variant.inpaints else (None,):
            register(Method(name if level in ("tidy", None) else rough_name(name),
                            summary + (" on rough sketches" if level == "rough" else ""), _learned(variant),
                            needs_clip=variant.semantic, details={**asdict(variant), "sketch_level": level},
                            sketch_level=level))
    for level in ("tidy", "rough", "exact"):
        register(Method(level_name("o2recon", level),
                        "the default `o2recon run --simulate-sketch` pipeline"
                        + (f" on {level} sketches" if level != "tidy" else ""), _run_pipeline,
                        details={"pipeline": "pipeline.run_object", "semantic": False, "sketch_level": level},
                        sketch_level=level))


_register_defaults()

DEFAULT_METHODS = ("tsdf", "v1", "v2", "v3", "v4", "full", *map(rough_name, ("v2", "v3", "v4", "full")))


def get_methods(names: list[str] | tuple[str, ...]) -> list[Method]:
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method(s) {', '.join(unknown)}; choose from: {', '.join(METHODS)}")
    return [METHODS[n] for n in dict.fromkeys(names)]


def not_run_reason(method: Method, settings: RunSettings) -> str | None:
    """Why a method cannot run with these settings (None: it can)."""
    if method.needs_clip and settings.clip_path is None:
        return "not run (no CLIP model)"
    return None

