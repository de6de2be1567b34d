"""A contact sheet of the in-painting stage: one group of labelled tiles per frame, downscaled.

Tiles per frame: the original colour, the in-painting mask over it (sketch in magenta, projected
mask in cyan, visible mask outlined in yellow), the in-painted colour, and the updated mask (white)
with the amodal ground-truth outline in green where it is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SKETCH_COLOR = (255, 0, 255)
PROJECTED_COLOR = (0, 220, 255)
VISIBLE_COLOR = (255, 230, 0)
AMODAL_COLOR = (0, 255, 0)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class FrameTiles:
    title: str
    tiles: list[tuple[str, np.ndarray]]  # (label, uint8 RGB image), all the same size


def outline(image: np.ndarray, mask: np.ndarray, color: tuple[int, int, int], thickness: int = 1) -> np.ndarray:
    """`image` with the contours of `mask` drawn on it."""
    out = np.ascontiguousarray(image.copy())
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, color, thickness)
    return out


def tint(image: np.ndarray, mask: np.ndarray, color: tuple[int, int, int], alpha: float = 0.5) -> np.ndarray:
    out = image.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(color, np.float32)
    return np.round(out).astype(np.uint8)


def _label_strip(text: str, width: int, height: int, scale: float) -> np.ndarray:
    strip = np.full((height, width, 3), 32, np.uint8)
    cv2.putText(strip, text, (3, height - 5), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return strip


def render_contact_sheet(frames: list[FrameTiles], tile_width: int = 160, frames_per_row: int = 2,
                         gap: int = 6) -> np.ndarray:
    """One RGB image: frames laid out `frames_per_row` per row, each as a titled row of tiles."""
    if not frames:
        raise ValueError("a contact sheet needs at least one frame")
    h0, w0 = frames[0].tiles[0][1].shape[:2]
    tile_h = max(1, int(round(h0 * tile_width / w0)))
    scale = 0.38 if tile_width < 200 else 0.5
    strip_h = 16 if tile_width < 200 else 20
    groups = []
    for frame in frames:
        cols = []
        for label, img in frame.tiles:
            small = cv2.resize(img, (tile_width, tile_h), interpolation=cv2.INTER_AREA)
            cols.append(np.vstack([_label_strip(label, tile_width, strip_h, scale), small]))
        body = np.hstack([np.pad(c, ((0, 0), (0, 2), (0, 0))) for c in cols])
        title = _label_strip(frame.title, body.shape[1], strip_h + 2, scale + 0.07)
        groups.append(np.vstack([title, body]))
    gh, gw = groups[0].shape[:2]
    rows = []
    for start in range(0, len(groups), frames_per_row):
        row = groups[start:start + frames_per_row]
        row += [np.zeros_like(groups[0])] * (frames_per_row - len(row))
        rows.append(np.hstack([np.pad(g, ((0, gap), (0, gap), (0, 0))) for g in row]))
    return np.vstack(rows)
