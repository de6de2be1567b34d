"""An object's instance mask: its clean-up, and the one occlusion rule the core and the add-on share.

numpy and OpenCV only: the Blender add-on calls both in its own process (the panel's frame list
and painting), the core in its survey of a scan (`objects`).

The occlusion rule (`occluded_outline`): the share of the mask's outline where a surface at
least `OCCLUDER_MARGIN_M` nearer meets it. The image border is no occluder, as everywhere else in
the project: ground-truth occlusion, and so the benchmark's and run-scene's `is_occluded`, clips
the amodal mask to the image (`synth/groundtruth.py`), and nothing can be sketched or in-painted
beyond the frame, so a frame where the border cuts the object is no better for sketching.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Something this much nearer than the object next to its outline is taken to hide it (metres).
OCCLUDER_MARGIN_M = 0.03


def clean_mask(mask: np.ndarray, kernel: int = 3) -> np.ndarray:
    """Erode then dilate: removes the thin slivers instance masks leave at depth edges."""
    k = np.ones((kernel, kernel), np.uint8)
    return cv2.dilate(cv2.erode(mask.astype(np.uint8), k), k).astype(bool)


def occluded_outline(mask: np.ndarray, depth: np.ndarray, margin_m: float = OCCLUDER_MARGIN_M) -> float:
    """Share of the mask's outline pixels beside a surface, not the object's, at least
    `margin_m` nearer than the object there: where something in front cuts the object's
    silhouette. Needs no ground truth. The image border is no outline (see the module's doc).
    The object's depth there is its nearest in the 3x3 window: a mask edge pixel often carries
    the background's depth (flying pixels, labels a pixel off the depth edge)."""
    k = np.ones((3, 3), np.uint8)
    z = depth.astype(np.float32)
    far = np.float32(np.inf)
    object_near = cv2.erode(np.where(mask & (z > 0), z, far), k)
    outline = mask & ~cv2.erode(mask.astype(np.uint8), k).astype(bool) & np.isfinite(object_near)
    n = int(outline.sum())
    if not n:
        return 0.0
    other_near = cv2.erode(np.where(~mask & (z > 0), z, far), k)
    return float((outline & (other_near < object_near - margin_m)).sum() / n)
