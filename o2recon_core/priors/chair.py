"""A chair: where the seen part of an object is an upright board (a backrest), the hidden part is
a seat on four legs, fitted to the in-painted masks.

Behind a table, a chair shows its backrest and, under the table top, perhaps the feet of its
legs. Silhouettes from one side make the rest one skirt (issue 23); the solid box does not fit
(the space under a seat is seen empty, a backrest is a board). This prior is decided per object,
in the object's axis frame (`axes.fit_axis_frame`, z up, canonical metres about ``views.center``),
and only when the solid box was not confident:

- *the board*: the top `BOARD_BAND_M` of the fused visible surface (`axes.fused_surface`) is
  thin along one horizontal axis (at most `MAX_BOARD_M`). That is the backrest; its seen face is
  the median of those points along the axis, its width their extent along the other one.
- *the template*: the board, from the seat up to the seen top, `BACK_M` thick behind its seen
  face; a seat `SEAT_M` thick, as wide as the board or up to `OVERHANGS_M` wider on each side,
  reaching `depth` from the board's back on one side; four `LEG_M` square legs at the seat's
  corners, or moved in from them (`LEG_INSETS_M`) where less of them was seen empty or more of
  the seen surface lies on them, down to the floor (`support.floor_height`).
- *the search*: over the side (towards the cameras or away), the seat's depth, height and
  overhang, for the best mean IoU of the template's projection with the updated masks (at most
  `box_parts.MASK_WIDTH` pixels wide: 640 x 480 masks 4 times smaller, enough for a 5 cm leg at 3 m),
  less the share of the seat and legs seen empty (none may exceed `max_seen_empty`; this is what
  tells a seat in front of a backrest from one behind it), less `PULL_PER_M` per metre the seat
  strays from `SEAT_HEIGHT_M` and from being as deep as it is wide, and per metre of overhang:
  re-projected masks lose thin legs and a seat behind its backrest hides in the backrest's
  projection, so where the masks cannot tell, a dining chair's proportions do.
- *tests* (the solid box's thresholds, `BoxSettings`): `on_faces`, the share of the fused visible
  surface within `tolerance_m` of the template's skin (seen legs must stand where its legs
  are); `silhouette_iou`; `seen_empty`, the share of the seat's and the legs' inside that the
  views or the scan's frames saw through (the backrest is seen: its slats may be gaps).
  Confidence = on_faces x silhouette_iou.
- *targets*: as the box's (`solid_box.solid_targets`), its signed distance in unseen space
  only: inside the seat and legs, and empty between and under them, where a skirt grows.
  Extraction (`extract.solid_sdf`) goes further: the template's SDF stands in for the
  field's, and the fused depth is blended over it where it was seen. The field, taught by masks
  that cover the gaps between legs, grew a skirt there even with these targets.

The template is the generated panel chair's form (docs/reconstruction.md says how far that
carries): on real chairs with splayed legs, a pedestal or arms it is only an approximation, and
armchairs' thick backs fail the board test.
"""

from __future__ import annotations

import itertools

import numpy as np

from o2recon_core.priors.axes import AxisFrame
from o2recon_core.priors.box_parts import BoxParts, EmptyGrid, Silhouettes, template_frame
from o2recon_core.priors.solid_box import INSIDE_CELL_M, BoxSettings, box_sdf
from o2recon_core.views import ObjectViews

#: The top band of the seen surface that must be a board, and the thickest board (metres).
BOARD_BAND_M = 0.2
MAX_BOARD_M = 0.10
#: The template's fixed sizes (metres): backrest and seat thickness, leg side.
BACK_M = 0.04
SEAT_M = 0.05
LEG_M = 0.05
#: The search: seat depth from the board's back, and seat height above the floor and below the top.
DEPTHS_M = np.arange(0.25, 0.801, 0.025)
SEAT_STEP_M = 0.02
MIN_SEAT_M = 0.3  # above the floor: the heights people sit at
MAX_SEAT_M = 0.6
MIN_BACK_M = 0.15  # the seat below the seen top
#: Where the masks cannot tell (a seat behind its backrest hides in the backrest's projection;
#: thin legs drop out of re-projected masks), the seat is at a dining chair's height and as
#: deep as it is wide: a template's IoU loses `PULL_PER_M` per metre it strays from those.
SEAT_HEIGHT_M = 0.45
PULL_PER_M = 0.3
#: The difference in seen-through share that decides the seat's side on its own.
SIDE_MARGIN = 0.05
#: How much wider than the board the seat may be, on either side (metres).
OVERHANGS_M = (0.0, 0.02, 0.04, 0.06)
#: How far in from the seat's corners a leg may stand, along each horizontal axis (metres).
LEG_INSETS_M = (0.0, 0.02, 0.04, 0.06)
#: Part names, in `Chair.parts` order.
PARTS = ("back", "seat", "leg", "leg", "leg", "leg")


def is_chair(label: str) -> bool:
    """Whether an object's label names a chair (chair, armchair, office chair, ...): ScanNet's
    instance labels say what the object is, and only a chair gets this template."""
    return "chair" in label.lower()


class Chair(BoxParts):
    """A backrest, a seat and four legs (`PARTS`) as axis-aligned boxes in the object's axis
    frame, and how well the evidence fits them."""

    def to_json(self) -> dict:
        seat = self.parts[1]
        return {**super().to_json(), "part_names": list(PARTS),
                "seat_height_m": round(float(seat[1, 2] - self.lo[2]), 4)}


def _template(axis: int, face: float, toward: int, side: int, depth: float, seat: float, top: float, floor: float,
              width: tuple[float, float], overhang: float = 0.0) -> np.ndarray:
    """The parts (6, 2, 3) for a board along `axis` whose seen face is at `face`, facing the cameras
    on side `toward` (+-1), the seat on `side` (+-1) of it, `overhang` wider than the board on
    either side (a back of a few bars between posts is narrower than its seat)."""
    other = 1 - axis
    back_lo, back_hi = sorted((face, face - toward * BACK_M))
    start = back_lo if side > 0 else back_hi  # the seat begins at the board's far side
    seat_lo, seat_hi = sorted((start, start + side * depth))
    parts = np.zeros((6, 2, 3))

    def put(k: int, a: tuple[float, float], b: tuple[float, float], z: tuple[float, float]) -> None:
        parts[k, 0, axis], parts[k, 1, axis] = a
        parts[k, 0, other], parts[k, 1, other] = b
        parts[k, 0, 2], parts[k, 1, 2] = z

    put(0, (back_lo, back_hi), width, (seat, top))
    seat_w = (width[0] - overhang, width[1] + overhang)
    put(1, (seat_lo, seat_hi), seat_w, (seat - SEAT_M, seat))
    k = 2
    for a in ((seat_lo, seat_lo + LEG_M), (seat_hi - LEG_M, seat_hi)):
        for b in ((seat_w[0], seat_w[0] + LEG_M), (seat_w[1] - LEG_M, seat_w[1])):
            put(k, a, b, (floor, seat - SEAT_M))
            k += 1
    return parts


def _leg_shifts(parts: np.ndarray, axis: int, empty: EmptyGrid, surface_u: np.ndarray, margin: float) -> np.ndarray:
    """(4, 3): how far each leg moves in from its corner (`LEG_INSETS_M` along each horizontal
    axis): to where the least of it was seen empty and, among those, where most seen surface lies
    on it (a leg's foot seen under a table). Judged on the legs' lowest `MIN_SEAT_M`, which every
    seat height shares, so one answer serves all of them."""
    seat_lo = parts[1, 0]
    low = surface_u[surface_u[:, 2] < parts[2, 0, 2] + MIN_SEAT_M]
    shifts = np.zeros((4, 3))
    for k in range(2, 6):
        lo, hi = parts[k, 0], parts[k, 1].copy()
        hi[2] = min(hi[2], lo[2] + MIN_SEAT_M)
        step = np.where(np.isclose(lo[:2], seat_lo[:2]), 1.0, -1.0)  # inwards, per horizontal axis
        best_key = None
        for da, db in itertools.product(LEG_INSETS_M, LEG_INSETS_M):
            shift = np.zeros(3)
            shift[:2] = step * (np.array([da, db]) if axis == 0 else np.array([db, da]))
            on = int((box_sdf(low, lo + shift, hi + shift) <= margin).sum()) if len(low) else 0
            key = (empty.share(np.stack([lo + shift, hi + shift])[None], margin / 2), -on, da + db)
            if best_key is None or key < best_key:
                best_key, shifts[k - 2] = key, shift
    return shifts


def _sides(empty: EmptyGrid, axis: int, face: float, toward: int, top: float, floor: float,
           width: tuple[float, float]) -> tuple[int, ...]:
    """The sides of the board the seat may be on: the one whose seat, at `SEAT_HEIGHT_M` and as
    deep as wide, was seen through less by `SIDE_MARGIN` (a seat in front of a backrest seen from
    the front is seen through where there is none), or both where neither is told apart."""
    seat = floor + SEAT_HEIGHT_M
    shares = {side: empty.share(_template(axis, face, toward, side, width[1] - width[0], seat, top, floor, width)[1:2], 0.0)
              for side in (toward, -toward)}
    if abs(shares[toward] - shares[-toward]) <= SIDE_MARGIN:
        return (toward, -toward)
    return (min(shares, key=shares.__getitem__),)


def _empty_grid(views: ObjectViews, axes: np.ndarray, axis: int, face: float, width: tuple[float, float],
                floor: float, top: float) -> EmptyGrid:
    """Seen-empty answers over every template the search may try."""
    reach = float(DEPTHS_M.max()) + BACK_M + INSIDE_CELL_M
    lo, hi = np.zeros(3), np.zeros(3)
    lo[axis], hi[axis] = face - reach, face + reach
    lo[1 - axis], hi[1 - axis] = width[0] - max(OVERHANGS_M), width[1] + max(OVERHANGS_M)
    lo[2], hi[2] = floor, top
    return EmptyGrid(views, axes, lo, hi)


def fit_chair(views: ObjectViews, surface: np.ndarray, frame: AxisFrame, settings: BoxSettings) -> Chair | None:
    """The chair the evidence supports (see the module doc) for the fused visible `surface`
    (canonical points), or None where there is no board on top, no floor or too little surface."""
    start = template_frame(views, surface, frame)
    if start is None:
        return None
    floor_u, axes = start
    u = surface @ axes.T
    top = float(np.percentile(u[:, 2], 99.5))
    upper = u[u[:, 2] > top - BOARD_BAND_M]
    spread = [float(np.percentile(upper[:, k], 95) - np.percentile(upper[:, k], 5)) for k in range(2)]
    axis = int(np.argmin(spread))
    if spread[axis] > MAX_BOARD_M or top - floor_u < MIN_SEAT_M + MIN_BACK_M + SEAT_M:
        return None
    other = 1 - axis
    face = float(np.median(upper[:, axis]))
    width = (float(np.percentile(upper[:, other], 0.5)), float(np.percentile(upper[:, other], 99.5)))
    cameras = views.to_canonical(views.poses[:, :3, 3]) @ axes.T
    toward = 1 if float(np.mean(cameras[:, axis] - face)) > 0 else -1
    silhouettes = Silhouettes(views, axes)
    empty = _empty_grid(views, axes, axis, face, width, floor_u, top)
    best, best_iou, best_score = None, 0.0, -np.inf
    seats = np.arange(floor_u + MIN_SEAT_M + SEAT_M, min(top - MIN_BACK_M, floor_u + MAX_SEAT_M) + 1e-9, SEAT_STEP_M)
    shifts: dict[tuple, np.ndarray] = {}
    for side, depth, overhang, seat in itertools.product(_sides(empty, axis, face, toward, top, floor_u, width),
                                                         DEPTHS_M, OVERHANGS_M, seats):
        parts = _template(axis, face, toward, side, float(depth), float(seat), top, floor_u, width, overhang)
        key = (side, float(depth), overhang)
        if key not in shifts:
            shifts[key] = _leg_shifts(parts, axis, empty, u, settings.tolerance_m)
        parts[2:] += shifts[key][:, None, :]
        share = empty.share(parts[1:], settings.tolerance_m / 2)
        if share > settings.max_seen_empty:
            continue
        iou = silhouettes.iou(parts)
        score = iou - share - PULL_PER_M * (abs(seat - floor_u - SEAT_HEIGHT_M) + overhang
                                            + abs(depth - (width[1] - width[0] + 2 * overhang)))
        if score > best_score:
            best, best_iou, best_score = parts, iou, score
    if best is None:
        return None
    chair = Chair(axes, best, 0.0, best_iou, 0.0, False)
    chair.on_faces = float((np.abs(chair.sdf(surface)) <= settings.tolerance_m).mean())
    chair.seen_empty = empty.share(best[1:], settings.tolerance_m / 2)
    chair.confident = (chair.on_faces >= settings.min_on_faces and chair.silhouette_iou >= settings.min_silhouette_iou
                       and chair.seen_empty <= settings.max_seen_empty)
    return chair
