"""The benchmark's method registry: each method turns one prepared object into a world-space mesh.

Methods are the paper's ablation ladder (Table 3) plus the visible-only baseline:

    tsdf  visible-only TSDF fusion of the object's masked depth
    v1    the trainer on the original (incomplete) masks: no projection, no in-painting
    v2    + projected masks (in-painted depth re-projected from the sketched views)
    v3    + colour in-painting and mask refinement, single-MLP SDF
    v4    + cascaded SDF
    full  + semantic (CLIP) consistency loss; needs a CLIP model folder (--clip PATH)

and the product itself:

    o2recon  the default `o2recon run --simulate-sketch` pipeline (`run.object.run_object`), no CLIP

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
from pathlib import Path
from typing import Callable

from o2recon_core.benchmark.inputs import RunSettings, UnitInputs, Variant
from o2recon_core.contract import MESH_PLY
from o2recon_core.errors import ConfigError
from o2recon_core.inpaint.config import SketchLevel


MethodFn = Callable[[UnitInputs], Path]


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    run: MethodFn  # returns the path of the world-space mesh it wrote
    needs_clip: bool = False
    details: dict = field(default_factory=dict)  # the switches, for results.json
    sketch_level: SketchLevel | None = None  # the simulated sketches it uses (None: none)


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
                        details={"pipeline": "run.object.run_object", "semantic": False, "sketch_level": level},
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

