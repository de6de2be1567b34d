"""A vertical mirror plane through the object, found in its visible depth and in-painted masks.

Furniture is mostly mirror-symmetric about a vertical plane, so the half nobody saw is often the
reflection of the half somebody did. Candidate planes contain the up direction
(`views.info["up"]`, z by default); their normals are the principal axes of the visible points'
horizontal projection, each swept over a small yaw range, and their offsets sweep the points'
extent along the normal. A candidate is scored by reflecting the visible points:

- *support*: the share that lands within `tolerance` of a visible point (both halves seen);
- *conflict*: the share that lands, away from any visible point, in space the sensor saw
  through, or where the in-painted masks say "not the object";
- *confidence* = 1 - conflict: the share the views allow.

The best plane maximises support - conflict; it is *confident* when its confidence and support
pass the thresholds (`PriorConfig`). Colour symmetry holds where the observed colours of
supported pairs agree (median L1 per channel under `color_tolerance`). A wrong yaw or offset
throws reflected points into seen-through space, so confidence falls fast off the true plane.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from o2recon_core.priors.observations import evidence, horizontal_basis, up_vector, visible_cloud
from o2recon_core.views import ObjectViews

#: Points of the visible cloud scored per candidate in the coarse sweep, and in the refinement.
COARSE_POINTS = 1500
FINE_POINTS = 5000


@dataclass
class MirrorPlane:
    """The plane ``normal . x = offset`` (world, metres) and its scores."""

    normal: np.ndarray  # (3,) unit, horizontal
    offset: float
    support: float
    conflict: float
    color_error: float  # median per-channel L1 of the observed colours of supported pairs, in [0, 1]
    confident: bool = False
    color_holds: bool = False

    @property
    def confidence(self) -> float:
        return 1.0 - self.conflict

    def reflect(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return p - 2.0 * (p @ self.normal - self.offset)[:, None] * self.normal

    def normalized(self, center: np.ndarray, scale: float, rotation: np.ndarray) -> tuple[np.ndarray, float]:
        """The plane in the field's frame ``x_n = rotation (x - center) / scale``: (normal, offset).
        n.x = d becomes (rotation n).x_n = (d - n.center) / scale."""
        normal = np.asarray(rotation, dtype=np.float64) @ self.normal
        return normal, float((self.offset - self.normal @ np.asarray(center)) / scale)

    def to_json(self) -> dict:
        return {"normal": [round(float(c), 5) for c in self.normal], "offset_m": round(self.offset, 4),
                "confidence": round(self.confidence, 4), "support": round(self.support, 4),
                "conflict": round(self.conflict, 4), "confident": bool(self.confident),
                "color_error": round(self.color_error, 4), "color_holds": bool(self.color_holds)}


def _score(views: ObjectViews, tree: cKDTree, cloud_colors: np.ndarray, points: np.ndarray, colors: np.ndarray,
           normal: np.ndarray, offset: float, tolerance: float) -> MirrorPlane:
    """One candidate: `points` (a subset of the cloud in `tree`) reflected and judged."""
    plane = MirrorPlane(normal, float(offset), 0.0, 0.0, 1.0)
    reflected = plane.reflect(points)
    dist, nearest = tree.query(reflected, distance_upper_bound=tolerance)
    near = np.isfinite(dist)
    far = np.nonzero(~near)[0]
    ev = evidence(views, reflected[far])
    conflict = int(np.count_nonzero(ev.empty | ev.outside_masks))
    plane.support, plane.conflict = float(near.mean()), conflict / len(points)
    if near.any():
        plane.color_error = float(np.median(np.abs(colors[near] - cloud_colors[nearest[near]])))
    return plane


def _axes(points: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> float:
    """Yaw (radians, in the e1-e2 plane) of the horizontal projection's principal axis."""
    xy = np.stack([points @ e1, points @ e2], axis=1)
    xy = xy - xy.mean(axis=0)
    w, v = np.linalg.eigh(xy.T @ xy)
    major = v[:, int(np.argmax(w))]
    return float(np.arctan2(major[1], major[0]))


def _better(a: MirrorPlane | None, b: MirrorPlane) -> bool:
    return a is None or (b.support - b.conflict) > (a.support - a.conflict)


def detect_mirror_plane(views: ObjectViews, tolerance: float = 0.03, yaw_range_deg: float = 20.0,
                        yaw_step_deg: float = 2.5, offset_step_m: float = 0.02, min_confidence: float = 0.85,
                        min_support: float = 0.3, color_tolerance: float = 0.08, seed: int = 0) -> MirrorPlane | None:
    """The best vertical mirror plane of the object (None without visible depth); `confident`
    says whether it passes the thresholds."""
    points, colors = visible_cloud(views, 30_000, seed)
    if len(points) < 50:
        return None
    tree = cKDTree(points)
    up = up_vector(views)
    e1, e2 = horizontal_basis(up)
    rng = np.random.default_rng(seed)
    coarse = rng.choice(len(points), min(COARSE_POINTS, len(points)), replace=False)
    base = _axes(points, e1, e2)
    sweep = np.deg2rad(np.arange(-yaw_range_deg, yaw_range_deg + 1e-9, yaw_step_deg))

    def candidates(yaws: np.ndarray, sample: np.ndarray, offsets_of) -> MirrorPlane | None:
        best = None
        for yaw in yaws:
            n = np.cos(yaw) * e1 + np.sin(yaw) * e2
            for d in offsets_of(n):
                plane = _score(views, tree, colors, points[sample], colors[sample], n, d, tolerance)
                if _better(best, plane):
                    best = plane
        return best

    def extent(n: np.ndarray) -> np.ndarray:
        proj = points @ n
        lo, hi = np.percentile(proj, [10, 90])
        return np.arange(lo, hi + 1e-9, offset_step_m)

    yaws = np.concatenate([base + sweep, base + np.pi / 2 + sweep])
    best = candidates(yaws, coarse, extent)
    if best is None:
        return None
    yaw0 = float(np.arctan2(best.normal @ e2, best.normal @ e1))
    fine = rng.choice(len(points), min(FINE_POINTS, len(points)), replace=False)
    fine_yaws = yaw0 + np.deg2rad(np.arange(-yaw_step_deg, yaw_step_deg + 1e-9, yaw_step_deg / 4))
    offset0 = best.offset
    best = candidates(fine_yaws, fine, lambda n: offset0 + np.arange(-offset_step_m, offset_step_m + 1e-9,
                                                                      offset_step_m / 4))
    assert best is not None
    best.confident = best.confidence >= min_confidence and best.support >= min_support
    best.color_holds = best.confident and best.color_error <= color_tolerance
    return best


# --- the figure --------------------------------------------------------------------------------

def plane_figure(views: ObjectViews, plane: MirrorPlane, path: Path, floor: float | None = None,
                 size: int = 420, max_points: int = 8000) -> Path:
    """Top view (down the up axis) and side view (along the plane) of the visible points in their
    colours, their reflections faint, the plane as a line (green: confident, red: not)."""
    import cv2

    from o2recon_core.fileio import write_image

    points, colors = visible_cloud(views, max_points, 1)
    up = up_vector(views)
    n = plane.normal
    t = np.cross(up, n)
    reflected = plane.reflect(points)
    panels = []
    for vertical, title in ((t, "top (up axis)"), (up, "side (along the plane)")):
        both = np.concatenate([points, reflected])
        a, b = both @ n, both @ vertical
        lo = np.array([a.min(), b.min()])
        span = max(a.max() - a.min(), b.max() - b.min(), 1e-3) * 1.1
        lo -= (span - np.array([a.max() - a.min(), b.max() - b.min()])) / 2

        def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.stack([(x - lo[0]) / span * (size - 1), (size - 1) - (y - lo[1]) / span * (size - 1)],
                            axis=1).round().astype(int)

        img = np.full((size, size, 3), 255, np.uint8)
        for uv in px(reflected @ n, reflected @ vertical):
            cv2.circle(img, (int(uv[0]), int(uv[1])), 1, (215, 215, 215), -1)
        for uv, c in zip(px(points @ n, points @ vertical), colors):
            cv2.circle(img, (int(uv[0]), int(uv[1])), 1, tuple(int(255 * x) for x in c[::-1]), -1)
        x0 = int(px(np.array([plane.offset]), np.array([0.0]))[0, 0])
        line = (0, 160, 0) if plane.confident else (0, 0, 220)
        cv2.line(img, (x0, 0), (x0, size - 1), line, 2)
        if floor is not None and vertical is up:
            y0 = int(px(np.array([0.0]), np.array([floor]))[0, 1])
            cv2.line(img, (0, y0), (size - 1, y0), (160, 90, 0), 1)
        cv2.putText(img, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    canvas = np.concatenate([panels[0], np.full((size, 6, 3), 255, np.uint8), panels[1]], axis=1)
    caption = (f"object {views.object_id} ({views.label}): confidence {plane.confidence:.2f}, "
               f"support {plane.support:.2f}{'' if plane.confident else ' - not confident, prior off'}")
    bar = np.full((26, canvas.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, np.ascontiguousarray(np.concatenate([bar, canvas])[..., ::-1]))
    return path
