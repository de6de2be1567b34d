"""The scan's up direction and floor, read from the data instead of assumed (z-up).

ScanNet's reconstructions are z-up, but KinectFusion-style scans keep the first camera's frame
and phone captures are y-up; every floor-aware step (the in-painting's floor test, the level-range
depth fill, the semantic step's novel poses, the canonical object frame) reads the up found here.

Two cues, one refining the other:
- the cameras: people hold a camera roughly upright, pitching it but hardly rolling it, so the
  direction perpendicular to every camera's image-right axis (x of the OpenCV camera axes,
  `camera.py`) is a rough, always-available estimate (a few degrees off with some roll);
- the floor: the normal of the largest RANSAC plane (points back-projected from a subset of
  frames) within `max_angle_deg` of the camera estimate, which floor, tables and beds share;
  along it, the lowest large band of points is the floor. Its least-squares normal is the up,
  its height along up the floor.

Only numpy is imported: Blender's Python reads scans through this package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.camera import Z_UP, backproject_depth
from o2recon_core.errors import ConfigError
from o2recon_core.scan.scene import Scene

#: The camera x axes must spread this many times more in a second direction than in the third
#: before their common perpendicular is trusted as up (`cameras_up`).
RIGHT_AXES_SPREAD = 10.0
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
#: Where the floor search's 400 trials find no floor, it runs once more with these. A floor that
#: holds a fifth of the points is sampled by one triple in 140, so 400 trials can miss it and
#: take a table's top, whose least-squares normal, 2 degrees off, smears the floor's heights over
#: several bands (a generated scene's desk: seed 35). 0.2 s.
RETRY_TRIALS = 4000


@dataclass(frozen=True)
class UpEstimate:
    """Gravity's opposite in world coordinates and the floor's height along it."""

    up: np.ndarray  # (3,) unit, world coordinates
    floor: float | None  # height of the floor along `up` (up . x at the floor), None: no floor seen
    method: str  # 'floor plane' (cameras refined by the floor), 'cameras' (no floor found), 'given'
    confidence: float  # 0..1: the floor's share of the sampled points, or the cameras' agreement

    def to_json(self) -> dict:
        return {"up": [float(c) for c in self.up], "floor": None if self.floor is None else float(self.floor),
                "method": self.method, "confidence": round(float(self.confidence), 3)}


def parse_up(text: str) -> np.ndarray:
    """'z', '-y', 'x,y,z' (any non-zero vector) -> a unit vector; ConfigError otherwise."""
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") and t[1:] in _AXES else 1.0
    if t.lstrip("+-") in _AXES and len(t) <= 2:
        return sign * np.array(_AXES[t.lstrip("+-")])
    try:
        v = np.array([float(c) for c in t.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        raise ConfigError(f"--up {text!r}: expected x, y, z (optionally with a sign) or three numbers 'x,y,z'")
    return v / np.linalg.norm(v)


def cameras_up(poses: np.ndarray) -> tuple[np.ndarray, float]:
    """The cameras' idea of up in world coordinates (unit) and how sure it is (0..1).

    A hand-held camera pitches a lot and rolls little, so its image-right axis (x) stays nearly
    horizontal: up is the direction perpendicular to all of them (the smallest eigenvector of
    their scatter), signed like the mean image-up (-y). The mean image-up itself is tilted by the
    pitch (19-24 degrees on the generated scans, whose cameras look down at the room); it is the
    answer only when the x axes are (nearly) parallel and leave the perpendicular undetermined.
    """
    P = np.asarray(poses, dtype=np.float64)
    mean = (-P[:, :3, 1]).mean(axis=0)
    norm = float(np.linalg.norm(mean))
    if norm < 1e-6:
        return np.array(Z_UP), 0.0
    mean /= norm
    X = P[:, :3, 0]
    eigvals, eigvecs = np.linalg.eigh(X.T @ X / len(X))
    if eigvals[1] < RIGHT_AXES_SPREAD * max(eigvals[0], 1e-12):
        return mean, norm
    up = eigvecs[:, 0] if eigvecs[:, 0] @ mean >= 0 else -eigvecs[:, 0]
    return up, float(1.0 - eigvals[0] / eigvals[1])


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # (3,) unit
    height: float  # normal . x on the plane
    share: float  # inliers over all points


def floor_plane(points: np.ndarray, prior: np.ndarray, max_angle_deg: float = 25.0, tolerance_m: float = 0.02,
                min_share: float = 0.05, max_below: float = 0.02, trials: int = 400,
                seed: int = 0) -> Plane | None:
    """The lowest large plane roughly perpendicular to `prior`, or None.

    Horizontal surfaces (floor, tables, beds) share one normal, so the normal comes first: the
    RANSAC plane with a normal within `max_angle_deg` of `prior` holding the most points within
    `tolerance_m` (at least `min_share` of them), refit to its inliers. Along that normal the
    floor is the lowest height band holding `min_share` of the points with under `max_below` of
    them more than 5 cm beneath it (heights along the rough `prior` would mix in how far away a
    surface is); the plane refit to that band is the answer.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 100:
        return None
    rng = np.random.default_rng(seed)
    cos_max = np.cos(np.radians(max_angle_deg))
    best: Plane | None = None
    for _ in range(trials):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm
        n = n if n @ prior >= 0 else -n
        if n @ prior < cos_max:
            continue
        share = float(np.mean(np.abs(pts @ n - n @ a) < tolerance_m))
        if share >= min_share and (best is None or share > best.share):
            best = Plane(n, float(n @ a), share)
    horizontal = None if best is None else _refit(pts, best, tolerance_m, prior)
    if horizontal is None:
        return None
    heights = pts @ horizontal.normal
    band = 2 * tolerance_m
    lo = float(heights.min())
    counts = np.bincount(((heights - lo) // band).astype(np.int64))
    for b in np.flatnonzero(counts >= min_share * len(pts)):
        centre = lo + (b + 0.5) * band
        if np.mean(heights < centre - 0.05) <= max_below:
            floor = _refit(pts, Plane(horizontal.normal, centre, 0.0), tolerance_m, prior)
            return floor if floor is not None and floor.share >= min_share else None
    return None


def _refit(points: np.ndarray, plane: Plane, tolerance_m: float, prior: np.ndarray) -> Plane | None:
    """Least-squares plane of the hypothesis' inliers, oriented along `prior`: rounds with a band
    narrowing to half the tolerance, so the feet of walls and objects standing on a floor bias
    its tilt less."""
    n, h = plane.normal, plane.height
    for band in (tolerance_m, 0.75 * tolerance_m, 0.5 * tolerance_m, 0.5 * tolerance_m):
        inliers = points[np.abs(points @ n - h) < band]
        if len(inliers) < 3:
            return None
        centre = inliers.mean(axis=0)
        n = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
        n = n if n @ prior >= 0 else -n
        h = float(n @ centre)
    inliers = np.abs(points @ n - h) < tolerance_m
    return Plane(n, float(np.median(points[inliers] @ n)), float(inliers.mean()))


def scene_points(scene: Scene, frames: int = 24, points_per_frame: int = 1500) -> np.ndarray:
    """World points back-projected from `frames` frames spread over the scan (a sparse grid each)."""
    K = scene.depth_intrinsics
    stride = max(1, int(np.sqrt(K.width * K.height / points_per_frame)))
    grid = np.zeros((K.height, K.width), bool)
    grid[stride // 2::stride, stride // 2::stride] = True
    ids = scene.frame_ids
    picks = [ids[i] for i in sorted(set(np.linspace(0, len(ids) - 1, min(frames, len(ids))).round().astype(int)))]
    clouds = [backproject_depth(scene.depth(f), K, scene.poses[f], grid)[0] for f in picks]
    return np.concatenate(clouds) if clouds else np.zeros((0, 3))


def estimate_up(scene: Scene, given: np.ndarray | None = None) -> UpEstimate:
    """The scan's up and floor (see the module docstring); `given` overrides the up, the floor is
    then looked for perpendicular to it."""
    points = scene_points(scene)
    if given is not None:
        up = np.asarray(given, dtype=np.float64) / np.linalg.norm(given)
        plane = floor_plane(points, up, max_angle_deg=5.0)
        if plane is None:
            return UpEstimate(up, None, "given", 1.0)
        on_floor = np.abs(points @ plane.normal - plane.height) < 0.02
        return UpEstimate(up, float(np.median(points[on_floor] @ up)), "given", 1.0)
    prior, agreement = cameras_up(np.stack([scene.poses[f] for f in scene.frame_ids]))
    plane = floor_plane(points, prior) or floor_plane(points, prior, trials=RETRY_TRIALS, seed=1)
    if plane is None:
        return UpEstimate(prior, None, "cameras", 0.5 * agreement)
    return UpEstimate(plane.normal, plane.height, "floor plane", min(1.0, plane.share / 0.2))
