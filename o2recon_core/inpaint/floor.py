"""The floor as a depth test: nothing of an object lies below the floor it stands on.

Sketches spill below an object's base behind an occluder, and no camera sees that space as empty
(the occluder hides it), so the free-space check cannot remove it; the floor can. Heights are
measured along the scan's up (`scan/up.py`; z in ScanNet), so the floor is the lowest height at
which a large share of all measured points lie: a sharp peak of the height histogram with almost
nothing below it. Without such a peak (no floor in view) there is no floor test.
"""

from __future__ import annotations

import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Z_UP
from o2recon_core.views import ObjectViews


def estimate_floor(views: ObjectViews, up: np.ndarray = Z_UP, stride: int = 4, bin_m: float = 0.02,
                   min_fraction: float = 0.05, max_below: float = 0.01) -> float | None:
    """Floor height (metres along the unit `up`) from the views' depth, or None when no floor is seen.

    The floor is the lowest `bin_m` height bin holding at least `min_fraction` of the points
    (sampled every `stride` px), provided that under `max_below` of them lie more than 5 cm below.
    """
    K = views.intrinsics
    grid = np.zeros((K.height, K.width), bool)
    grid[::stride, ::stride] = True
    up = np.asarray(up, dtype=np.float64)
    heights = [camera.backproject_depth(views.depths[i], K, views.poses[i], grid)[0] @ up for i in range(len(views))]
    z = np.concatenate(heights) if heights else np.zeros(0)
    if z.size < 100:
        return None
    lo, hi = float(z.min()), float(z.max())
    counts, edges = np.histogram(z, bins=max(1, int(np.ceil((hi - lo) / bin_m))), range=(lo, lo + np.ceil((hi - lo) / bin_m) * bin_m))
    dense = np.nonzero(counts >= min_fraction * z.size)[0]
    if dense.size == 0:
        return None
    b = dense[0]
    near = z[(z >= edges[max(b - 1, 0)]) & (z < edges[min(b + 2, len(edges) - 1)])]
    floor = float(np.median(near))
    if np.count_nonzero(z < floor - 0.05) > max_below * z.size:
        return None
    return floor


def below_floor(depth: np.ndarray, region: np.ndarray, K: camera.Intrinsics, pose: np.ndarray, floor: float,
                margin: float, up: np.ndarray = Z_UP) -> np.ndarray:
    """Pixels of `region` whose depth puts them more than `margin` below the floor (along `up`)."""
    points, pix = camera.backproject_depth(depth, K, pose, region)
    out = np.zeros(region.shape, bool)
    low = points @ np.asarray(up, dtype=np.float64) < floor - margin
    out[pix[low, 0], pix[low, 1]] = True
    return out
