"""Binary mask operations used by depth in-painting and mask projection (OpenCV, square kernels).

Kernel sizes in the configuration are given for the ScanNet depth grid (640 px wide) as in the
authors' release; `scaled_kernel` maps them onto smaller or larger grids so that a dilation grows
a mask by the same fraction of the image on a low-resolution test scene as on a real scan.
"""

from __future__ import annotations

from typing import Iterable

import cv2
import numpy as np

REFERENCE_WIDTH = 640


def scaled_kernel(size: int, width: int, reference_width: int | None = REFERENCE_WIDTH) -> int:
    """Odd kernel size for an image `width` px wide (`reference_width=None`: no scaling)."""
    if size <= 1:
        return 1
    if reference_width is None:
        return int(size) | 1
    radius = (size - 1) / 2 * width / reference_width
    return 2 * int(round(radius)) + 1


def _square(size: int) -> np.ndarray:
    return np.ones((size, size), np.uint8)


def dilate(mask: np.ndarray, sizes: Iterable[int]) -> np.ndarray:
    """Dilate a bool mask with square kernels of the given sizes, one after the other."""
    out = mask.astype(np.uint8)
    for s in sizes:
        if s > 1:
            out = cv2.dilate(out, _square(s))
    return out.astype(bool)


def shrink_outline(part: np.ndarray, whole: np.ndarray, radius: int) -> np.ndarray:
    """`part` minus what lies within `radius` px of `whole`'s outer outline (a disc erosion of
    `whole`): where `part` meets the rest of `whole` nothing is taken, so the two stay joined."""
    if radius <= 0:
        return part.astype(bool)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
    inner = cv2.erode(whole.astype(np.uint8), disc, borderType=cv2.BORDER_REPLICATE).astype(bool)
    return part.astype(bool) & inner


def min_filter(values: np.ndarray, sizes: Iterable[int]) -> np.ndarray:
    """Grey erosion (minimum over square windows) of a float32 map: spreads the nearest depth."""
    out = values.astype(np.float32, copy=True)
    for s in sizes:
        if s > 1:
            out = cv2.erode(out, _square(s), borderType=cv2.BORDER_REPLICATE)
    return out


def majority(mask: np.ndarray, min_count: int = 5, size: int = 3) -> np.ndarray:
    """Pixels with at least `min_count` set pixels in their size x size window (itself included).

    Removes isolated splats and closes one-pixel holes; with min_count <= 1 it is a dilation.
    """
    if min_count <= 0:
        return mask.astype(bool)
    counts = cv2.boxFilter(mask.astype(np.float32), -1, (size, size), normalize=False,
                           borderType=cv2.BORDER_CONSTANT)
    return counts >= min_count - 0.5


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def fill_small_holes(mask: np.ndarray, max_area: int) -> np.ndarray:
    """`mask` with its enclosed holes of at most `max_area` pixels filled (4-connected holes)."""
    if max_area <= 0:
        return mask.astype(bool)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask.astype(bool)).astype(np.uint8), connectivity=4)
    H, W = mask.shape
    x, y, w, h, area = (stats[:, k] for k in range(5))
    inner = (x > 0) & (y > 0) & (x + w < W) & (y + h < H) & (area <= max_area)
    inner[0] = False  # label 0: the mask itself
    return mask.astype(bool) | inner[labels]
