"""Geometry metrics between a reconstruction and ground truth, as the paper reports them.

Definitions (the authors' release and vMAP): with d(p, Q) the distance from p to its nearest
neighbour in Q,
- accuracy = mean over predicted points of d(p, GT), completion = mean over GT points of
  d(g, pred), Chamfer = (accuracy + completion) / 2;
- precision@t = share of predicted points with d(p, GT) < t, recall@t = share of GT points with
  d(g, pred) < t, F@t = 2PR / (P + R). The paper's tables use F@5cm and distances in cm.

Inputs are in metres, outputs in centimetres. Meshes are compared through points sampled
uniformly on their surfaces (area-weighted), not through their vertices, so that a coarse mesh
with large flat faces is not penalised for its tessellation. Sampling density: 30 points per
cm^2 (`DENSITY`), at least `MIN_POINTS` and at most `MAX_POINTS` per surface. Two independent
samplings of the same surface at density rho are about 0.5 / sqrt(rho) apart on average:
0.09 cm at the target density and 0.2 cm for a 4 m^2 object at the cap, far below the 2 cm
threshold. Denser sampling buys nothing measurable and costs a lot (see `nearest_distances`).
Point clouds are used as they are, subsampled to `MAX_POINTS` when larger.
Sampling uses fixed seeds (one for the prediction, another for the ground truth): the same
files always give the same numbers.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from o2recon_core.errors import O2ReconError

DENSITY = 3e5  # surface samples per square metre
MIN_POINTS = 10_000
MAX_POINTS = 200_000
EXACT_WITHIN_M = 0.05  # nearest-neighbour distances are exact up to here (see nearest_distances)
COARSE_CELL_M = 0.01
THRESHOLDS_CM = (2.0, 5.0, 10.0)


def _threshold_key(threshold_cm: float) -> str:
    return f"{threshold_cm:g}"


def _warn(message: str) -> None:
    warnings.warn(message, stacklevel=3)


def require_finite_faces(mesh: trimesh.Trimesh, path: Path) -> None:
    """Refuse a mesh with a face on a NaN or infinite vertex, naming it: such a face has no area to
    sample, and the mesh would otherwise read as degenerate."""
    used = np.unique(np.asarray(mesh.faces))
    bad = used[~np.all(np.isfinite(np.asarray(mesh.vertices)[used]), axis=1)]
    if len(bad):
        raise O2ReconError(f"{path}: {len(bad)} vertex(es) of its faces are NaN or infinite (first: vertex "
                           f"{int(bad[0])}, {np.asarray(mesh.vertices)[bad[0]].tolist()}); fix or remove them")


def finite_points(points: np.ndarray, path: Path, warn: Callable[[str], None]) -> np.ndarray:
    """A cloud's finite points; the others are dropped and counted through `warn` (the rest is still
    a measurement), and a cloud with none is an error."""
    finite = np.all(np.isfinite(points), axis=1)
    dropped = int(len(points) - finite.sum())
    if not finite.any():
        raise O2ReconError(f"{path}: contains no faces and no points"
                           + (f" but {dropped} NaN or infinite one(s)" if dropped else ""))
    if dropped:
        warn(f"{path}: dropped {dropped} NaN or infinite point(s) of {len(points)}")
    return points[finite]


def load_points(path: str | Path, seed: int = 0, density: float = DENSITY,
                min_points: int = MIN_POINTS, max_points: int = MAX_POINTS,
                warn: Callable[[str], None] = _warn) -> np.ndarray:
    """Points (N, 3) from a mesh (sampled on its surface) or a point cloud (PLY/OBJ/GLB...); NaN
    vertices and points: `require_finite_faces`, `finite_points` (`warn`: a warning by default)."""
    path = Path(path)
    if not path.is_file():
        raise O2ReconError(f"{path}: no such mesh or point-cloud file")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise O2ReconError(f"{path}: unreadable mesh or point cloud ({type(exc).__name__}: {exc})") from exc
    geometries = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    meshes = [g for g in geometries if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    clouds = [np.asarray(g.vertices) for g in geometries
              if isinstance(g, trimesh.PointCloud) or (isinstance(g, trimesh.Trimesh) and len(g.faces) == 0)]
    rng = np.random.default_rng(seed)
    if meshes:
        mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
        require_finite_faces(mesh, path)
        if not mesh.area > 0:
            raise O2ReconError(f"{path}: the mesh has no surface area (all faces degenerate)")
        count = int(np.clip(mesh.area * density, min_points, max_points))
        return sample_surface(mesh, count, rng)
    points = finite_points(np.concatenate(clouds) if clouds else np.zeros((0, 3)), path, warn)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    return points


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` points uniformly on the surface: faces drawn by area, positions uniform inside them."""
    tris = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(tris), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1.0  # fold the unit square onto the triangle
    r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
    a, b, c = tris[face, 0], tris[face, 1], tris[face, 2]
    return a + r1[:, None] * (b - a) + r2[:, None] * (c - a)


def nearest_distances(query: np.ndarray, ref: np.ndarray,
                      thresholds_m: Sequence[float] = ()) -> tuple[np.ndarray, dict[float, np.ndarray]]:
    """Distance from each query point to its nearest `ref` point, and for each threshold t whether it is < t.

    A k-d tree query from a point far from a dense surface visits thousands of candidates at
    nearly the same distance (a 20 cm hole took seconds per 100k points). So the exact search
    stops at `EXACT_WITHIN_M`; points beyond it take their distance to one ref point per
    `COARSE_CELL_M` cell, an upper bound at most one cell diagonal too large (measured: 0.3 mm
    on average for points 15 cm away). The threshold tests stay exact: only points whose
    coarse distance lies within a cell diagonal above a threshold are searched again, exactly.
    """
    tree = cKDTree(ref)
    d, _ = tree.query(query, distance_upper_bound=EXACT_WITHIN_M, workers=-1)
    far = ~np.isfinite(d)
    if far.any():
        _, first = np.unique(np.floor(ref / COARSE_CELL_M).astype(np.int64), axis=0, return_index=True)
        d[far], _ = cKDTree(ref[first]).query(query[far], workers=-1)
    slack = COARSE_CELL_M * np.sqrt(3.0)
    within = {}
    for t in thresholds_m:
        hit = d < t
        unsure = np.nonzero(far & ~hit & (d < t + slack))[0]
        if len(unsure):
            exact, _ = tree.query(query[unsure], distance_upper_bound=t, workers=-1)
            hit[unsure] = exact < t
        within[t] = hit
    return d, within


def _prf(within_pred: np.ndarray, within_gt: np.ndarray) -> dict[str, float]:
    precision, recall = float(np.mean(within_pred)), float(np.mean(within_gt))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return {"fscore": fscore, "precision": precision, "recall": recall}


def score(pred_points: np.ndarray, gt_points: np.ndarray, threshold_cm: float = 5.0) -> dict:
    """Metrics between two point sets in metres; JSON-ready, distances in cm.

    Keys: `fscore`, `precision`, `recall` at `threshold_cm`; `at` = the same at 2, 5 and 10 cm
    (and at `threshold_cm`), keyed "2", "5", "10"; `accuracy_cm`, `completion_cm`, `chamfer_cm`;
    `threshold_cm`, `n_pred`, `n_gt`.
    """
    pred = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        raise O2ReconError(f"cannot score an empty point set ({len(pred)} predicted, {len(gt)} ground-truth points)")
    thresholds = sorted(set(THRESHOLDS_CM) | {float(threshold_cm)})
    d_pred, in_pred = nearest_distances(pred, gt, [t / 100.0 for t in thresholds])
    d_gt, in_gt = nearest_distances(gt, pred, [t / 100.0 for t in thresholds])
    at = {_threshold_key(t): _prf(in_pred[t / 100.0], in_gt[t / 100.0]) for t in thresholds}
    accuracy, completion = 100.0 * float(d_pred.mean()), 100.0 * float(d_gt.mean())
    return {
        **at[_threshold_key(threshold_cm)],
        "threshold_cm": float(threshold_cm),
        "at": at,
        "accuracy_cm": accuracy,
        "completion_cm": completion,
        "chamfer_cm": (accuracy + completion) / 2.0,
        "n_pred": int(len(pred)),
        "n_gt": int(len(gt)),
    }


def evaluate_paths(pred: str | Path, gt: str | Path, threshold_cm: float = 5.0, warn: Callable[[str], None] = _warn) -> dict:
    """`score` between two files (meshes are sampled on their surfaces, clouds used as they are)."""
    return score(load_points(pred, seed=0, warn=warn), load_points(gt, seed=1, warn=warn), threshold_cm)


def summary_line(metrics: dict) -> str:
    """One readable line for people, e.g. for the CLI without --json."""
    t = metrics["threshold_cm"]
    return (f"F@{t:g}cm {metrics['fscore']:.3f} (precision {metrics['precision']:.3f}, recall {metrics['recall']:.3f}), "
            f"accuracy {metrics['accuracy_cm']:.2f} cm, completion {metrics['completion_cm']:.2f} cm, "
            f"Chamfer {metrics['chamfer_cm']:.2f} cm ({metrics['n_pred']} predicted, {metrics['n_gt']} ground-truth points)")
