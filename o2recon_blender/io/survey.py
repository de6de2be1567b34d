"""What the panel shows about a scan, computed with numpy only (no bpy, no torch).

- `object_frames`: an object's frames offered for sketching, most hidden first, so the artist sketches where
  the paper's in-painting helps most. With amodal ground truth (generated scenes) the hidden
  fraction is exact; on real scans it is estimated from the mask outline: the share of outline
  pixels where something nearer borders the object (`masks.occluded_outline`, the core's rule for
  suggesting sketch frames; the image border hides nothing there, as in the ground truth).
- `context_cloud`: a subsampled, coloured point cloud of a few frames, with instance ids.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.camera import backproject_depth
from o2recon_core.masks import clean_mask, occluded_outline
from o2recon_core.scan.groundtruth import amodal_dir, amodal_mask
from o2recon_core.scan.scene import Scene


@dataclass(frozen=True)
class FrameInfo:
    frame_id: int
    visible_px: int
    hidden: float  # fraction of the object hidden in this frame (exact or estimated)
    exact: bool  # True when computed from amodal ground truth


def object_frames(scene: Scene, object_id: int, frame_ids: list[int]) -> list[FrameInfo]:
    """The object's frames `frame_ids` (the core's suggestions and training views), most hidden
    first. Reads just those frames, so it is quick on any scan."""
    folder = amodal_dir(scene, object_id)
    out = []
    for fid in frame_ids:
        frame = scene.rgbd(fid)
        mask = clean_mask(frame.instance == object_id)
        px = int(mask.sum())
        if folder is not None:
            amodal = amodal_mask(scene, object_id, fid, folder) | mask
            out.append(FrameInfo(fid, px, 1.0 - px / max(1, int(amodal.sum())), True))
        else:
            out.append(FrameInfo(fid, px, occluded_outline(mask, frame.depth), False))
    out.sort(key=lambda f: (-f.hidden, f.frame_id))
    return out


def spread(items: list[int], count: int) -> list[int]:
    """`count` items evenly spread over `items` (all of them when there are fewer)."""
    if count >= len(items):
        return list(items)
    idx = np.linspace(0, len(items) - 1, count).round().astype(int)
    return [items[i] for i in sorted(set(idx.tolist()))]


def context_cloud(scene: Scene, frame_ids: list[int], stride: int = 4,
                  max_depth_m: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) float32, RGB colours in [0, 1] (N, 3) float32, instance ids (N,) int32."""
    K = scene.depth_intrinsics
    grid = np.zeros((K.height, K.width), bool)
    grid[::stride, ::stride] = True
    pts, cols, ids = [], [], []
    for fid in frame_ids:
        frame = scene.rgbd(fid)
        keep = grid & (frame.depth < max_depth_m)
        p, vu = backproject_depth(frame.depth, K, frame.pose, keep)
        pts.append(p.astype(np.float32))
        cols.append(frame.color[vu[:, 0], vu[:, 1]].astype(np.float32) / 255.0)
        ids.append(frame.instance[vu[:, 0], vu[:, 1]].astype(np.int32))
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
    return np.concatenate(pts), np.concatenate(cols), np.concatenate(ids)
