"""An upholstered seat (a sofa, an armchair): where an object labelled one shows a seat between
arms in front of a backrest, the hidden part is the rest of that block: the back's rear face,
the far arm, the base down to its legs.

Seen from the room, a sofa shows its seat, the tops and inner faces of its arms and the front of
its back; its rear and its far side no camera sees, and silhouettes from the front make them a
sack (issue 23). The solid box does not fit (the space over the seat is seen empty). Decided per
object, in the axis frame's best yaw (`axes.fit_axis_frame`; a cushioned sofa's normals miss its
confidence, not its yaw), z up, canonical metres about ``views.center``:

- *the block*: the fused surface's extent (its `EDGE_PERCENTILE`; the solid box's face search
  finds the arms' inner faces), standing on the floor (`support.floor_height`) where it reached
  within `FLOOR_REACH_M` of it (legs), its bottom grown down towards it while the masks claim
  the slab below (`solid_box.grow_face`: a table in front hides it); its front is the face
  towards the cameras, its rear is the back's (below).
- *the seat*: the height (`_peak`) of the seen upward surface over the block's middle
  (`MIDDLE`), and its width the extent of the seen surface at that height there: the arms are
  what lies beyond it on either side, as high as the seen upward surface over them (none where
  the seat reaches a side). Each side then grows to the seen surface's reach past it (`_reach`:
  a rolled arm's outer face is seen in a sparse fringe at grazing angles), as far as the masks
  claim the slab beyond up to the arm's top (`solid_box.grow_face`, at most `MAX_SIDE_GROW_M`);
  neither alone: behind a cabinet beside the arm the masks claim the slab past it too, and a
  box arm's fused noise reaches 1-3 cm past its face where the view beyond is seen empty.
- *the back*: its front face the median depth of the seen forward-facing surface above the
  seat, over the seat's width; up to the block's top, down to the base. Its rear, which no
  camera sees, starts at the seen surface's rearmost reach (`_reach`: the top of the back and
  the arms' ends are seen only at grazing angles, so a percentile of all the points falls
  5-14 cm short of them) and is searched behind it (`REAR_STEP_M` steps, `BACK_RANGE_M` thick)
  for the best mean IoU of the template's projection with the updated masks less `PULL_PER_M`
  per metre it grows.
- *the base*: from the lowest level where the strip just behind the front stops being seen
  empty (`_base_height`); under it, where that is above the floor by more than `MIN_LEGS_M`,
  four `LEG_M` legs `LEG_INSET_M` in from the corners.
- *tests* (the solid box's thresholds, `BoxSettings`): `on_faces`, the share of the fused
  visible surface within `tolerance_m` of the template's skin; `silhouette_iou`; `seen_empty`,
  the share of the base's, the arms' and the back's inside that the views or the scan's frames
  saw through (a seat put over a seen-empty one). Confidence = on_faces x silhouette_iou.
- *targets and extraction*: as the chair's (`solid_box.solid_targets`, `extract.solid_sdf`).

The template is the generated upholstered sofa's form (docs/reconstruction.md says how far that
carries): rounded cushions and rolled arms are boxes within the tolerance or fail its tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from o2recon_core.priors.axes import AxisFrame
from o2recon_core.priors.box_parts import BoxParts, EmptyGrid, Silhouettes, facing_side, template_frame
from o2recon_core.priors.solid_box import BoxSettings, grow_face, seen_empty
from o2recon_core.views import ObjectViews

#: The fused surface's percentile taken as the block's edge (its stray voxels left out), how far
#: its rear may grow, and how near the floor its bottom stands on it (metres).
EDGE_PERCENTILE = 1.0
MAX_REAR_GROW_M = 0.6
#: A side grows past the seen surface's edge at most this far (metres): a rolled arm's outer face
#: is seen at grazing angles, and the percentile fell 6-10 cm inside it on the cushioned sofas.
MAX_SIDE_GROW_M = 0.2
REAR_STEP_M = 0.01
FLOOR_REACH_M = 0.15
#: The block's middle, as a share of its width, and its front part, as a share of its depth,
#: over which the seat is looked for.
MIDDLE = 0.5
FRONT = 0.6
#: Upward and forward-facing surface: normals within this cosine of up / of the front.
FACING_COS = 0.8
#: The height histogram's bin (metres), and how many seen points a height needs.
BIN_M = 0.01
MIN_FACING = 30
#: The seat's height above the base, and the back at least this far above the seat (metres).
SEAT_RANGE_M = (0.15, 0.7)
MIN_BACK_M = 0.15
#: An arm is at least this wide, and its top at least this far above the seat (metres).
MIN_ARM_M = 0.05
MIN_ARM_RISE_M = 0.05
#: The back's thickness (metres): what it may be (where nothing faces forward, the least). Its
#: rear no camera sees, and a 10 cm deeper back changes the masks' IoU by less than 0.01 (a
#: pixel of its top at 3 m): where they cannot tell, it stays at the seen surface's reach, since
#: a template's IoU loses `PULL_PER_M` per metre the back grows behind it (docs/reconstruction.md:
#: a pull to a 20 cm back instead put cushioned sofas' rears 10-15 cm short, the armchairs' 4 cm
#: too deep).
BACK_RANGE_M = (0.08, 0.45)
PULL_PER_M = 0.3
#: The seen surface's reach towards the rear: its `REACH_POINTS`-th rearmost point, the points
#: beyond a gap of more than `REACH_GAP_M` along the depth left out (a stray patch, a mask's
#: spill onto what stands behind).
REACH_POINTS = 10
REACH_GAP_M = 0.03
#: Legs: the base this far above the floor stands on them; their side and inset (metres). The
#: base's underside is looked for (`_base_height`) up to `MAX_LEGS_M`, in `LEGS_STEP_M` levels of
#: a strip `LEGS_STRIP_M` deep behind the front, `LEGS_CLEAR_M` in from the sides.
MIN_LEGS_M = 0.02
MAX_LEGS_M = 0.25
LEGS_STEP_M = 0.01
LEGS_STRIP_M = 0.08
LEGS_CLEAR_M = 0.12
LEG_M = 0.05
LEG_INSET_M = 0.05


def is_sofa(label: str) -> bool:
    """Whether an object's label names an upholstered seat (sofa, couch, armchair, loveseat, settee)."""
    name = label.lower()
    return any(word in name for word in ("sofa", "couch", "armchair", "loveseat", "settee"))


@dataclass
class Sofa(BoxParts):
    """A base, a back, up to two arms and the legs under them (`part_names`) as axis-aligned
    boxes in the object's axis frame, and how well the evidence fits them."""

    part_names: list[str] = field(default_factory=list)

    @classmethod
    def from_json(cls, entry: dict) -> "Sofa":
        sofa = super().from_json(entry)
        sofa.part_names = list(entry["part_names"])
        return sofa

    def to_json(self) -> dict:
        base = self.parts[0]
        return {**super().to_json(), "part_names": self.part_names,
                "seat_height_m": round(float(base[1, 2] - self.lo[2]), 4)}


def _peak(values: np.ndarray) -> float | None:
    """The most common value of `values` (the centre of the fullest `BIN_M` bin, refined to the
    median within it), or None with fewer than `MIN_FACING`."""
    if len(values) < MIN_FACING:
        return None
    edges = np.arange(float(values.min()), float(values.max()) + 2 * BIN_M, BIN_M)
    k = int(np.argmax(np.histogram(values, bins=edges)[0]))
    return float(np.median(values[(values >= edges[k]) & (values < edges[k + 1])]))


def _reach(depth: np.ndarray, start: float) -> float:
    """How far the seen points' `depth` (metres, growing towards the rear) reach beyond `start`
    (a percentile of them): the `REACH_POINTS`-th deepest of those joined to `start` without a
    gap of more than `REACH_GAP_M`; `start` where fewer lie beyond it."""
    beyond = np.sort(depth[depth >= start])
    gaps = np.flatnonzero(np.diff(beyond) > REACH_GAP_M)
    joined = beyond[:gaps[0] + 1] if len(gaps) else beyond
    return float(joined[-REACH_POINTS]) if len(joined) >= REACH_POINTS else start


def _template(lo: np.ndarray, hi: np.ndarray, axis: int, front: int, seat: float, base: float,
              arms: list[tuple[float, float] | None], back_face: float, floor: float) -> tuple[np.ndarray, list[str]]:
    """The parts (N, 2, 3) and their names: the base from `base` to `seat` over the whole
    footprint, the back from `back_face` to the block's rear, the arms (on the low and the high
    side: from `arms[k][0]` out to the block's side, up to `arms[k][1]`; None: no arm), legs
    under the base's corners when it is above the floor."""
    other = 1 - axis
    rear = (float(lo[axis]), back_face) if front > 0 else (back_face, float(hi[axis]))
    depth = (float(lo[axis]), float(hi[axis]))
    parts, names = [], []

    def put(name: str, a: tuple[float, float], b: tuple[float, float], z: tuple[float, float]) -> None:
        part = np.zeros((2, 3))
        part[:, axis], part[:, other], part[:, 2] = sorted(a), sorted(b), z
        parts.append(part)
        names.append(name)

    width = (float(lo[other]), float(hi[other]))
    put("base", depth, width, (base, seat))
    put("back", rear, width, (base, float(hi[2])))
    for side, arm in zip(width, arms):
        if arm is not None:
            put("arm", depth, (side, arm[0]), (base, arm[1]))
    if base - floor > MIN_LEGS_M:
        for a in ((depth[0] + LEG_INSET_M, depth[0] + LEG_INSET_M + LEG_M),
                  (depth[1] - LEG_INSET_M - LEG_M, depth[1] - LEG_INSET_M)):
            for b in ((width[0] + LEG_INSET_M, width[0] + LEG_INSET_M + LEG_M),
                      (width[1] - LEG_INSET_M - LEG_M, width[1] - LEG_INSET_M)):
                put("leg", a, b, (floor, base))
    return np.stack(parts), names


def _base_height(views: ObjectViews, axes: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int, front: int) -> float:
    """The base's underside: the lowest `LEGS_STEP_M` level above the floor (`lo`'s bottom) where
    less than half the strip just behind the front (`LEGS_STRIP_M` deep, `LEGS_CLEAR_M` in from
    the sides, where the legs stand) was seen empty, up to `MAX_LEGS_M`. The seen front's lowest
    points are no guide: the legs face forward too, and an ottoman in front may hide the rest;
    there nothing is seen under it and the base stands on the floor."""
    other = 1 - axis
    edge = hi[axis] if front > 0 else lo[axis]
    depth = edge - front * np.arange(0.01, LEGS_STRIP_M, 0.02)
    width = np.arange(lo[other] + LEGS_CLEAR_M, hi[other] - LEGS_CLEAR_M, 0.04)
    levels = np.arange(lo[2] + LEGS_STEP_M / 2, lo[2] + MAX_LEGS_M, LEGS_STEP_M)
    z, a, b = np.meshgrid(levels, depth, width, indexing="ij")
    strip = np.zeros((z.size, 3))
    strip[:, axis], strip[:, other], strip[:, 2] = a.ravel(), b.ravel(), z.ravel()
    empty = seen_empty(views, views.canonical_to_world(strip @ axes)).reshape(len(levels), -1).mean(axis=1)
    solid = np.flatnonzero(empty < 0.5)  # one evidence pass for every level
    return float(levels[solid[0]] - LEGS_STEP_M / 2) if len(solid) else float(lo[2])


def fit_sofa(views: ObjectViews, surface: np.ndarray, normals: np.ndarray, frame: AxisFrame,
             settings: BoxSettings) -> Sofa | None:
    """The upholstered seat the evidence supports (see the module doc) for the fused visible
    `surface` (canonical points) and its `normals` (`axes.fused_normals`), or None with too
    little surface, no floor, or no seat seen below a back."""
    start = template_frame(views, surface, frame)
    if start is None:
        return None
    floor_u, axes = start
    u, n = surface @ axes.T, normals @ axes.T
    lo, hi = np.percentile(u, EDGE_PERCENTILE, axis=0), np.percentile(u, 100 - EDGE_PERCENTILE, axis=0)
    axis, front = facing_side(views, axes, (lo + hi) / 2)
    other = 1 - axis
    if lo[2] - floor_u > FLOOR_REACH_M:  # its bottom hidden: down while the masks claim it
        lo[2] -= grow_face(views, axes, lo, hi, 2, -1, lo[2] - floor_u)
    if lo[2] - floor_u <= FLOOR_REACH_M:
        lo[2] = floor_u
    mid, half = (lo[other] + hi[other]) / 2, MIDDLE * (hi[other] - lo[other]) / 2
    front_edge = hi[axis] if front > 0 else lo[axis]
    in_front = np.abs(u[:, axis] - front_edge) <= FRONT * (hi[axis] - lo[axis])
    up = n[:, 2] >= FACING_COS
    seat = _peak(u[up & in_front & (np.abs(u[:, other] - mid) <= half), 2])
    if seat is None or not (SEAT_RANGE_M[0] <= seat - lo[2] <= SEAT_RANGE_M[1]) or hi[2] - seat < MIN_BACK_M:
        return None
    level = up & in_front & (np.abs(u[:, 2] - seat) <= settings.tolerance_m / 2)
    inner = np.percentile(u[level, other], [1, 99]) if level.sum() >= MIN_FACING else (lo[other], hi[other])
    arms: list[tuple[float, float] | None] = []
    for k, (edge, side) in enumerate(((lo[other], -1), (hi[other], 1))):
        over = up & (side * (u[:, other] - inner[k]) > 0) & (u[:, 2] > seat + MIN_ARM_RISE_M)
        top = _peak(u[over, 2]) if side * (edge - inner[k]) >= MIN_ARM_M else None
        arms.append(None if top is None else (float(inner[k]), top))
    facing = (front * n[:, axis] >= FACING_COS) & (u[:, 2] > seat + MIN_ARM_RISE_M)
    facing &= (u[:, other] > inner[0]) & (u[:, other] < inner[1])
    rear_depth = -front * u[:, axis]  # grows towards the rear, whichever side the front is on
    seen_rear = -front * _reach(rear_depth, float(-front * (lo[axis] if front > 0 else hi[axis])))
    face = float(np.median(u[facing, axis])) if facing.sum() >= MIN_FACING else None
    base = _base_height(views, axes, lo, hi, axis, front)
    silhouettes = Silhouettes(views, axes)
    best, best_iou, best_score = None, 0.0, -np.inf
    for grown in np.arange(0.0, MAX_REAR_GROW_M + 1e-9, REAR_STEP_M):
        rear = seen_rear - front * grown
        thickness = BACK_RANGE_M[0] if face is None else front * (face - rear)
        if not BACK_RANGE_M[0] <= thickness <= BACK_RANGE_M[1]:
            continue
        block_lo, block_hi = lo.copy(), hi.copy()
        block_lo[axis], block_hi[axis] = (rear, hi[axis]) if front > 0 else (lo[axis], rear)
        parts, names = _template(block_lo, block_hi, axis, front, seat, base, arms, rear + front * thickness, lo[2])
        iou = silhouettes.iou(parts)
        score = iou - PULL_PER_M * grown
        if score > best_score:
            best, best_iou, best_score = (block_lo, block_hi, rear + front * thickness), iou, score
    if best is None:
        return None
    block_lo, block_hi, back_face = best
    for k, side in enumerate((-1, 1)):
        slab_lo, slab_hi = block_lo.copy(), block_hi.copy()
        slab_lo[2], slab_hi[2] = base, seat if arms[k] is None else arms[k][1]
        outward = side * float(block_hi[other] if side > 0 else block_lo[other])
        reach = _reach(side * u[:, other], outward) - outward
        grown = min(reach, grow_face(views, axes, slab_lo, slab_hi, other, side, MAX_SIDE_GROW_M))
        (block_hi if side > 0 else block_lo)[other] += side * grown
    parts, names = _template(block_lo, block_hi, axis, front, seat, base, arms, back_face, lo[2])
    best_iou = silhouettes.iou(parts)
    sofa = Sofa(axes, parts, 0.0, best_iou, 0.0, False, names)
    sofa.on_faces = float((np.abs(sofa.sdf(surface)) <= settings.tolerance_m).mean())
    upholstered = parts[[name != "leg" for name in names]]
    sofa.seen_empty = EmptyGrid(views, axes, sofa.lo, sofa.hi).share(upholstered, settings.tolerance_m / 2)
    sofa.confident = (sofa.on_faces >= settings.min_on_faces and sofa.silhouette_iou >= settings.min_silhouette_iou
                      and sofa.seen_empty <= settings.max_seen_empty)
    return sofa
