"""Axis-aligned normals: where the seen part of an object is mostly axis-aligned, its hidden
normals are pulled to the same axes.

Furniture built of boards (cabinets, bookshelves, most chairs) has nearly every face normal on
one of three orthogonal axes; a pouf, a turned lamp base or a cushion does not. The evidence is
the visible surface itself, in the object's canonical frame (``views.rotation``: z up, x the
visible points' dominant horizontal direction), refined by a yaw about z:

- normals of the visible surface at a scale above the sensor's noise: the object's fused depth
  (`fusion.tsdf.fuse_views`, the frames' noise averaged), its surface points' PCA normals over
  `NEIGHBOURS` neighbours (~4 cm at 1 cm voxels). Raw depth points' normals over 16
  neighbours are noise at 3 m: on the seed-0 cabinet only 15% lay within 15 degrees of an axis;
  the fused surface's give 66-68%, the seed-7 chair's 85%, the pouf of seed 24 16% of its sides;
- *share*: the visible normals within `angle_deg` of one of the frame's three axes;
- *side share*: the same among the normals that are not vertical (the sides). A round object
  with a flat top can pass the first test on its top alone; its sides turn through every yaw,
  so at most ~4 x 2 x `angle_deg` / 360 of them lie near the two horizontal axes.

The prior is *confident* when both shares reach `min_share`; its confidence is the smaller
share. `ShapePriors` then asks the field's gradient at points near its zero level in unseen
space to lie on the nearest axis, where it is within `snap_deg` of one already (a slanted
backrest is not turned upright).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.errors import O2ReconError
from o2recon_core.fusion.tsdf import fuse_views
from o2recon_core.priors.planes import point_normals
from o2recon_core.views import ObjectViews

#: Neighbours per fused-surface normal, and the most surface points used.
NEIGHBOURS = 64
MAX_POINTS = 30_000
#: Yaw refinement of the canonical frame about its up axis: +-range in steps (degrees).
YAW_RANGE_DEG = 45.0
YAW_STEP_DEG = 1.0


@dataclass
class AxisFrame:
    """Three orthogonal axes (rows, canonical coordinates) and how well the seen normals follow them."""

    axes: np.ndarray  # (3, 3): the canonical frame turned by `yaw_deg` about its z
    yaw_deg: float
    share: float
    side_share: float
    confident: bool

    @property
    def confidence(self) -> float:
        return min(self.share, self.side_share)

    def to_json(self) -> dict:
        return {"yaw_deg": round(self.yaw_deg, 2), "share": round(self.share, 4),
                "side_share": round(self.side_share, 4), "confidence": round(self.confidence, 4),
                "confident": bool(self.confident)}


def fused_surface(views: ObjectViews, voxel_m: float, seed: int = 0) -> np.ndarray:
    """Points (P, 3), canonical frame (metres about ``views.center``), of the object's fused visible
    surface: the frames' noise averaged, at most `MAX_POINTS` of them (a fixed random subset)."""
    volume = fuse_views(views, voxel_m)
    try:
        points = np.asarray(volume.mesh().vertices)
    except O2ReconError:  # nothing fused: no crossing
        return np.zeros((0, 3))
    if len(points) > MAX_POINTS:
        points = points[np.random.default_rng(seed).choice(len(points), MAX_POINTS, replace=False)]
    return views.to_canonical(points)


def fused_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals (P, 3) of `fused_surface` points (see the module doc); none below `NEIGHBOURS` points."""
    if len(points) < NEIGHBOURS:
        return np.zeros((0, 3))
    return point_normals(points, NEIGHBOURS)


def yaw_axes(yaw_deg: float) -> np.ndarray:
    """The canonical axes turned by `yaw_deg` about z, as rows."""
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_shares(normals: np.ndarray, axes: np.ndarray, angle_deg: float) -> tuple[float, float]:
    """(share, side share) of the unit `normals` (P, 3) within `angle_deg` of one of `axes`; the
    side share counts only the normals more than `angle_deg` off the vertical."""
    if len(normals) == 0:
        return 0.0, 0.0
    cos = np.cos(np.deg2rad(angle_deg))
    aligned = np.abs(normals @ axes.T).max(axis=1) >= cos
    side = np.abs(normals[:, 2]) < cos
    return float(aligned.mean()), float(aligned[side].mean()) if side.any() else 0.0


def fit_axis_frame(normals: np.ndarray, angle_deg: float = 15.0, min_share: float = 0.5) -> AxisFrame:
    """The yaw of the canonical frame that best fits the unit `normals` (P, 3) (canonical
    coordinates), and whether they are axis-aligned enough for the prior."""
    best: AxisFrame | None = None
    for yaw in np.arange(-YAW_RANGE_DEG, YAW_RANGE_DEG + 1e-9, YAW_STEP_DEG):
        axes = yaw_axes(float(yaw))
        share, side = axis_shares(normals, axes, angle_deg)
        if best is None or min(share, side) > best.confidence:
            best = AxisFrame(axes, float(yaw), share, side, False)
    assert best is not None
    best.confident = best.share >= min_share and best.side_share >= min_share
    return best
