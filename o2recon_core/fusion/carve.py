"""Carving: no surface where the scan's frames saw through.

The field completes what nobody saw, and where the in-painted masks spill it bulges: under a
chair's seat, past an occluder's end. Much of that space was seen empty by some frame of the
scan, if not by the object's own views (`scan/seen_through.py`). Before marching cubes, every
sample that at least two frames saw through gets an SDF of at least one voxel, so the level set
runs between it and the field's inside: the completion keeps only what no frame contradicts, the
visual hull of free space intersected with the field. Surfaces the sensor saw are never seen
through, so nothing observed is carved; only samples where the SDF is below the carve value are
tested, which keeps the cost to a few seconds at 128^3.
"""

from __future__ import annotations

import numpy as np

from o2recon_core.mesh import Grid
from o2recon_core.scan.seen_through import MIN_FRAMES, SeenThrough


def carve_seen_through(sdf: np.ndarray, grid: Grid, seen: SeenThrough, margin_m: float,
                       min_frames: int = MIN_FRAMES, chunk: int = 1 << 20) -> tuple[np.ndarray, float]:
    """`sdf` (metres) on a world `grid` with the seen-through samples lifted to at least one
    voxel, and the share of the grid carved."""
    out = np.asarray(sdf, dtype=np.float32).copy()
    flat = out.reshape(-1)
    lift = np.float32(grid.voxel_size)
    candidates = np.flatnonzero(flat < lift)
    if len(candidates) == 0 or len(seen.frame_ids) == 0:
        return out, 0.0
    carved = 0
    for start in range(0, len(candidates), chunk):  # chunks: coordinates of every candidate were GBs at 384^3
        part = candidates[start:start + chunk]
        empty = seen.empty(grid.coords(part), margin_m, min_frames)
        flat[part[empty]] = lift
        carved += int(empty.sum())
    return out, carved / flat.size
