"""A shelf unit: where an object labelled a shelf shows the top of an open carcass, the hidden
part is the rest of it: side panels and back down to the floor, and boards at the seen boards'
pitch, repeated down to the lowest one above the floor.

A bookshelf behind a sofa shows its upper compartments; silhouettes from one side make the rest
a sack (issue 23). The solid box does not fit (its compartments are seen through) and the seen
normals are too noisy at 3-4 m for the axis frame's confidence (shares 0.44-0.45 against 0.5 on
the fidelity suite's two), although its best yaw is within 1.5 degrees of the true one there.
Decided per object, in that frame (`axes.fit_axis_frame`'s best yaw, z up, canonical metres about
``views.center``):

- *the carcass*: the solid box's outer extent (`solid_box.fit_solid_box`: the fused surface's
  extent, faces grown while the masks claim the slab beyond), standing on the floor
  (`support.floor_height`) where its bottom reached within `FLOOR_REACH_M` of it (a plinth:
  the masks' growth stops at the lowest board over a recessed kick plate), its sides,
  front and back where `_carcass` puts them; its front is the face towards the cameras. Side
  panels `SIDE_M`, a back `BACK_M` thick, full height.
- *the boards*: `BOARD_M` thick, evenly spaced from the lowest, `BOTTOMS_M` above the floor
  (a kick plate `KICK_RECESS_M` behind the front fills that gap), up to the top, and one flush
  with the top where the space above it was seen empty, or at the comb's next board where the
  frames cut the unit (`_top`). Pitch and
  lowest board (counted from the floor, or from where the bottom stopped when that was more
  than `BOARD_REACH_M` above it: there it stopped at a board) are those whose comb best
  correlates (`_board_comb`) with the height histogram
  of the seen horizontal surface inside the carcass: a board's top seen from above, its underside
  from below. The seen range's ends (`RIM_M`) are left out: where the occluder cuts the view
  the fused surface curls into a lip that is as horizontal as a board.
- *tests* (the solid box's thresholds, `BoxSettings`): `on_faces`, the share of the fused
  visible surface within `tolerance_m` of the template's skin (books lower it);
  `silhouette_iou`; `seen_empty`, the share of the carcass's panels and boards that the views or
  the scan's frames saw through (`_seen_empty`: a board put across a seen compartment); and the comb's
  correlation at least `MIN_COMB`. Confidence = on_faces x silhouette_iou.
- *targets*: as the chair's (`solid_box.solid_targets`, and at extraction `extract.solid_sdf`).
  Hidden compartments come out empty: the books a real one holds are not guessed.

The template is a plain bookcase (docs/reconstruction.md says how far that carries); shelves
with doors are a cabinet's business (the solid box), uneven boards get the comb's nearest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.camera import project_to_pixels
from o2recon_core.priors.axes import AxisFrame
from o2recon_core.priors.box_parts import BoxParts, Silhouettes, facing_side, inside_points
from o2recon_core.priors.solid_box import MIN_POINTS, BoxSettings, face_extent, fit_solid_box, seen_empty
from o2recon_core.priors.support import canonical_floor
from o2recon_core.views import ObjectViews

#: The carcass's fixed sizes (metres): side panels, back, boards, and the kick plate's recess.
SIDE_M = 0.02
BACK_M = 0.012
BOARD_M = 0.02
KICK_RECESS_M = 0.02
#: A bottom this close above the floor stands on it (metres): the generator's plinths are 4-8 cm,
#: a real bookcase's up to 10. One more than `BOARD_REACH_M` above it stopped at the lowest board,
#: which the comb then counts from (counted from the floor, the comb put the hidden boards of
#: seeds 5, 26 and 34 at a pitch 1 cm off).
FLOOR_REACH_M = 0.10
BOARD_REACH_M = 0.05
#: The comb's search: board pitch, and the lowest board's height above the bottom (metres).
#: A pitch's error adds up over the hidden boards: 1 mm steps.
PITCHES_M = np.arange(0.2, 0.4505, 0.001)
BOTTOMS_M = np.arange(0.0, 0.1505, 0.002)
#: A lowest board at least this far above the bottom has a kick plate under it (metres).
MIN_KICK_M = 0.03
#: The comb's histogram bin, the seen range's ends left out, and what "horizontal" is.
BIN_M = 0.005
RIM_M = 0.05
HORIZONTAL_COS = 0.85
#: A top board: the comb's boards stay this far below it (metres); it closes the top where the
#: space `ABOVE_M` over the carcass was seen empty at this share.
MIN_GAP_M = 0.05
ABOVE_M = 0.03
MIN_TOP_EMPTY = 0.5
#: Where the frames cut the unit, its top is the first board whose top lies at most this far
#: below the cut (metres: the comb's boards lie up to 2 cm off the seen ones).
CUT_TOLERANCE_M = 0.03
#: The least comb correlation that counts as boards seen.
MIN_COMB = 0.3
#: The carcass's plausible depth and width (metres): narrower is a board, deeper a wardrobe.
DEPTH_RANGE_M = (0.15, 0.8)
MIN_WIDTH_M = 0.3
#: The fused surface's percentile taken as a side's or an open front's edge (its stray voxels
#: left out: 2% at 3-4 m on the fidelity suite's two bookshelves, within 0.4 cm of their sides).
EDGE_PERCENTILE = 2.0
#: How far inside the fused surface's rear extent the back panel's face is searched for
#: (`solid_box.face_extent`, its fullest bin there). Seen through the compartments at 3-4 m, the
#: panel's points spread over several centimetres: seed 36's extent lay 9 cm behind it, and the
#: solid box's search (10 cm, a peak twice the mean) found none and took the extent: the back
#: 7.5 cm too deep.
BACK_SEARCH_M = 0.12
#: The grid the carcass's seen-empty share is judged on (metres).
EMPTY_CELL_M = 0.02


def is_shelf(label: str) -> bool:
    """Whether an object's label names open shelves (bookshelf, shelf, shelves, bookcase)."""
    name = label.lower()
    return "shelf" in name or "shelves" in name or "bookcase" in name


@dataclass
class Shelf(BoxParts):
    """Side panels, a back, boards and a kick plate as axis-aligned boxes in the object's axis
    frame, and how well the evidence fits them."""

    boards: int = 0
    pitch_m: float = 0.0
    comb: float = 0.0  # the boards' comb correlation (`_board_comb`)

    def to_json(self) -> dict:
        return {**super().to_json(), "boards": self.boards, "pitch_m": round(self.pitch_m, 4),
                "comb": round(self.comb, 4)}


def _board_comb(u: np.ndarray, normals: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int,
                anchor: float) -> tuple[float, float, float]:
    """(pitch, lowest board's underside above `anchor`, correlation): the evenly spaced boards
    whose comb (1 inside a board, 0 between) best correlates with the height
    histogram of the seen horizontal surface inside the carcass (its panels left out), over the
    seen range less its ends (see the module doc). Correlation 0 where that cannot be told."""
    other = 1 - axis
    inside = ((u[:, other] > lo[other] + 2 * SIDE_M) & (u[:, other] < hi[other] - 2 * SIDE_M)
              & (u[:, axis] > lo[axis] + BACK_M) & (u[:, axis] < hi[axis] - BACK_M))
    flat = inside & (np.abs(normals[:, 2]) >= HORIZONTAL_COS)
    seen_lo, seen_hi = np.percentile(u[:, 2], [0.5, 99.5])
    edges = np.arange(seen_lo + RIM_M, seen_hi - RIM_M, BIN_M)
    fallback = float(np.median(PITCHES_M)), float(np.median(BOTTOMS_M)), 0.0
    if len(edges) < 3 or flat.sum() < MIN_POINTS:
        return fallback
    density = np.histogram(u[flat, 2], bins=edges)[0].astype(np.float64)
    density -= density.mean()
    if not density.any():
        return fallback
    above = (edges[:-1] + edges[1:]) / 2 - anchor  # the bins' centres above the anchor
    pitch, bottom = np.meshgrid(PITCHES_M, BOTTOMS_M, indexing="ij")
    comb = (np.mod(above[None, None] - bottom[..., None], pitch[..., None]) < BOARD_M).astype(np.float64)
    comb -= comb.mean(axis=-1, keepdims=True)
    norm = np.linalg.norm(comb, axis=-1) * np.linalg.norm(density)
    corr = np.where(norm > 0, comb @ density / np.where(norm > 0, norm, 1.0), 0.0)
    i, j = np.unravel_index(int(np.argmax(corr)), corr.shape)
    return float(pitch[i, j]), float(bottom[i, j]), float(corr[i, j])


def _carcass(u: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, axis: int, front: int
             ) -> tuple[np.ndarray, np.ndarray]:
    """The carcass's outer extent (lo, hi) along the axes: the sides and the front at the
    `EDGE_PERCENTILE` of the fused surface (an open front's board edges and a side panel's front
    edge are thin strips: the solid box's face peak there is the panel's inner face, seen through
    the compartments); the back `BACK_M` behind the back panel's face (`solid_box.face_extent`'s
    fullest bin `BACK_SEARCH_M` deep: the panel seen through the compartments); top and bottom
    the box's."""
    other = 1 - axis
    lo, hi = box_lo.copy(), box_hi.copy()
    lo[other], hi[other] = np.percentile(u[:, other], [EDGE_PERCENTILE, 100 - EDGE_PERCENTILE])
    if front > 0:
        hi[axis] = np.percentile(u[:, axis], 100 - EDGE_PERCENTILE)
        lo[axis] = face_extent(u[:, axis], -1, BACK_SEARCH_M, 0.0) - BACK_M
    else:
        lo[axis] = np.percentile(u[:, axis], EDGE_PERCENTILE)
        hi[axis] = face_extent(u[:, axis], 1, BACK_SEARCH_M, 0.0) + BACK_M
    return lo, hi


def _template(lo: np.ndarray, hi: np.ndarray, axis: int, front: int, pitch: float, bottom: float,
              top_board: bool) -> tuple[np.ndarray, int]:
    """The parts (N, 2, 3) and how many are boards: two side panels and the back (full height),
    the boards from `bottom` above `lo`'s bottom at `pitch` up to the top (with `top_board`, one
    flush with it, the comb's boards at least `MIN_GAP_M` below it), and a kick plate under the
    lowest one; the front is `hi` along `axis` when `front` > 0, else `lo`."""
    other = 1 - axis
    parts = []

    def put(a: tuple[float, float], b: tuple[float, float], z: tuple[float, float]) -> None:
        part = np.zeros((2, 3))
        part[:, axis], part[:, other], part[:, 2] = a, b, z
        parts.append(part)

    depth = (float(lo[axis]), float(hi[axis]))
    width = (float(lo[other]), float(hi[other]))
    height = (float(lo[2]), float(hi[2]))
    put(depth, (width[0], width[0] + SIDE_M), height)
    put(depth, (width[1] - SIDE_M, width[1]), height)
    put((depth[0], depth[0] + BACK_M) if front > 0 else (depth[1] - BACK_M, depth[1]), width, height)
    z, boards = height[0] + bottom, 0
    last = height[1] - (BOARD_M + MIN_GAP_M if top_board else 0.0)
    while z + BOARD_M <= last + 1e-9:
        put(depth, width, (z, z + BOARD_M))
        z, boards = z + pitch, boards + 1
    if top_board:
        put(depth, width, (height[1] - BOARD_M, height[1]))
        boards += 1
    if bottom >= MIN_KICK_M:
        face = depth[1] - KICK_RECESS_M if front > 0 else depth[0] + KICK_RECESS_M
        put((min(face, face - front * BOARD_M), max(face, face - front * BOARD_M)), width,
            (height[0], height[0] + bottom))
    return np.stack(parts), boards


def _top(views: ObjectViews, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray, pitch: float, bottom: float
         ) -> tuple[float, bool]:
    """The carcass's top and whether a board closes it, from the space just above the seen top
    (`ABOVE_M`, over its inner footprint): seen empty at `MIN_TOP_EMPTY`, the seen top is the
    unit's, closed; in fewer than two of the views over at least half of it, the frames cut the
    unit (a camera at eye height 1.5-2 m from a 1.8 m bookcase loses its top): its top is the
    comb's first board whose top lies at most `CUT_TOLERANCE_M` below the cut, which closes the
    compartment the frames saw into (seeds 2, 4, 6, 37, 39, 49 lost 3-34 cm so); otherwise the
    seen top, open (something stood over it)."""
    inner_lo, inner_hi = lo.copy(), hi.copy()
    inner_lo[:2] += SIDE_M
    inner_hi[:2] -= SIDE_M
    inner_lo[2] = inner_hi[2] = hi[2] + ABOVE_M
    above = views.canonical_to_world(inside_points(np.stack([inner_lo, inner_hi])[None], 0.0, EMPTY_CELL_M) @ axes)
    if float(seen_empty(views, above).mean()) >= MIN_TOP_EMPTY:
        return float(hi[2]), True
    frames = np.zeros(len(above), int)
    for pose in views.poses:
        frames[project_to_pixels(above, views.intrinsics, pose)[0]] += 1
    if (frames >= 2).mean() >= 0.5:
        return float(hi[2]), False
    first = lo[2] + bottom + BOARD_M  # the lowest board's top
    k = max(0.0, float(np.ceil((hi[2] - CUT_TOLERANCE_M - first) / pitch)))
    return max(float(hi[2]), float(first + k * pitch)), True


def _seen_empty(views: ObjectViews, axes: np.ndarray, parts: np.ndarray, tolerance: float) -> float:
    """The share of the parts' mid-planes (`inside_points`) seen empty wherever they move within
    half the `tolerance` across their thinnest side: a 2 cm board placed a centimetre off is
    thinner than the views' evidence is sharp; one across a seen compartment is empty at every
    shift."""
    empty = []
    for part in parts:
        mid = inside_points(part[None], 0.0, EMPTY_CELL_M)
        thin = int(np.argmin(part[1] - part[0]))
        always = np.ones(len(mid), bool)
        for shift in (-tolerance / 2, 0.0, tolerance / 2):
            moved = mid.copy()
            moved[:, thin] += shift
            always &= seen_empty(views, views.canonical_to_world(moved @ axes))
        empty.append(always)
    return float(np.concatenate(empty).mean())


def fit_shelf(views: ObjectViews, surface: np.ndarray, normals: np.ndarray, frame: AxisFrame,
              settings: BoxSettings) -> Shelf | None:
    """The shelf unit the evidence supports (see the module doc) for the fused visible `surface`
    (canonical points) and its `normals` (`axes.fused_normals`), or None with too little surface,
    no floor, or no carcass of a shelf's proportions."""
    if len(surface) < MIN_POINTS:
        return None
    floor_u = canonical_floor(views)
    box = fit_solid_box(views, surface, frame, settings)
    if box is None or floor_u is None:
        return None
    axes, u = box.axes, surface @ box.axes.T
    axis, front = facing_side(views, axes, (box.lo + box.hi) / 2)
    lo, hi = _carcass(u, box.lo, box.hi, axis, front)
    size = hi - lo
    if not (DEPTH_RANGE_M[0] <= size[axis] <= DEPTH_RANGE_M[1]) or size[1 - axis] < MIN_WIDTH_M:
        return None
    anchor = float(lo[2]) if lo[2] - floor_u > BOARD_REACH_M else float(floor_u)
    if lo[2] - floor_u <= FLOOR_REACH_M:
        lo[2] = floor_u
    pitch, bottom, comb = _board_comb(u, normals, lo, hi, axis, anchor)
    bottom += anchor - float(lo[2])
    hi[2], closed = _top(views, axes, lo, hi, pitch, bottom)
    parts, boards = _template(lo, hi, axis, front, pitch, bottom, closed)
    shelf = Shelf(axes, parts, 0.0, Silhouettes(views, axes).iou(parts), 0.0, False, boards, pitch, comb)
    shelf.on_faces = float((np.abs(shelf.sdf(surface)) <= settings.tolerance_m).mean())
    shelf.seen_empty = _seen_empty(views, axes, parts, settings.tolerance_m)
    shelf.confident = (comb >= MIN_COMB and shelf.on_faces >= settings.min_on_faces
                       and shelf.silhouette_iou >= settings.min_silhouette_iou
                       and shelf.seen_empty <= settings.max_seen_empty)
    return shelf
