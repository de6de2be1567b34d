"""A solid box: where the seen part of an object is the visible corner of one axis-aligned solid,
the hidden part is the rest of that box.

A cabinet, a dresser or a closed bookshelf is one box, and the field learns its hidden half from
silhouettes alone: the visual hull of cameras on one side is a bulge with rounded corners
(issue 23). The planes prior continues the visible faces; this one closes the solid. Decided per
object from what was seen, in the object's axis frame (`axes.fit_axis_frame`, canonical
coordinates in metres about ``views.center``):

- *the box*: the fused visible surface's extent along the frame's axes (`axes.fused_surface`:
  the frames' noise averaged; raw depth at 3 m puts the 99th percentile 3-5 cm outside a face),
  each face then grown in `STEP_M` steps while the slab beyond it is claimed by the in-painted
  masks and nowhere seen empty (`observations.evidence`, the scan's frames' `seen_through`).
  A face turned away from the cameras does not grow: the masks seen from one side say nothing of
  an object's depth. The bottom grows whichever way the cameras look, down to the floor
  (`support.floor_height`); with no floor known it does not grow (under an object, below the
  floor, everything projects into its masks).
- *tests*: `on_faces`, the share of the fused visible surface within `tolerance_m` of the box's
  surface (the seen part is part of the box's skin, not a backrest in front of an open seat);
  `silhouette_iou`, the mean IoU over the views of the box's projection and the updated mask
  (the box explains what the masks say the object covers; a chair's seat and legs stick out
  of the box of its seen backrest); `seen_empty`, the share of the box's inside that the views
  or the scan's frames saw through (an open shelf, the space under a seat).
  Confident when all three pass and no side is thinner than `MIN_SIDE_M` (a board is not a
  solid); confidence = on_faces x silhouette_iou.
- *targets* (`solid_targets`): points of a grid in unseen space only (`observations.unseen`), with
  the box's signed distance as their target. Where the sensor saw surface or free space, its
  own terms decide alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import cv2
import numpy as np

from o2recon_core.camera import Intrinsics, project
from o2recon_core.priors.axes import AxisFrame
from o2recon_core.priors.observations import Evidence, evidence, unseen_grid
from o2recon_core.priors.support import canonical_floor
from o2recon_core.views import ObjectViews

#: Face growth step and the most a face may grow (metres).
STEP_M = 0.01
MAX_GROW_M = 1.5
#: Spacing of the slab points a face's growth is judged on, and of the inside's test points (m).
SLAB_CELL_M = 0.03
INSIDE_CELL_M = 0.04
#: A grown slab must be claimed by the masks at this share, and seen empty at most at this one.
SLAB_MIN_CLAIMED = 0.7
SLAB_MAX_EMPTY = 0.1
#: The fused surface's edge (its 1% percentile) lies up to a few cm inside what the views saw:
#: where an occluder cuts an open shelf, the slabs just past it are seen into by the cameras that
#: look over the occluder (seed 37's bookshelf: 53% seen empty 1 cm below its seen bottom, 3.5%
#: at 6 cm). A face grows across this band of failing slabs where a slab beyond it passes.
EDGE_BAND_M = 0.08
#: Faces whose outward normal has a dot product with the direction to the cameras below this do
#: not grow (the back of an object seen from the front).
AWAY_FROM_CAMERAS = -0.3
#: Visible points the targets keep away from (a fixed random subset).
CLOUD_POINTS = 40_000
#: Fused surface points the box needs.
MIN_POINTS = 100
#: Percentiles of the fused surface taken as the visible extent (its stray voxels left out).
EXTENT_PERCENTILE = 0.5
#: A face at the extent: within `FACE_SEARCH_M` inside it, a 1 cm bin holding this many times
#: the window's mean count (a face seen head-on; an edge of the perpendicular faces is flat there).
#: Handles put the extreme 5-7 cm out (the seed-1 cabinet's drawers), flying pixels at a floor
#: lamp's edge fused into a fin 11 cm in front of the seed-24 cabinet: the sides are searched
#: deeper. Not the top and bottom: a shelf's boards 20 cm in are faces too.
FACE_PEAK = 2.0
FACE_SEARCH_M = 0.10
SIDE_FACE_SEARCH_M = 0.20
#: The thinnest side of a solid box: a board (a backrest, a door) is not a solid to close.
MIN_SIDE_M = 0.12


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of the box [lo, hi], in its own coordinates."""
    pick = np.array([[i >> k & 1 for k in range(3)] for i in range(8)], bool)
    return np.where(pick, hi, lo)


def box_sdf(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance (P,) of points (P, 3) in a box's axis coordinates to the box [lo, hi]."""
    q = np.abs(u - (lo + hi) / 2) - (hi - lo) / 2
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@dataclass
class BoxSettings:
    """The detector's thresholds, from `priors.box_*` (`train/prior_terms.box_settings`: the
    settings tree holds the defaults)."""

    tolerance_m: float
    min_on_faces: float
    min_silhouette_iou: float
    max_seen_empty: float
    seed: int = 0


@dataclass
class SolidBox:
    """An axis-aligned box in the object's axis frame and how well the evidence fits it."""

    axes: np.ndarray  # (3, 3) rows: the frame's axes in canonical coordinates (z up)
    lo: np.ndarray  # (3,) metres along the axes, canonical about views.center
    hi: np.ndarray
    grown_m: list[float]  # per face (-x, +x, -y, +y, -z, +z): how far it grew past the visible extent
    #: per face, the same order: turned away from the cameras, so its position is only a lower
    #: bound of the object's extent (the seen part ends there, the object may go on)
    open_faces: list[bool]
    on_faces: float
    silhouette_iou: float
    seen_empty: float
    confident: bool

    @property
    def confidence(self) -> float:
        return self.on_faces * self.silhouette_iou

    def sdf(self, canonical: np.ndarray) -> np.ndarray:
        """Signed distance (P,) in metres of canonical points (P, 3) to the box, negative inside."""
        return box_sdf(np.asarray(canonical, dtype=np.float64) @ self.axes.T, self.lo, self.hi)

    def corners(self) -> np.ndarray:
        """The eight corners (8, 3), canonical coordinates."""
        return box_corners(self.lo, self.hi) @ self.axes

    @classmethod
    def from_json(cls, entry: dict) -> "SolidBox":
        """The box `to_json` wrote (under `solid_box` in `WORK/priors/priors.json`)."""
        return cls(np.asarray(entry["yaw_axes"], dtype=np.float64), np.asarray(entry["lo_m"], dtype=np.float64),
                   np.asarray(entry["hi_m"], dtype=np.float64), list(entry["grown_m"]), list(entry["open_faces"]),
                   float(entry["on_faces"]), float(entry["silhouette_iou"]), float(entry["seen_empty"]),
                   bool(entry["confident"]))

    def to_json(self) -> dict:
        return {"yaw_axes": np.round(self.axes, 4).tolist(), "lo_m": np.round(self.lo, 4).tolist(),
                "hi_m": np.round(self.hi, 4).tolist(), "size_m": np.round(self.hi - self.lo, 4).tolist(),
                "grown_m": [round(g, 3) for g in self.grown_m], "open_faces": [bool(f) for f in self.open_faces],
                "on_faces": round(self.on_faces, 4),
                "silhouette_iou": round(self.silhouette_iou, 4), "seen_empty": round(self.seen_empty, 4),
                "confidence": round(self.confidence, 4), "confident": bool(self.confident)}


def seen_empty(views: ObjectViews, world: np.ndarray, ev: Evidence | None = None) -> np.ndarray:
    """(P,) bool: the views (`ev`, computed when not given) or two of the scan's frames saw
    through the points."""
    empty = (evidence(views, world) if ev is None else ev).empty
    if views.seen_through is not None:
        empty |= views.seen_through.empty(world)
    return empty


def _face_grid(lo: np.ndarray, hi: np.ndarray, axis: int, position: float) -> np.ndarray:
    """Points (P, 3) in axis coordinates on the box's face plane `axis` = `position`."""
    a, b = [k for k in range(3) if k != axis]
    ta = np.arange(lo[a] + SLAB_CELL_M / 2, hi[a], SLAB_CELL_M) if hi[a] - lo[a] > SLAB_CELL_M else [(lo[a] + hi[a]) / 2]
    tb = np.arange(lo[b] + SLAB_CELL_M / 2, hi[b], SLAB_CELL_M) if hi[b] - lo[b] > SLAB_CELL_M else [(lo[b] + hi[b]) / 2]
    ga, gb = np.meshgrid(ta, tb, indexing="ij")
    pts = np.zeros((ga.size, 3))
    pts[:, a], pts[:, b], pts[:, axis] = ga.ravel(), gb.ravel(), position
    return pts


def grow_face(views: ObjectViews, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int, sign: int,
              limit: float) -> float:
    """How far (metres) the face (`axis`, `sign`) of the box [lo, hi] grows, at most `limit`: slab
    by slab, while the masks claim it, across at most `EDGE_BAND_M` of slabs that fail where one
    beyond passes."""
    grown, tried = 0.0, 0.0
    while tried + STEP_M <= min(MAX_GROW_M, limit) + 1e-9:
        tried += STEP_M
        position = (hi[axis] + tried) if sign > 0 else (lo[axis] - tried)
        world = views.canonical_to_world(_face_grid(lo, hi, axis, position) @ axes)
        ev = evidence(views, world)
        empty = seen_empty(views, world, ev)
        if (ev.claimed & ~empty).mean() >= SLAB_MIN_CLAIMED and empty.mean() <= SLAB_MAX_EMPTY:
            grown = tried
        elif tried - grown >= EDGE_BAND_M - 1e-9:
            break
    return grown


def face_extent(values: np.ndarray, side: int, search_m: float = FACE_SEARCH_M, min_peak: float = FACE_PEAK) -> float:
    """Where the visible surface ends along one axis, on one side (-1: low, +1: high). The extreme
    percentile lies outside a face seen head-on: fused noise and stray voxels put it 2-4 cm out,
    handles 5-7 cm (the seed-1 cabinet's drawers), fused flying pixels up to 11 cm (seed 24).
    Where a face lies within `search_m` inside it (a 1 cm bin holding `min_peak` times the
    window's mean count; 0: wherever the fullest bin is), its position is the median of the
    points within half a centimetre of that face's peak."""
    edge = float(np.percentile(values, EXTENT_PERCENTILE if side < 0 else 100 - EXTENT_PERCENTILE))
    inner = edge - side * search_m
    a, b = min(edge, inner), max(edge, inner)
    window = values[(values >= a) & (values <= b)]
    counts, edges = np.histogram(window, bins=int(round(search_m / 0.01)), range=(a, b))
    if len(window) == 0 or counts.max() < min_peak * counts.mean():
        return edge
    peak = (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1]) / 2
    return float(np.median(window[np.abs(window - peak) <= 0.005]))


def silhouette_iou(views: ObjectViews, corners_world: np.ndarray) -> float:
    """Mean IoU over the views of the box's projection (the convex hull of its corners' pixels)
    and the updated mask; views that see a corner behind the camera are skipped."""
    return hulls_iou(views.poses, views.intrinsics, views.updated_masks, corners_world)


def hulls_iou(poses: np.ndarray, K: Intrinsics, masks: Sequence[np.ndarray], corners_world: np.ndarray,
              group: int = 8) -> float:
    """Mean IoU over the views (`poses`, `K`, `masks`) of the union of the convex hulls of each
    `group` consecutive corners' pixels (8: one box each) and the mask; views that see a corner
    behind the camera, or whose mask is empty, are skipped."""
    ious = []
    for pose, mask in zip(poses, masks):
        px, z = project(corners_world, K, pose)
        if np.any(z <= 0.05) or not mask.any():
            continue
        canvas = np.zeros(mask.shape, np.uint8)
        for k in range(0, len(px), group):
            cv2.fillConvexPoly(canvas, cv2.convexHull(np.round(px[k:k + group]).astype(np.int32)), 1)
        shape = canvas.astype(bool)
        union = (shape | mask).sum()
        ious.append((shape & mask).sum() / union if union else 0.0)
    return float(np.mean(ious)) if ious else 0.0


def fit_solid_box(views: ObjectViews, surface: np.ndarray, frame: AxisFrame, settings: BoxSettings) -> SolidBox | None:
    """The box the evidence supports (see the module doc) for the fused visible `surface`
    (canonical points, `axes.fused_surface`), or None with too little of it."""
    if len(surface) < MIN_POINTS:
        return None
    axes = np.asarray(frame.axes, dtype=np.float64)
    u = surface @ axes.T
    search = (SIDE_FACE_SEARCH_M, SIDE_FACE_SEARCH_M, FACE_SEARCH_M)
    lo = np.array([face_extent(u[:, k], -1, search[k]) for k in range(3)])
    hi = np.array([face_extent(u[:, k], 1, search[k]) for k in range(3)])
    cameras = views.to_canonical(views.poses[:, :3, 3]) @ axes.T
    toward = cameras - (lo + hi) / 2
    toward = (toward / np.linalg.norm(toward, axis=1, keepdims=True)).mean(axis=0)
    floor_u = canonical_floor(views)
    grown, open_faces = [], []
    for axis in range(3):
        for sign in (-1, 1):
            bottom = axis == 2 and sign < 0
            away = not bottom and sign * toward[axis] < AWAY_FROM_CAMERAS
            open_faces.append(away)
            if away:
                grown.append(0.0)
                continue
            limit = MAX_GROW_M if not bottom else (0.0 if floor_u is None else max(0.0, lo[2] - floor_u))
            g = grow_face(views, axes, lo, hi, axis, sign, limit)
            grown.append(g)
    lo = lo - np.array(grown[0::2])
    hi = hi + np.array(grown[1::2])
    box = SolidBox(axes, lo, hi, grown, open_faces, 0.0, 0.0, 0.0, False)
    box.on_faces = float((np.abs(box.sdf(surface)) <= settings.tolerance_m).mean())
    box.silhouette_iou = silhouette_iou(views, views.canonical_to_world(box.corners()))
    inner_lo, inner_hi = lo + settings.tolerance_m, hi - settings.tolerance_m
    if np.all(inner_hi > inner_lo):
        ticks = [np.arange(a + INSIDE_CELL_M / 2, b, INSIDE_CELL_M) for a, b in zip(inner_lo, inner_hi)]
        if all(len(t) for t in ticks):
            grid = np.stack(np.meshgrid(*ticks, indexing="ij"), axis=-1).reshape(-1, 3)
            box.seen_empty = float(seen_empty(views, views.canonical_to_world(grid @ axes)).mean())
    box.confident = (bool(np.all(hi - lo >= MIN_SIDE_M)) and box.on_faces >= settings.min_on_faces and box.silhouette_iou >= settings.min_silhouette_iou
                     and box.seen_empty <= settings.max_seen_empty)
    return box


class Solid(Protocol):
    """What `solid_targets` needs of a fitted solid: the box here, the chair (`priors/chair.py`)."""

    axes: np.ndarray
    open_faces: Sequence[bool]

    @property
    def lo(self) -> np.ndarray: ...

    @property
    def hi(self) -> np.ndarray: ...

    def sdf(self, canonical: np.ndarray) -> np.ndarray: ...


def beyond_open_faces(solid: Solid, canonical: np.ndarray) -> np.ndarray:
    """(P,) bool: canonical points beyond one of the solid's open faces, where it is only a lower
    bound of the object (the back of a box seen from the front)."""
    u = canonical @ solid.axes.T
    beyond = np.zeros(len(u), bool)
    for face, is_open in enumerate(solid.open_faces):
        axis, sign = divmod(face, 2)
        if is_open:
            beyond |= (u[:, axis] > solid.hi[axis]) if sign else (u[:, axis] < solid.lo[axis])
    return beyond


def solid_targets(views: ObjectViews, box: Solid, radius_norm: float, cells: int, truncation: float,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Grid points (P, 3) in the field's normalised frame, in unseen space only, and the solid's
    signed distance there (P,), normalised units clipped to +-`truncation`. Beyond an open face
    (the back, seen from the front) the box is only a lower bound: no "outside" target there, the
    field keeps what the silhouettes say."""
    grid = unseen_grid(views, radius_norm, cells, seed, CLOUD_POINTS)
    canonical = grid * views.scale  # the normalised frame is the canonical one, scaled
    target = box.sdf(canonical) / views.scale
    ok = ~(beyond_open_faces(box, canonical) & (target > 0))
    return grid[ok], np.clip(target[ok], -truncation, truncation)
