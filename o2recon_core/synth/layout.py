"""The room (floor, walls, ceiling) and where the furniture stands.

The layout is a seeded template built for occlusion, the way real rooms hide things: a
bookshelf or cabinet against the back wall behind a sofa, a solid-backed chair behind a table
or desk, an armchair in a corner behind an ottoman, optionally a second chair (any back) at the
table's end, a lamp beside the sofa and a cabinet by the right wall (cut by the frame border).
The camera path (trajectory.py) stays near the front wall, so the backs of objects are never seen.

A curved room (`make_layout(..., curved=True)`; every scene from seed FIRST_CURVED_SEED on) has
the same template with the curved variants where a category has them: a cushioned sofa, a floor
lamp on a turned base, always there, and a pouf, which stands behind a back corner of the table
(on the chair's other side) instead of in front of the armchair, so that the table hides part of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from o2recon_core.synth.shapes import Box, Furniture, build
from o2recon_core.synth.texture import Material

FLOOR, WALL, CEILING = "floor", "wall", "ceiling"

#: Scenes of this seed and later are furnished as curved rooms; the earlier ones keep the furniture
#: they were published with (the benchmark suites' seeds 0-10 among them), file for file.
FIRST_CURVED_SEED = 20
FACE_SURFACES = (WALL, WALL, WALL, WALL, FLOOR, CEILING)  # per room face index (-x +x -y +y -z +z)


@dataclass(frozen=True)
class Room:
    """An axis-aligned room [0, width] x [0, depth] x [0, height], seen from inside."""

    width: float
    depth: float
    height: float
    floor: Material
    wall: Material
    ceiling: Material

    @property
    def size(self) -> np.ndarray:
        return np.array([self.width, self.depth, self.height])

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the room's shell along each ray and which face it hits (0..5: -x +x -y +y -z +z)."""
        size = self.size
        for axis in range(3):
            d = dirs[:, axis].copy()
            d[np.abs(d) < 1e-12] = 1e-12
            positive = d > 0
            t_axis = np.where(positive, size[axis] - origin[axis], 0.0 - origin[axis])
            t_axis /= d
            if axis == 0:  # the first face is closer than none: all of them (|d| >= 1e-12, so t is finite)
                t, face = t_axis, positive.astype(np.int64)
                continue
            closer = t_axis < t
            np.copyto(t, t_axis, where=closer)
            np.copyto(face, positive + 2 * axis, where=closer)
        return t, face

    @staticmethod
    def normals(face: np.ndarray) -> np.ndarray:
        """Inward normals of the faces."""
        n = np.zeros((len(face), 3))
        n[np.arange(len(face)), face // 2] = np.where(face % 2 == 1, -1.0, 1.0)
        return n

    @staticmethod
    def texture_coords(points: np.ndarray, face: int) -> np.ndarray:
        """In-plane coordinates of points on one face (the two axes other than its normal), and 0."""
        u, v = ((1, 2), (0, 2), (0, 1))[face // 2]
        uvw = np.zeros_like(points)
        uvw[:, 0], uvw[:, 1] = points[:, u], points[:, v]
        return uvw

    def material(self, surface: str) -> Material:
        return {FLOOR: self.floor, WALL: self.wall, CEILING: self.ceiling}[surface]


@dataclass
class Layout:
    room: Room
    objects: list[Furniture] = field(default_factory=list)


# --- materials --------------------------------------------------------------------------------

_FABRICS = [(0.18, 0.3, 0.55), (0.2, 0.45, 0.3), (0.6, 0.18, 0.15), (0.75, 0.6, 0.2), (0.45, 0.45, 0.5),
            (0.7, 0.62, 0.5), (0.35, 0.22, 0.45), (0.15, 0.5, 0.55)]
_WOODS = [(0.45, 0.28, 0.15), (0.62, 0.45, 0.28), (0.3, 0.18, 0.1), (0.72, 0.58, 0.4)]
_WALLS = [(0.85, 0.83, 0.78), (0.78, 0.82, 0.8), (0.86, 0.8, 0.72), (0.8, 0.8, 0.84)]


def _jitter(rng: np.random.Generator, colour: tuple[float, float, float], amount: float = 0.06) -> tuple[float, float, float]:
    c = np.clip(np.asarray(colour) + rng.uniform(-amount, amount, 3), 0.02, 0.98)
    return float(c[0]), float(c[1]), float(c[2])


def _shade(colour: tuple[float, float, float], f: float) -> tuple[float, float, float]:
    c = np.clip(np.asarray(colour) * f, 0.0, 1.0)
    return float(c[0]), float(c[1]), float(c[2])


def _materials(rng: np.random.Generator) -> dict[str, Material]:
    """A coherent set of materials for one piece of furniture (roles used by the builders)."""
    seed = int(rng.integers(1 << 30))
    wood = _jitter(rng, _WOODS[rng.integers(len(_WOODS))])
    metal = rng.random() < 0.3
    fabric = _jitter(rng, _FABRICS[rng.integers(len(_FABRICS))])
    frame = (Material(_jitter(rng, (0.25, 0.25, 0.27)), (0.5, 0.5, 0.52), "plain", 0.05, seed) if metal
             else Material(wood, _shade(wood, 0.6), "wood", rng.uniform(0.02, 0.04), seed))
    fabric_mat = Material(fabric, _shade(fabric, 0.6), "fabric", rng.uniform(0.012, 0.025), seed + 1)
    return {
        "frame": frame,
        "seat": fabric_mat if rng.random() < 0.5 else frame,
        "body": fabric_mat,
        "cushion": Material(_shade(fabric, 1.15), _shade(fabric, 0.7), "fabric", rng.uniform(0.015, 0.03), seed + 2),
        "top": Material(_shade(wood, 1.1), _shade(wood, 0.65), "wood", rng.uniform(0.03, 0.06), seed + 3),
        "accent": Material(_jitter(rng, _FABRICS[rng.integers(len(_FABRICS))]), _shade(wood, 0.5), "plain", 0.08, seed + 4),
        "books": Material((0.5, 0.2, 0.2), (0.15, 0.35, 0.6), "books", rng.uniform(0.025, 0.045), seed + 5),
        "shade": Material(_jitter(rng, (0.92, 0.88, 0.75)), (0.75, 0.7, 0.55), "fabric", 0.01, seed + 6),
    }


def _room(rng: np.random.Generator) -> Room:
    seed = int(rng.integers(1 << 30))
    wood = _jitter(rng, _WOODS[rng.integers(len(_WOODS))])
    floor = (Material(wood, _shade(wood, 0.7), "planks", rng.uniform(0.12, 0.18), seed) if rng.random() < 0.6 else
             Material(_jitter(rng, (0.7, 0.7, 0.68)), (0.35, 0.35, 0.35), "tiles", rng.uniform(0.3, 0.45), seed))
    wall = _jitter(rng, _WALLS[rng.integers(len(_WALLS))], 0.03)
    return Room(width=float(rng.uniform(4.6, 5.2)), depth=float(rng.uniform(4.3, 4.8)), height=2.6, floor=floor,
                wall=Material(wall, _shade(wall, 0.85), "plain", 0.15, seed + 1),
                ceiling=Material((0.93, 0.93, 0.92), (0.85, 0.85, 0.85), "plain", 0.3, seed + 2))


# --- placement --------------------------------------------------------------------------------

def _make(rng: np.random.Generator, category: str, yaw: float, only: tuple[str, ...] | None = None,
          curved: bool = False) -> Furniture:
    """A new piece of furniture at the origin (moved into place by `_moved`), of any of its curved
    variants or of any other (`curved`), or of one in `only`.

    Its shape and materials come from a stream of their own, so a builder that draws more or
    fewer numbers (a new variant) moves no other object of the layout.
    """
    own = np.random.default_rng(int(rng.integers(1 << 62)))
    variant, parts = build(category, own, _materials(own), only, curved)
    return Furniture(category, variant, parts, np.zeros(2), yaw)


def _half_depth(obj: Furniture) -> float:
    """Half of the object's extent along its own front-back axis."""
    fp = obj.footprint()
    return 0.5 * float(np.linalg.norm(fp[3] - fp[0]))


def _half_width(obj: Furniture) -> float:
    fp = obj.footprint()
    return 0.5 * float(np.linalg.norm(fp[1] - fp[0]))


def _moved(obj: Furniture, x: float, y: float) -> Furniture:
    """The same object with its footprint centre at (x, y)."""
    return replace(obj, position=np.array([x, y]))


def _overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test for two convex quads (4, 2), each grown by `margin`."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / (np.linalg.norm(edge) + 1e-12)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def _fits(objects: list[Furniture], room: Room, margin: float = 0.03) -> bool:
    for i, a in enumerate(objects):
        fa = a.footprint()
        if fa.min() < 0.0 or np.any(fa.max(axis=0) > [room.width, room.depth]):
            return False
        if any(_overlap(fa, b.footprint(), margin) for b in objects[:i]):
            return False
    return True


def _template(rng: np.random.Generator, room: Room, curved: bool = False) -> list[Furniture]:
    W, D = room.width, room.depth
    objs: list[Furniture] = []
    # back wall: tall piece behind a sofa
    back = _make(rng, "bookshelf" if rng.random() < 0.6 else "cabinet", float(rng.normal(0, 0.02)))
    back_x = float(rng.uniform(0.9, 1.5))
    back = _moved(back, back_x, D - _half_depth(back) - 0.02)
    objs.append(back)
    sofa = _make(rng, "sofa", float(rng.normal(0, 0.04)), curved=curved)
    sofa_x = max(back_x + float(rng.uniform(-0.2, 0.3)), _half_width(sofa) + 0.12)
    sofa = _moved(sofa, sofa_x, D - 2 * _half_depth(back) - 0.12 - _half_depth(sofa))
    objs.append(sofa)
    # centre: table or desk with a chair behind it (seen over and under the top)
    use_desk = rng.random() < 0.35
    top = _make(rng, "desk" if use_desk else "table", float(math.pi if use_desk else 0.0) + float(rng.normal(0, 0.08)))
    top_x, top_y = W * float(rng.uniform(0.48, 0.56)), D * float(rng.uniform(0.4, 0.46))
    top = _moved(top, top_x, top_y)
    objs.append(top)
    # a solid back: above a table, a slatted or spindle back never fills the share of the frame
    # an object needs to be reconstructed (objects.ObjectSelection.min_pixels_at_full_res)
    chair = _make(rng, "chair", float(rng.normal(0, 0.15)), only=("panel",))
    chair_dx = float(rng.uniform(-0.2, 0.2))
    chair_y = top_y + _half_depth(top) + _half_depth(chair) + float(rng.uniform(0.06, 0.14))
    chair = _moved(chair, top_x + chair_dx, chair_y)
    objs.append(chair)
    if rng.random() < 0.6:  # a second chair at one end of the table, facing it, partly in front of it
        side = 1.0 if rng.random() < 0.5 else -1.0
        end = _make(rng, "chair", side * math.pi / 2 + float(rng.normal(0, 0.15)))
        objs.append(_moved(end, top_x + side * (_half_width(top) + _half_depth(end) + float(rng.uniform(0.0, 0.08))),
                           top_y - float(rng.uniform(0.05, 0.25))))
    # back-right corner: armchair turned towards the room, an ottoman in front of it
    yaw = -float(rng.uniform(0.3, 0.6))
    arm = _make(rng, "armchair", yaw)
    arm_x, arm_y = W - _half_width(arm) - 0.3, D - _half_depth(arm) - 0.35
    arm = _moved(arm, arm_x, arm_y)
    objs.append(arm)
    ott = _make(rng, "ottoman", 0.0 if curved else yaw, curved=curved)
    if curved:  # a pouf behind the table's corner on the chair's other side: the corner hides a part
        side = -1.0 if chair_dx >= 0 else 1.0
        x = top_x + side * (_half_width(top) + float(rng.uniform(-0.12, 0.08)))
        objs.append(_moved(ott, x, top_y + _half_depth(top) + _half_depth(ott) + float(rng.uniform(0.02, 0.1))))
    else:  # an ottoman in front of the armchair
        front = np.array([math.sin(yaw), -math.cos(yaw)])
        dist = _half_depth(arm) + _half_depth(ott) + float(rng.uniform(0.03, 0.12))
        objs.append(_moved(ott, arm_x + dist * front[0], arm_y + dist * front[1]))
    if rng.random() < 0.7 or curved:  # floor lamp at the sofa's end
        lamp = _make(rng, "lamp", 0.0, curved=curved)
        objs.append(_moved(lamp, sofa_x + _half_width(sofa) + 0.3, D - 0.4))
    if len(objs) < 8 and rng.random() < 0.5:  # cabinet by the right wall, mostly cut by the frame border
        side = _make(rng, "cabinet", -math.pi / 2 + float(rng.normal(0, 0.02)))
        objs.append(_moved(side, W - _half_depth(side) - 0.02, D * float(rng.uniform(0.42, 0.52))))
    return objs


def _mirrored(obj: Furniture, width: float) -> Furniture:
    """The object reflected across x = width / 2: parts mirrored in the object frame, yaw negated."""
    parts = []
    for p in obj.local_parts:
        c = p.center * np.array([-1.0, 1.0, 1.0])
        parts.append(replace(p, center=c, yaw=-p.yaw) if isinstance(p, Box) else replace(p, center=c))
    return replace(obj, local_parts=parts, position=np.array([width - obj.position[0], obj.position[1]]), yaw=-obj.yaw)


def make_layout(rng: np.random.Generator, max_tries: int = 50, curved: bool = False) -> Layout:
    """A room with 6-8 pieces of furniture that do not intersect; instance ids 1..K. A `curved`
    room has the curved variants (see the module's docstring)."""
    room = _room(rng)
    for _ in range(max_tries):
        objs = _template(rng, room, curved)
        if _fits(objs, room):
            break
    else:  # the template's jitter is bounded, so this means the template itself is broken
        raise RuntimeError("synth layout: no collision-free placement found")
    if rng.random() < 0.5:
        objs = [_mirrored(o, room.width) for o in objs]
    for i, obj in enumerate(objs, start=1):
        obj.instance_id = i
    return Layout(room, objs)
