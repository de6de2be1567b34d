"""Depth in-painting of the sketched frames with repeat-and-select (paper, supplementary S5).

The object's depth (sensor depth inside the visible mask) is written as an 8-bit grey image,
scaled by 1.1 x its maximum; the fill mask is (sketch OR object) where that depth is 0, dilated
3x3 twice; the backend in-paints it N times with different seeds and the sample with the most
valid (non-zero) pixels in the fill region wins. Measured depth is kept wherever it exists: only
the holes take the in-painted values.

A deterministic backend (the classical fill) gives N identical samples; the N runs still happen,
so the selection is the same code path for every backend, and the first sample wins ties.

`inpaint_upright_depth` fills the same holes in another parametrisation: the level range
(`camera.level_range`, distance ahead of the camera along the floor plane, horizontal meaning
perpendicular to the scan's up), which is constant down a vertical face where z-depth is not. A
z-depth fill continues a cabinet's visible top at the top's depth, so the hidden lower front
comes out too near a camera that looks down at it; a range fill keeps that front vertical.
"""

from __future__ import annotations

from dataclasses import dataclass

import dataclasses

import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.inpaint.backends import Inpainter
from o2recon_core.inpaint.morphology import dilate

DEPTH_HEADROOM = 1.1


@dataclass
class DepthInpainting:
    depth: np.ndarray  # (H, W) float32 metres: measured object depth plus the in-painted holes
    fill_mask: np.ndarray  # (H, W) bool: where the backend was asked to fill
    valid_counts: list[int]  # per sample: valid pixels in the fill region
    chosen: int  # index of the selected sample


def depth_to_grey(depth: np.ndarray) -> tuple[np.ndarray, float]:
    """8-bit grey image of a depth map and the metres that grey 255 stands for (1.1 x max)."""
    dmax = float(depth.max()) if depth.size else 0.0
    if dmax <= 0:
        return np.zeros(depth.shape, np.uint8), 1.0
    full = DEPTH_HEADROOM * dmax
    grey = np.clip(np.round(depth / full * 255.0), 0, 255).astype(np.uint8)
    grey[(depth > 0) & (grey == 0)] = 1  # a measured pixel never reads as 'invalid'
    return grey, full


def grey_to_depth(grey: np.ndarray, full: float) -> np.ndarray:
    return grey.astype(np.float32) * np.float32(full / 255.0)


def depth_fill_mask(object_depth: np.ndarray, sketch: np.ndarray, dilations: tuple[int, ...]) -> np.ndarray:
    """(sketch OR object) where the object depth is 0, dilated (the release: 3x3 twice)."""
    holes = sketch & ~(object_depth > 0)
    return dilate(holes, dilations)


def select_sample(samples: list[np.ndarray], region: np.ndarray) -> tuple[int, list[int]]:
    """Index of the sample with the most non-zero pixels in `region` (first wins ties), and the counts."""
    counts = [int(np.count_nonzero(s[region])) for s in samples]
    return int(np.argmax(counts)), counts


def inpaint_depth(depth: np.ndarray, visible: np.ndarray, sketch: np.ndarray, backend: Inpainter,
                  prompt: str, samples: int, seed: int,
                  dilations: tuple[int, ...] = (3, 3)) -> DepthInpainting:
    """Complete the object's depth inside `sketch` (repeat-and-select over `samples` seeds)."""
    object_depth = np.where(visible, depth, 0).astype(np.float32)
    grey, full = depth_to_grey(object_depth)
    fill = depth_fill_mask(object_depth, sketch | visible, dilations)
    if not fill.any():
        return DepthInpainting(object_depth, fill, [], 0)
    outputs = [backend.inpaint(grey, fill, prompt, seed + i) for i in range(samples)]
    chosen, counts = select_sample(outputs, fill)
    completed = grey_to_depth(outputs[chosen], full)
    out = np.where(object_depth > 0, object_depth, np.where(fill, completed, 0)).astype(np.float32)
    return DepthInpainting(out, fill, counts, chosen)


def inpaint_upright_depth(depth: np.ndarray, visible: np.ndarray, sketch: np.ndarray, K: Intrinsics,
                          pose: np.ndarray, backend: Inpainter, prompt: str, samples: int, seed: int,
                          dilations: tuple[int, ...] = (3, 3),
                          up: np.ndarray = camera.Z_UP) -> DepthInpainting:
    """`inpaint_depth` on the level range (horizontal: perpendicular to the scan's `up`) instead
    of z-depth (see the module docstring)."""
    ranges = camera.level_range(depth, K, pose, visible, up)
    result = inpaint_depth(ranges, visible, sketch, backend, prompt, samples, seed, dilations)
    filled = camera.depth_from_level_range(result.depth, K, pose, ~visible, up)
    out = np.where(visible & (depth > 0), depth, filled).astype(np.float32)
    return dataclasses.replace(result, depth=out)
