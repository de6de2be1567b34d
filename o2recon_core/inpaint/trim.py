"""The sketch trim: what of a painted sketch the scan says cannot be the hidden object.

A hidden pixel is one where something nearer than the object covers it: the frame's depth there
lies in front of the object, or is missing. A sketched pixel where the frame instead sees a
surface clearly *behind* the object (the wall beside a cabinet, the floor past a chair's legs)
cannot be hidden object: it is the brush's spill past what the occluder can hide, and it goes
(`background_spill`). Over the occluder itself nothing in the scan tells spill from object: no
camera sees the space behind a sofa. There the sketch loses, off its outer outline, as much as
the same person's strokes ran past what could be hidden where the scan could see it
(`overpaint_px`), at most the fixed trim. A careful sketch has no background spill and keeps
every pixel; the fixed trim (`sketch_trim_rule="fixed"`) took 3 % of the width off any sketch
and ate a careful sketch's thin parts (issue 23).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from o2recon_core.inpaint.morphology import shrink_outline
from o2recon_core.scan.seen_through import saw_through
from o2recon_core.views import ObjectViews

#: The object's depth behind a pixel is taken as at most the farthest visible depth within this
#: fraction of the image width (a hidden part may lie deeper than the visible pixel next to it).
REFERENCE_RADIUS = 0.05
#: Background spill below this share of the sketched pixels is sensor noise, not a brush's reach.
MIN_SPILL_SHARE = 0.002
#: Spill within this many px of the rest of the sketch is the silhouette's own edge (pixels that
#: mix object and background, a resampled amodal mask's aliasing), not a brush's reach.
EDGE_PX = 2.0
#: The brush's reach: this percentile of the spill's distance from what could be hidden.
REACH_PERCENTILE = 95.0


@dataclass
class SketchTrim:
    """The trimmed sketches and what the trim did, for the report."""

    sketches: dict[int, np.ndarray]
    rule: str
    radius_px: int  # taken off the outer outline
    background_px: dict[int, int]  # per sketched frame: pixels over background behind the object


def farthest_object_depth(depth: np.ndarray, visible: np.ndarray, radius: int) -> np.ndarray:
    """Per pixel, the farthest depth of the object's visible pixels (with depth) within `radius`
    px of the visible pixel nearest to it: an upper bound on the object's depth there (0: the
    object has no measured pixel in the frame)."""
    source = visible & (depth > 0)
    if not source.any():
        return np.zeros(depth.shape, np.float32)
    _, labels = cv2.distanceTransformWithLabels((~source).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(source)
    by_label = np.zeros(int(labels.max()) + 1, np.float32)
    by_label[labels[ys, xs]] = depth[ys, xs]
    nearest = by_label[labels]
    if radius <= 0:
        return nearest
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
    return cv2.dilate(nearest, disc, borderType=cv2.BORDER_REPLICATE)


def background_spill(sketch: np.ndarray, visible: np.ndarray, depth: np.ndarray, margin: float,
                     radius: int) -> np.ndarray:
    """Sketched pixels off the visible mask where the frame saw clearly past the object's
    farthest plausible depth (`farthest_object_depth`; tolerance: margin + 3 sigma)."""
    reference = farthest_object_depth(depth, visible, radius)
    return sketch & ~visible & (reference > 0) & saw_through(reference, depth, margin)


def overpaint_px(sketches: dict[int, np.ndarray], spills: dict[int, np.ndarray],
                 visible: dict[int, np.ndarray]) -> float:
    """How far the strokes ran past what could be hidden: `REACH_PERCENTILE` of the background
    spill's distance (px) from the rest of (sketch OR visible), over all the object's sketches
    (one person painted them) and beyond `EDGE_PX`; 0 when that spill is under `MIN_SPILL_SHARE`
    of the sketch."""
    distances = [np.zeros(0, np.float32)]
    for frame, spill in spills.items():
        if spill.any():
            rest = (sketches[frame] | visible[frame]) & ~spill
            distances.append(cv2.distanceTransform((~rest).astype(np.uint8), cv2.DIST_L2, 5)[spill])
    reach = np.concatenate(distances)
    reach = reach[reach > EDGE_PX]
    if len(reach) == 0 or len(reach) < MIN_SPILL_SHARE * sum(int(s.sum()) for s in sketches.values()):
        return 0.0
    return float(np.percentile(reach, REACH_PERCENTILE))


def trim_sketches(views: ObjectViews, sketches: dict[int, np.ndarray], rule: str, max_fraction: float,
                  margin: float) -> SketchTrim:
    """Each sketch trimmed by `rule` ('spill': the module docstring; 'fixed': `max_fraction` of the
    image width off every sketch's outer outline), never where it meets the visible mask."""
    width = views.intrinsics.width
    cap = int(round(max_fraction * width))
    index = {f: i for i, f in enumerate(views.frame_ids)}
    visible = {f: views.visible_masks[index[f]] for f in sketches}
    spills = {f: np.zeros_like(s) for f, s in sketches.items()}
    radius = cap
    if rule == "spill" and cap > 0:
        reach = int(round(REFERENCE_RADIUS * width))
        spills = {f: background_spill(s, visible[f], views.depths[index[f]], margin, reach)
                  for f, s in sketches.items()}
        radius = min(cap, int(np.ceil(overpaint_px(sketches, spills, visible))))
    trimmed = {}
    for f, s in sketches.items():
        kept = s & ~spills[f]
        trimmed[f] = shrink_outline(kept, kept | visible[f], radius)
    return SketchTrim(trimmed, rule, radius, {f: int(s.sum()) for f, s in spills.items()})
