"""Templates made of axis-aligned boxes (the chair's seat and legs, the shelf unit's carcass):
what they share, so that each template module holds only its own form and search.

- `BoxParts`: a union of boxes in an object's axis frame, its SDF and how well the evidence
  fits it (the `solid_box.Solid` protocol that training's targets and extraction read);
- `Silhouettes`: the updated masks shrunk, to score many templates' projections quickly;
- `EmptyGrid`: seen-empty answers (`solid_box.seen_empty`) on a grid over a search's reach,
  looked up by nearest cell, so that a search of thousands of templates asks the views once;
- `template_frame` and `facing_side`: where a template stands and which side faces the cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from o2recon_core.camera import Intrinsics
from o2recon_core.priors.axes import AxisFrame
from o2recon_core.priors.solid_box import INSIDE_CELL_M, MIN_POINTS, box_corners, box_sdf, hulls_iou, seen_empty
from o2recon_core.priors.support import canonical_floor
from o2recon_core.views import ObjectViews

#: The masks are compared shrunk by a whole factor to at most this width (pixels): 640 x 480
#: masks 4 times smaller, enough for a 5 cm leg at 3 m.
MASK_WIDTH = 160


@dataclass
class BoxParts:
    """Axis-aligned boxes in the object's axis frame, and how well the evidence fits their union."""

    axes: np.ndarray  # (3, 3) rows: the frame's axes in canonical coordinates (z up)
    parts: np.ndarray  # (N, 2, 3): per part, its low and high corner along the axes
    on_faces: float
    silhouette_iou: float
    seen_empty: float
    confident: bool

    #: No face of a template is only a lower bound: its every side is fitted to the evidence.
    open_faces = (False,) * 6

    @property
    def confidence(self) -> float:
        return self.on_faces * self.silhouette_iou

    def sdf(self, canonical: np.ndarray) -> np.ndarray:
        """Signed distance (P,) in metres of canonical points (P, 3) to the union of the parts."""
        u = np.asarray(canonical, dtype=np.float64) @ self.axes.T
        return np.min([box_sdf(u, lo, hi) for lo, hi in self.parts], axis=0)

    @property
    def lo(self) -> np.ndarray:
        return self.parts[:, 0].min(axis=0)

    @property
    def hi(self) -> np.ndarray:
        return self.parts[:, 1].max(axis=0)

    @classmethod
    def from_json(cls, entry: dict) -> "BoxParts":
        """The template `to_json` wrote (under its key in `WORK/priors/priors.json`)."""
        return cls(np.asarray(entry["yaw_axes"], dtype=np.float64), np.asarray(entry["parts_m"], dtype=np.float64),
                   float(entry["on_faces"]), float(entry["silhouette_iou"]), float(entry["seen_empty"]),
                   bool(entry["confident"]))

    def to_json(self) -> dict:
        return {"yaw_axes": np.round(self.axes, 4).tolist(), "parts_m": np.round(self.parts, 4).tolist(),
                "size_m": np.round(self.hi - self.lo, 4).tolist(),
                "on_faces": round(self.on_faces, 4), "silhouette_iou": round(self.silhouette_iou, 4),
                "seen_empty": round(self.seen_empty, 4), "confidence": round(self.confidence, 4),
                "confident": bool(self.confident)}


def template_frame(views: ObjectViews, surface: np.ndarray, frame: AxisFrame) -> tuple[float, np.ndarray] | None:
    """(floor, axes): where a template fitted to the fused `surface` stands (`support.canonical_floor`)
    and the frame's axes as rows; None with fewer than `MIN_POINTS` points or no floor known."""
    if len(surface) < MIN_POINTS:
        return None
    floor_u = canonical_floor(views)
    return None if floor_u is None else (floor_u, np.asarray(frame.axes, dtype=np.float64))


def facing_side(views: ObjectViews, axes: np.ndarray, centre: np.ndarray) -> tuple[int, int]:
    """(axis, side): the horizontal axis of the frame `axes` along which the cameras, on average,
    look at `centre` (axis coordinates), and the side (+-1) of it they are on: a template's front."""
    cameras = views.to_canonical(views.poses[:, :3, 3]) @ np.asarray(axes).T
    toward = (cameras - centre)[:, :2]
    toward = (toward / np.linalg.norm(toward, axis=1, keepdims=True)).mean(axis=0)
    axis = int(np.argmax(np.abs(toward)))
    return axis, (1 if toward[axis] > 0 else -1)


def inside_points(parts: np.ndarray, margin: float, cell: float = INSIDE_CELL_M) -> np.ndarray:
    """Points (P, 3), axis coordinates, on a `cell` grid inside the parts shrunk by `margin`
    (thin parts: their mid-plane)."""
    out = []
    for lo, hi in parts:
        ticks = []
        for a, b in zip(lo + margin, hi - margin):
            ticks.append(np.arange(a + cell / 2, b, cell) if b - a > cell else np.array([(a + b) / 2]))
        out.append(np.stack(np.meshgrid(*ticks, indexing="ij"), axis=-1).reshape(-1, 3))
    return np.concatenate(out)


class Silhouettes:
    """The updated masks shrunk to `MASK_WIDTH`, to score many templates' projections quickly."""

    def __init__(self, views: ObjectViews, axes: np.ndarray) -> None:
        K = views.intrinsics
        step = max(1, K.width // MASK_WIDTH)
        s = 1.0 / step
        self.K = Intrinsics(K.fx * s, K.fy * s, K.cx * s, K.cy * s, -(-K.width // step), -(-K.height // step))
        self.views, self.axes = views, axes
        self.masks = [cv2.resize(m.astype(np.uint8), (self.K.width, self.K.height), interpolation=cv2.INTER_AREA) > 0
                      for m in views.updated_masks]

    def iou(self, parts: np.ndarray) -> float:
        """Mean IoU over the views of the union of the parts' projections and the mask
        (`solid_box.hulls_iou`)."""
        corners = self.views.canonical_to_world(np.concatenate([box_corners(lo, hi) for lo, hi in parts]) @ self.axes)
        return hulls_iou(self.views.poses, self.K, self.masks, corners)


class EmptyGrid:
    """Seen-empty answers (`solid_box.seen_empty`) on a `cell` grid over [lo, hi] (axis
    coordinates), looked up by nearest cell."""

    def __init__(self, views: ObjectViews, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 cell: float = INSIDE_CELL_M) -> None:
        self.lo, self.cell = np.asarray(lo, dtype=np.float64), cell
        self.shape = np.maximum(1, np.ceil((np.asarray(hi) - self.lo) / cell).astype(int))
        ticks = [self.lo[k] + (np.arange(self.shape[k]) + 0.5) * cell for k in range(3)]
        grid = np.stack(np.meshgrid(*ticks, indexing="ij"), axis=-1).reshape(-1, 3)
        self.empty = seen_empty(views, views.canonical_to_world(grid @ axes)).reshape(tuple(self.shape))

    def share(self, parts: np.ndarray, margin: float) -> float:
        """The share of the parts' inside (`inside_points` on this grid's cell) seen empty."""
        cells = np.floor((inside_points(parts, margin, self.cell) - self.lo) / self.cell).astype(int)
        cells = np.clip(cells, 0, self.shape - 1)
        return float(self.empty[cells[:, 0], cells[:, 1], cells[:, 2]].mean())
