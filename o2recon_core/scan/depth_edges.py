"""Which depth pixels at depth edges to distrust: flying pixels, and background beside an edge.

Depth sensors return, along every depth jump, pixels whose depth is a mix of the near and the
far surface (a Kinect's, a structured-light or a time-of-flight sensor's "flying pixels"), one
or two pixels wide. Fused or fitted as they are, each one is a point floating between the two
surfaces, and a field that must pass through them grows fins along the viewing rays (issue 23:
a real scan of a slatted chair). A real surface, however thin, is the nearest thing in its
window and continues into a neighbour at about its own depth; a flying pixel lies behind the
near side of its jump, or matches no neighbour. This module is the one place that rule lives:
`objects.load_object_views` applies it to every frame it reads, so TSDF fusion, the object's
fused points, the depth and SDF losses and the seen-through evidence all see the same depth.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Flying pixels come 1-2 px wide on a 640 px wide depth image (ScanNet's); a smaller image
#: of the same sensor is searched over proportionally fewer pixels, never under one.
EDGE_RADIUS_PX, NATIVE_WIDTH = 2, 640


def edge_radius(width: int) -> int:
    """Pixels around a pixel searched for a nearer surface on a depth image `width` px wide."""
    return max(1, int(round(EDGE_RADIUS_PX * width / NATIVE_WIDTH)))


def unreliable_depth(depth: np.ndarray, relative_jump: float, radius: int | None = None) -> np.ndarray:
    """Valid pixels (depth > 0) to drop: more than `relative_jump` of their depth behind a valid
    pixel within `radius` px (default `edge_radius` of the image's width), or with no valid
    8-neighbour within that of their depth.

    The threshold is relative, so it grows with depth as the sensor's noise does. The near side
    of a jump is kept: a slat two pixels wide in front of a far wall stays whole (its pixels are
    the nearest around them and continue along the slat). Holes (0) are ignored. A
    `relative_jump` of 0 keeps every pixel.
    """
    z = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(z) & (z > 0)
    if relative_jump <= 0:
        return np.zeros(z.shape, bool)
    z = np.where(valid, z, np.float32(0))
    zv = np.where(valid, z, np.float32(np.inf))
    size = 2 * (edge_radius(z.shape[1]) if radius is None else radius) + 1
    nearest = cv2.erode(zv, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
    tol = np.float32(relative_jump) * z
    behind = (z - nearest) > tol
    padded = np.pad(zv, 1, constant_values=np.inf)
    h, w = z.shape
    supported = np.zeros(z.shape, bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                supported |= np.abs(padded[1 + dv:1 + dv + h, 1 + du:1 + du + w] - z) <= tol
    return valid & (behind | ~supported)


def drop_depth_edges(depth: np.ndarray, relative_jump: float) -> np.ndarray:
    """`depth` with `unreliable_depth` set to 0 (a new float32 array)."""
    z = np.asarray(depth, dtype=np.float32)
    return np.where(unreliable_depth(z, relative_jump), np.float32(0), z)
