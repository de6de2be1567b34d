"""Training data for the learned shape prior: generated scenes -> (evidence, occupancy) pairs.

Each object of a generated scene that passes the frame selection goes through the same steps
as `o2recon run --simulate-sketch` up to training (`pipeline.prepare_views`: views, simulated
tidy sketches, the classical in-painting stage), then the trainer's own bounding sphere
(`fit_bounding_sphere`); its evidence is `shape_grid.evidence_grid` of those views (the
function the prior runs at training time) and its target the share of each voxel inside the
scene's `gt/complete` mesh, in the same normalised frame.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from o2recon_core.errors import O2ReconError
from o2recon_core.priors.shape_grid import RESOLUTION, evidence_grid, occupancy_grid
from o2recon_core.train.bounds import fit_bounding_sphere
from o2recon_core.views import ObjectViews


@dataclass
class ShapeSample:
    """One object's grids and where it came from."""

    evidence: np.ndarray  # (4, R, R, R) float32
    occupancy: np.ndarray  # (R, R, R) float32: share of each voxel inside the complete mesh
    seed: int
    object_id: int
    label: str
    variant: str


def complete_occupancy(views: ObjectViews, mesh_path: Path, resolution: int = RESOLUTION) -> np.ndarray:
    """The ground-truth mesh's occupancy on the evidence grid of `views` (normalised frame)."""
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    return occupancy_grid(views.to_normalized(mesh.vertices), mesh.faces, resolution)


def scene_samples(scene_path: Path, seed: int, resolution: int = RESOLUTION) -> list[ShapeSample]:
    """Every object of the generated scene at `scene_path` that the pipeline can reconstruct."""
    from o2recon_core.objects import list_objects
    from o2recon_core.run.object import RunOptions, prepare_views
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.groundtruth import complete_mesh_path
    from o2recon_core.config import Config

    scene = open_scene(scene_path)
    meta = {o["id"]: o for o in json.loads((Path(scene_path) / "scene_meta.json").read_text())["objects"]}
    config = Config()
    out = []
    for summary in list_objects(scene, config.selection):
        mesh = complete_mesh_path(scene, summary.id)
        if summary.rule is None or mesh is None or summary.id not in meta:
            continue
        work = Path(tempfile.mkdtemp(prefix="shape-prior-"))
        try:
            views = prepare_views(scene, summary.id, work, RunOptions(simulate_sketch=True), config.inpaint,
                                  config.selection)
        except O2ReconError:
            continue  # an object the pipeline refuses is no sample
        finally:
            shutil.rmtree(work, ignore_errors=True)
        views = fit_bounding_sphere(views)
        out.append(ShapeSample(evidence_grid(views, resolution), complete_occupancy(views, mesh, resolution), seed,
                               summary.id, meta[summary.id].get("category", meta[summary.id]["label"]), meta[summary.id].get("variant", "")))
    return out


def save_samples(path: Path, samples: list[ShapeSample]) -> None:
    """One compressed npz per scene: the grids stacked (evidence as uint8, occupancy as float16),
    the provenance as arrays; a scene with no sample gets empty arrays."""
    from o2recon_core.fileio import save_npz

    R = RESOLUTION
    evidence = [s.evidence for s in samples] or [np.zeros((0, 4, R, R, R))]
    occupancy = [s.occupancy for s in samples] or [np.zeros((0, R, R, R))]
    stack = np.stack if samples else np.concatenate
    save_npz(path, evidence=stack(evidence).astype(np.uint8), occupancy=stack(occupancy).astype(np.float16),
             seed=np.array([s.seed for s in samples], np.int64), object_id=np.array([s.object_id for s in samples]),
             label=np.array([s.label for s in samples], dtype=str),
             variant=np.array([s.variant for s in samples], dtype=str))
