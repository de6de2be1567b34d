"""Geometry metrics between a reconstruction and ground truth, as the paper reports them, and shape.

Definitions (the authors' release and vMAP): with d(p, Q) the distance from p to its nearest
neighbour in Q,
- accuracy = mean over predicted points of d(p, GT), completion = mean over GT points of
  d(g, pred), Chamfer = (accuracy + completion) / 2;
- precision@t = share of predicted points with d(p, GT) < t, recall@t = share of GT points with
  d(g, pred) < t, F@t = 2PR / (P + R). The paper's tables use F@5cm and distances in cm.

Shape (issue 23), because F@5cm rewards a blob of roughly the right volume:
- normal consistency (NC) = the mean of |cos| between each point's normal and its nearest
  neighbour's, averaged over both directions (pred -> GT and GT -> pred, each a mean over its
  points; the MonoSDF / DP-Recon convention). |cos|, so the orientation of a normal never matters.
- the seen/hidden split, given the visible ground truth V as well as the complete one C:
  "made-up" = predicted points with d(p, V) >= `SEEN_CM`, "hidden" = C's points with
  d(c, V) >= `SEEN_CM`. made-up precision = share of made-up points with d(p, C) < `SPLIT_AT_CM`;
  hidden recall = share of hidden points with d(c, pred) < `SPLIT_AT_CM`; hidden NC = mean |cos|
  over hidden points between their normal and the nearest predicted point's (GT side, like the
  recall); made-up NC = the same over made-up points against the nearest point of C (prediction
  side, like the precision). An empty set (nothing made up, nothing hidden) gives null, and the
  split's `unavailable` says why.

Inputs are in metres, outputs in centimetres. Meshes are compared through points sampled
uniformly on their surfaces (area-weighted), not through their vertices, so that a coarse mesh
with large flat faces is not penalised for its tessellation; each sample carries the normal of
its face. Sampling density: 30 points per cm^2 (`DENSITY`), at least `MIN_POINTS` and at most
`MAX_POINTS` per surface. Two independent samplings of the same surface at density rho are about
0.5 / sqrt(rho) apart on average: 0.09 cm at the target density and 0.2 cm for a 4 m^2 object at
the cap, far below the 2 cm threshold. Denser sampling buys nothing measurable and costs a lot
(see `nearest_neighbours`). Point clouds are used as they are, subsampled to `MAX_POINTS` when
larger; their normals are estimated (the least-variance axis of each point's `PCA_NEIGHBOURS`
nearest points, after subsampling), which is all |cos| needs: a cloud scores an NC like a mesh
instead of none. Arrays given to `score` without normals score NC as null (`normals`: "none").
Sampling uses fixed seeds (one for the prediction, another for the ground truth): the same
files always give the same numbers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from o2recon_core.errors import O2ReconError
from o2recon_core.mesh_attributes import read_geometry

DENSITY = 3e5  # surface samples per square metre
MIN_POINTS = 10_000
MAX_POINTS = 200_000
EXACT_WITHIN_M = 0.05  # nearest-neighbour distances are exact up to here (see nearest_neighbours)
COARSE_CELL_M = 0.01
THRESHOLDS_CM = (2.0, 5.0, 10.0)
PCA_NEIGHBOURS = 16  # points per normal estimate of a point cloud
SEEN_CM = 2.0  # a point this far from gt/visible or farther is made up (prediction) or hidden (GT)
SPLIT_AT_CM = 5.0  # the threshold of made-up precision and hidden recall


@dataclass(frozen=True)
class Samples:
    """Points on a surface (N, 3) in metres, with unit normals (N, 3) where known and where they came from."""

    points: np.ndarray
    normals: np.ndarray | None = None
    normals_from: str = "none"  # "mesh faces", "estimated (PCA)" or "none"

    @classmethod
    def of(cls, data: "Samples | np.ndarray") -> "Samples":
        """`data` itself, or bare points (no normals)."""
        return data if isinstance(data, Samples) else cls(np.asarray(data, dtype=np.float64).reshape(-1, 3))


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


def load_samples(path: str | Path, seed: int = 0, density: float = DENSITY,
                 min_points: int = MIN_POINTS, max_points: int = MAX_POINTS,
                 warn: Callable[[str], None] = _warn) -> Samples:
    """Points and normals from a mesh (sampled on its surface, face normals) or a point cloud
    (PLY/OBJ/GLB...; normals estimated); NaN vertices and points: `require_finite_faces`,
    `finite_points` (`warn`: a warning by default)."""
    path = Path(path)
    loaded = read_geometry(path, "mesh or point-cloud")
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
        return sample_mesh(mesh, count, rng)
    points = finite_points(np.concatenate(clouds) if clouds else np.zeros((0, 3)), path, warn)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    normals = estimate_normals(points)
    return Samples(points, normals, "none" if normals is None else "estimated (PCA)")


def load_points(path: str | Path, seed: int = 0, density: float = DENSITY,
                min_points: int = MIN_POINTS, max_points: int = MAX_POINTS,
                warn: Callable[[str], None] = _warn) -> np.ndarray:
    """Points (N, 3) of `load_samples`."""
    return load_samples(path, seed, density, min_points, max_points, warn).points


def _draw_on_faces(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`count` uniform surface positions: faces drawn by area, and (r1, r2) such that the point is
    ``a + r1 (b - a) + r2 (c - a)`` of its face's corners."""
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1.0  # fold the unit square onto the triangle
    r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
    return face, r1, r2


def sample_mesh(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> Samples:
    """`count` points uniformly on the surface: faces drawn by area, positions uniform inside
    them; each point carries its face's normal."""
    tris = np.asarray(mesh.triangles, dtype=np.float64)
    face, r1, r2 = _draw_on_faces(mesh, count, rng)
    a, b, c = tris[face, 0], tris[face, 1], tris[face, 2]
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[face]  # never zero: area-drawn
    normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    return Samples(a + r1[:, None] * (b - a) + r2[:, None] * (c - a), normals, "mesh faces")


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """The points of `sample_mesh`."""
    return sample_mesh(mesh, count, rng).points


def estimate_normals(points: np.ndarray, neighbours: int = PCA_NEIGHBOURS, chunk: int = 50_000) -> np.ndarray | None:
    """Unoriented unit normals of a point cloud: the least-variance axis of each point's
    `neighbours` nearest points (itself included); None for fewer than 3 points."""
    if len(points) < 3:
        return None
    k = min(neighbours, len(points))
    tree = cKDTree(points)
    normals = np.empty_like(points)
    for lo in range(0, len(points), chunk):
        _, idx = tree.query(points[lo:lo + chunk], k=k, workers=-1)
        near = points[idx]
        near -= near.mean(axis=1, keepdims=True)
        _, vectors = np.linalg.eigh(near.transpose(0, 2, 1) @ near)
        normals[lo:lo + chunk] = vectors[:, :, 0]  # eigh sorts eigenvalues ascending
    return normals


class Neighbours(NamedTuple):
    """Each query point's nearest reference point: its distance, its index, and for each
    threshold t whether the distance is < t."""

    distance: np.ndarray
    index: np.ndarray
    within: dict[float, np.ndarray]


def nearest_neighbours(query: np.ndarray, ref: np.ndarray, thresholds_m: Sequence[float] = ()) -> Neighbours:
    """Nearest `ref` point of each query point (distance, index) and the threshold tests.

    A k-d tree query from a point far from a dense surface visits thousands of candidates at
    nearly the same distance (a 20 cm hole took seconds per 100k points). So the exact search
    stops at `EXACT_WITHIN_M`; points beyond it take their distance to one ref point per
    `COARSE_CELL_M` cell (and that point's index), an upper bound at most one cell diagonal too
    large (measured: 0.3 mm on average for points 15 cm away). The threshold tests stay exact:
    only points whose coarse distance lies within a cell diagonal above a threshold are searched
    again, exactly. Indices are exact within `EXACT_WITHIN_M`, a point within a cell diagonal of
    the nearest beyond it: the normal there is as good for normal consistency.
    """
    tree = cKDTree(ref)
    d, index = tree.query(query, distance_upper_bound=EXACT_WITHIN_M, workers=-1)
    far = ~np.isfinite(d)
    if far.any():
        _, first = np.unique(np.floor(ref / COARSE_CELL_M).astype(np.int64), axis=0, return_index=True)
        d[far], coarse = cKDTree(ref[first]).query(query[far], workers=-1)
        index[far] = first[coarse]
    slack = COARSE_CELL_M * np.sqrt(3.0)
    within = {}
    for t in thresholds_m:
        hit = d < t
        unsure = np.nonzero(far & ~hit & (d < t + slack))[0]
        if len(unsure):
            exact, _ = tree.query(query[unsure], distance_upper_bound=t, workers=-1)
            hit[unsure] = exact < t
        within[t] = hit
    return Neighbours(d, index, within)


@dataclass(frozen=True)
class _Matched:
    """One direction of a comparison: each query point's nearest reference point, and |cos|
    between their normals (None without normals on either side)."""

    near: Neighbours
    abs_cos: np.ndarray | None

    @classmethod
    def of(cls, query: Samples, ref: Samples, thresholds_m: Sequence[float]) -> "_Matched":
        near = nearest_neighbours(query.points, ref.points, thresholds_m)
        if query.normals is None or ref.normals is None:
            return cls(near, None)
        return cls(near, np.abs(np.sum(query.normals * ref.normals[near.index], axis=1)))


def _prf(within_pred: np.ndarray, within_gt: np.ndarray) -> dict[str, float]:
    precision, recall = float(np.mean(within_pred)), float(np.mean(within_gt))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return {"fscore": fscore, "precision": precision, "recall": recall}


def _thresholds_m(threshold_cm: float) -> list[float]:
    return [t / 100.0 for t in sorted(set(THRESHOLDS_CM) | {float(threshold_cm)})]


def _checked(pred: Samples | np.ndarray, gt: Samples | np.ndarray) -> tuple[Samples, Samples]:
    p, g = Samples.of(pred), Samples.of(gt)
    if len(p.points) == 0 or len(g.points) == 0:
        raise O2ReconError(f"cannot score an empty point set ({len(p.points)} predicted, "
                           f"{len(g.points)} ground-truth points)")
    return p, g


def _metrics(pred: Samples, gt: Samples, to_gt: _Matched, to_pred: _Matched, threshold_cm: float) -> dict:
    thresholds = sorted(to_gt.near.within)
    at = {_threshold_key(100.0 * t): _prf(to_gt.near.within[t], to_pred.near.within[t]) for t in thresholds}
    accuracy, completion = 100.0 * float(to_gt.near.distance.mean()), 100.0 * float(to_pred.near.distance.mean())
    both = to_gt.abs_cos is not None and to_pred.abs_cos is not None
    nc = {"pred_to_gt": float(to_gt.abs_cos.mean()), "gt_to_pred": float(to_pred.abs_cos.mean())} if both else None
    return {
        **at[_threshold_key(threshold_cm)],
        "threshold_cm": float(threshold_cm),
        "at": at,
        "accuracy_cm": accuracy,
        "completion_cm": completion,
        "chamfer_cm": (accuracy + completion) / 2.0,
        "normal_consistency": None if nc is None else (nc["pred_to_gt"] + nc["gt_to_pred"]) / 2.0,
        "normal_consistency_directions": nc,
        "normals": {"pred": pred.normals_from, "gt": gt.normals_from},
        "n_pred": int(len(pred.points)),
        "n_gt": int(len(gt.points)),
    }


def score(pred: Samples | np.ndarray, gt: Samples | np.ndarray, threshold_cm: float = 5.0) -> dict:
    """Metrics between two point sets in metres (bare (N, 3) arrays or `Samples` with normals);
    JSON-ready, distances in cm.

    Keys: `fscore`, `precision`, `recall` at `threshold_cm`; `at` = the same at 2, 5 and 10 cm
    (and at `threshold_cm`), keyed "2", "5", "10"; `accuracy_cm`, `completion_cm`, `chamfer_cm`;
    `normal_consistency` (null without normals on both sides) and its two directions in
    `normal_consistency_directions`; `normals` (where each side's came from); `threshold_cm`,
    `n_pred`, `n_gt`.
    """
    p, g = _checked(pred, gt)
    thresholds = _thresholds_m(threshold_cm)
    return _metrics(p, g, _Matched.of(p, g, thresholds), _Matched.of(g, p, thresholds), threshold_cm)


def _share(mask: np.ndarray, values: np.ndarray | None) -> float | None:
    """Mean of `values` over `mask`; None where the mask is empty or there are no values."""
    return None if values is None or not mask.any() else float(np.mean(values[mask]))


def score_split(pred: Samples | np.ndarray, complete: Samples | np.ndarray, visible: Samples | np.ndarray,
                threshold_cm: float = 5.0) -> dict[str, dict]:
    """`score` against the complete and the visible ground truth, and the seen/hidden split
    (module docstring), reusing their nearest-neighbour queries: {"complete", "visible", "split"}.

    split keys: `seen_cm`, `threshold_cm` (of the split's precision and recall: `SPLIT_AT_CM`),
    `made_up_share` (of the predicted points), `made_up_precision`, `made_up_nc`, `hidden_share`
    (of the complete GT's points), `hidden_recall`, `hidden_nc`, `n_made_up`, `n_hidden`, and
    `unavailable`: figure -> why it is null.
    """
    p, c = _checked(pred, complete)
    _, v = _checked(p, visible)
    thresholds = _thresholds_m(threshold_cm)
    seen, at = SEEN_CM / 100.0, SPLIT_AT_CM / 100.0
    pred_to_c, c_to_pred = _Matched.of(p, c, thresholds), _Matched.of(c, p, thresholds)
    pred_to_v, v_to_pred = _Matched.of(p, v, thresholds), _Matched.of(v, p, thresholds)
    made_up = ~pred_to_v.near.within[seen]
    # only the test is needed here: a search bounded at `seen` is exact and stops early
    hidden = ~np.isfinite(cKDTree(v.points).query(c.points, distance_upper_bound=seen, workers=-1)[0])
    split = {
        "seen_cm": SEEN_CM, "threshold_cm": SPLIT_AT_CM,
        "made_up_share": float(made_up.mean()),
        "made_up_precision": _share(made_up, pred_to_c.near.within[at]),
        "made_up_nc": _share(made_up, pred_to_c.abs_cos),
        "hidden_share": float(hidden.mean()),
        "hidden_recall": _share(hidden, c_to_pred.near.within[at]),
        "hidden_nc": _share(hidden, c_to_pred.abs_cos),
        "n_made_up": int(made_up.sum()), "n_hidden": int(hidden.sum()),
    }
    no_normals = "no normals on the prediction or the ground truth"
    reasons = {
        "made_up_precision": None if made_up.any() else f"nothing made up (no predicted point {SEEN_CM:g} cm or more from gt/visible)",
        "hidden_recall": None if hidden.any() else f"nothing hidden (every gt/complete point within {SEEN_CM:g} cm of gt/visible)",
    }
    reasons["made_up_nc"] = reasons["made_up_precision"] or (no_normals if pred_to_c.abs_cos is None else None)
    reasons["hidden_nc"] = reasons["hidden_recall"] or (no_normals if c_to_pred.abs_cos is None else None)
    split["unavailable"] = {k: why for k, why in reasons.items() if why is not None}
    return {"complete": _metrics(p, c, pred_to_c, c_to_pred, threshold_cm),
            "visible": _metrics(p, v, pred_to_v, v_to_pred, threshold_cm), "split": split}


def observed_agreement(vertices: np.ndarray, observed: np.ndarray, visible: Samples | np.ndarray,
                       seen_cm: float = SEEN_CM) -> dict[str, float]:
    """How well a mesh's `observed` vertex flags match the seen/hidden split of the visible ground
    truth: a vertex is seen when it lies within `seen_cm` of gt/visible (the split's rule).
    {"agreement" (share of vertices where flag and split agree), "observed_share", "seen_share"}."""
    ref = Samples.of(visible).points
    d = nearest_neighbours(np.asarray(vertices, dtype=np.float64), ref).distance
    seen, flagged = d < seen_cm / 100.0, np.asarray(observed) > 0
    return {"agreement": float(np.mean(seen == flagged)), "observed_share": float(flagged.mean()),
            "seen_share": float(seen.mean())}


def surface_colors(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """`count` points uniformly on the surface and their colours (RGB in 0..1, sRGB as stored),
    interpolated barycentrically from the vertex colours, or looked up in the texture at the
    interpolated UVs (nearest texel) for a textured mesh."""
    tris = np.asarray(mesh.triangles, dtype=np.float64)
    face, r1, r2 = _draw_on_faces(mesh, count, rng)
    lam = np.stack([1.0 - r1 - r2, r1, r2], axis=1)
    corners = np.asarray(mesh.faces)[face]
    points = np.einsum("nk,nkc->nc", lam, tris[face])
    if mesh.visual.kind == "texture":
        uv = np.einsum("nk,nkc->nc", lam, np.asarray(mesh.visual.uv, dtype=np.float64)[corners])
        image = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"), dtype=np.float64) / 255.0
        h, w = image.shape[:2]
        x = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
        y = np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1)
        return points, image[y, x]
    rgb = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
    return points, np.einsum("nk,nkc->nc", lam, rgb[corners])


def color_difference(reference: trimesh.Trimesh, other: trimesh.Trimesh, count: int = 100_000,
                     seed: int = 0) -> float:
    """Mean absolute difference (0..1 sRGB, over channels) between the colours of points sampled on
    `other` and of the nearest of 3x as many points sampled on `reference`: how much decimation
    or baking changed what the mesh looks like."""
    rng = np.random.default_rng(seed)
    ref_points, ref_rgb = surface_colors(reference, 3 * count, rng)
    points, rgb = surface_colors(other, count, rng)
    _, nearest = cKDTree(ref_points).query(points, workers=-1)
    return float(np.mean(np.abs(rgb - ref_rgb[nearest])))


def evaluate_paths(pred: str | Path, gt: str | Path, threshold_cm: float = 5.0,
                   visible: str | Path | None = None, warn: Callable[[str], None] = _warn) -> dict:
    """`score` between two files (meshes are sampled on their surfaces, clouds used as they are).
    With `visible` (the visible ground truth), also "visible" (the score against it) and
    "split" (the seen/hidden split, `score_split`). NaN points of a cloud are counted through `warn`."""
    p, g = load_samples(pred, seed=0, warn=warn), load_samples(gt, seed=1, warn=warn)
    if visible is None:
        return score(p, g, threshold_cm)
    both = score_split(p, g, load_samples(visible, seed=1, warn=warn), threshold_cm)
    return {**both["complete"], "visible": both["visible"], "split": both["split"]}


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def summary_line(metrics: dict) -> str:
    """One readable line for people, e.g. for the CLI without --json; normal consistency with its
    two directions, since against gt/visible only the GT side judges what the sensor saw."""
    t = metrics["threshold_cm"]
    nc = metrics.get("normal_consistency_directions")
    ways = "" if not nc else f" (prediction -> GT {nc['pred_to_gt']:.3f}, GT -> prediction {nc['gt_to_pred']:.3f})"
    return (f"F@{t:g}cm {metrics['fscore']:.3f} (precision {metrics['precision']:.3f}, recall {metrics['recall']:.3f}), "
            f"accuracy {metrics['accuracy_cm']:.2f} cm, completion {metrics['completion_cm']:.2f} cm, "
            f"Chamfer {metrics['chamfer_cm']:.2f} cm, normal consistency {_fmt(metrics.get('normal_consistency'))}{ways} "
            f"({metrics['n_pred']} predicted, {metrics['n_gt']} ground-truth points)")


def split_line(split: dict) -> str:
    """The seen/hidden split in one readable line; a null figure says n/a (why: the JSON's `unavailable`)."""
    at = f"@{split['threshold_cm']:g}cm"
    return (f"made up (>= {split['seen_cm']:g} cm from gt/visible): {100 * split['made_up_share']:.1f}% of the prediction, "
            f"precision{at} {_fmt(split['made_up_precision'])}, NC {_fmt(split['made_up_nc'])}; "
            f"hidden: {100 * split['hidden_share']:.1f}% of gt/complete, recall{at} {_fmt(split['hidden_recall'])}, "
            f"NC {_fmt(split['hidden_nc'])}")
