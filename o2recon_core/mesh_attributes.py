"""What a completed mesh says about itself: which vertices were seen, and how sure the rest is.

Two per-vertex attributes (`trimesh.Trimesh.vertex_attributes`, written by the PLY exporter as
named vertex properties, by the GLB exporter as `_observed` / `_confidence`; the room contract,
docs/meshes.md):

- `observed` (uint8): 1 where a camera saw the vertex (`mesh.observed_vertices`), 0 where the
  completion made it up;
- `confidence` (float32, 0..1): 1 on observed vertices; on completed ones
  ``exp(-d / CONFIDENCE_LENGTH_M)`` with ``d`` the distance to the nearest observed vertex. It
  says how far the completion reaches from data, not how wrong it is: on the demo cabinet the
  completed vertices' error did not grow with that distance (docs/meshes.md).

A TSDF mesh or the room's background is all data: `mark_observed` gives 1 and 1 everywhere.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from o2recon_core.errors import O2ReconError

OBSERVED = "observed"
CONFIDENCE = "confidence"
#: Distance from the nearest observed vertex at which a completed vertex's confidence is 1/e.
CONFIDENCE_LENGTH_M = 0.10


def completion_confidence(vertices: np.ndarray, observed: np.ndarray,
                          length_m: float = CONFIDENCE_LENGTH_M) -> np.ndarray:
    """Per-vertex confidence (float32): 1 where `observed`, else decaying with the distance to the
    nearest observed vertex; 0 everywhere off the data when nothing was observed."""
    observed = np.asarray(observed, dtype=bool)
    confidence = observed.astype(np.float32)
    if observed.any() and not observed.all():
        d, _ = cKDTree(np.asarray(vertices)[observed]).query(np.asarray(vertices)[~observed], workers=-1)
        confidence[~observed] = np.exp(-d / length_m).astype(np.float32)
    return confidence


def label_observation(mesh: trimesh.Trimesh, observed: np.ndarray) -> trimesh.Trimesh:
    """Copy of `mesh` carrying `observed` (bool per vertex) and its `completion_confidence`."""
    observed = np.asarray(observed, dtype=bool)
    if observed.shape != (len(mesh.vertices),):
        raise ValueError(f"need one observed flag per vertex ({len(mesh.vertices)}), got {observed.shape}")
    out = mesh.copy()
    out.vertex_attributes[OBSERVED] = observed.astype(np.uint8)
    out.vertex_attributes[CONFIDENCE] = completion_confidence(mesh.vertices, observed)
    return out


def mark_observed(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Copy of `mesh` with every vertex observed (a fusion of sensor depth: all of it is data)."""
    return label_observation(mesh, np.ones(len(mesh.vertices), dtype=bool))


def has_observation(mesh: trimesh.Trimesh) -> bool:
    return OBSERVED in mesh.vertex_attributes and CONFIDENCE in mesh.vertex_attributes


def observation_shares(mesh: trimesh.Trimesh) -> dict[str, float]:
    """{"observed_share", "completed_share", "mean_confidence"} of the surface: each vertex weighs
    a third of its faces' area, so that the shares do not move when decimation leaves more
    vertices on detailed (often seen) parts than on flat ones. A mesh without the attributes
    counts as all observed."""
    if not has_observation(mesh) or len(mesh.faces) == 0:
        return {"observed_share": 1.0, "completed_share": 0.0, "mean_confidence": 1.0}
    weight = np.bincount(np.asarray(mesh.faces).ravel(), weights=np.repeat(np.asarray(mesh.area_faces) / 3.0, 3),
                         minlength=len(mesh.vertices))
    weight = weight / max(weight.sum(), 1e-300)
    observed = float(np.sum(weight * (np.asarray(mesh.vertex_attributes[OBSERVED]) > 0)))
    return {"observed_share": observed, "completed_share": 1.0 - observed,
            "mean_confidence": float(np.sum(weight * np.asarray(mesh.vertex_attributes[CONFIDENCE])))}


def read_geometry(path: Path, what: str = "mesh") -> trimesh.Trimesh | trimesh.PointCloud | trimesh.Scene:
    """What trimesh reads from `path` (vertex order as stored); a missing or malformed file is one
    error naming it and `what` was expected there."""
    if not path.is_file():
        raise O2ReconError(f"{path}: no such {what} file")
    try:
        return trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise O2ReconError(f"{path}: unreadable {what} ({type(exc).__name__}: {exc})") from exc


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """A mesh file as one `Trimesh` (vertex order as stored), with `observed` / `confidence` back
    in `vertex_attributes` where a PLY carries them."""
    path = Path(path)
    loaded = read_geometry(path)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise O2ReconError(f"{path}: not a triangle mesh")
    raw = (loaded.metadata.get("_ply_raw") or {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names and len(raw) == len(loaded.vertices):
        for name in (OBSERVED, CONFIDENCE):
            if name in raw.dtype.names:
                loaded.vertex_attributes[name] = np.asarray(raw[name], dtype=np.uint8 if name == OBSERVED
                                                            else np.float32)
    return loaded
