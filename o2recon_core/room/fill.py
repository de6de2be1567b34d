"""The floor and the walls behind the objects: planes found in the background, their holes filled.

The background's fusion (`room/build.py`) has a hole wherever an object stood: its footprint
on the floor and the wall behind it, which no frame saw past the object. Move the object and the
hole shows. The room's floor and walls are planes, so those holes are filled with the plane:

- *planes*: the floor is `scan/up.py`'s (its normal is the scan's up); the walls are vertical
  planes found by RANSAC for lines in the plan view of the background's points above the floor
  (`find_walls`: `priors/planes.py` works on an object's normals and, on a far wall's noisy depth,
  splits it into several tilted slices), each facing the cameras;
- *cells*: each plane is rasterised over a grid of `cell_m` cells covering its extent (the
  bounding box of the background points on it and of the objects standing on it or in front
  of it; a wall reaches down to the floor). Every frame looks at each cell's centre: where the
  pixel there is background at the cell's depth, the background saw the cell (and its colour is
  gathered); where an instance's depth lies in front of it, an object hid it;
- *fill*: cells an object hid in some frame and the fused surface does not cover (no vertex of
  it in the cell; a wall seen at a grazing angle is seen but fused with holes), grown by
  `FILL_GROW_CELLS` so that the fill meets the fused surface, become two triangles each,
  `BEHIND_M` behind the plane (where both exist the fused surface is in front), coloured by the
  plane's seen colours near them (a normalised Gaussian average over `COLOUR_RADIUS_M`, the
  plane's median colour where none is near).

Cells no frame looked at stay empty: nothing is invented where the scan has no evidence of the
room at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from o2recon_core.camera import backproject_depth, project_to_pixels
from o2recon_core.mesh import color_vertices
from o2recon_core.room.frames import RoomFrames
from o2recon_core.scan.seen_through import sensor_tolerance

#: How far behind its plane the fill lies: the fused surface wins where both are.
BEHIND_M = 0.004
#: A cell's centre lies on the surface a pixel saw within this margin (plus the sensor's noise).
ON_SURFACE_M = 0.03
#: Radius of the colour average a filled cell takes from the seen cells around it, and the weight
#: of the plane's median colour in it (a cell amid seen cells has weight about 1).
COLOUR_RADIUS_M = 0.25
COLOUR_PRIOR = 0.05
#: Cells the fill grows by into the seen part: marching cubes leaves the fused surface's edge up
#: to a voxel short of what was seen.
FILL_GROW_CELLS = 2
#: Objects within this of a wall hide it (their points widen its extent); a wall this short of
#: another still meets it (and the floor reaches the walls' ends).
WALL_REACH_M = 0.6
CORNER_REACH_M = 0.5
#: A wall holds points over at least this much of its (length x height) in 5 cm cells.
MIN_WALL_AREA_M2 = 0.3
#: Background points the wall search samples, its lines' tolerance and tries per wall, the points
#: a wall must hold at least, the walls looked for at most, and the height above the floor
#: from which points count (the floor's own points would make lines anywhere).
WALL_POINTS = 60_000
WALL_TOLERANCE_M = 0.04
WALL_TRIALS = 400
MIN_WALL_POINTS = 100
MAX_WALLS = 8
WALL_ABOVE_FLOOR_M = 0.15
#: A wall facing the same way as one found, within these of it, is that wall's noisy depth again:
#: rooms have no parallel walls a hand's width apart.
SAME_WALL_DEG, SAME_WALL_M = 10.0, 0.3


@dataclass
class RoomPlane:
    """``normal . x + offset = 0`` in world coordinates, `normal` facing the room's cameras;
    `axes` (2, 3) span it, `lo`/`hi` its extent along them (metres)."""

    kind: str  # 'floor' or 'wall'
    normal: np.ndarray
    offset: float
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def to_json(self) -> dict:
        r = lambda a, n=6: [round(float(x), n) for x in a]  # noqa: E731
        return {"kind": self.kind, "normal": r(self.normal), "offset": round(float(self.offset), 6),
                "extent_m": r(self.hi - self.lo, 3)}


@dataclass
class PlaneFill:
    """What filling one plane did: the faces added (None: no hole) and its cell counts."""

    plane: RoomPlane
    mesh: trimesh.Trimesh | None
    cells: int
    seen: int
    hidden: int
    filled: int

    def to_json(self) -> dict:
        return {**self.plane.to_json(), "cells": self.cells, "seen": self.seen, "hidden_by_objects": self.hidden,
                "filled": self.filled}


def sample_points(frames: RoomFrames, masks: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """About `count` world points of the depth inside `masks` (N, H, W), spread over the frames."""
    rng = np.random.default_rng(seed)
    per_frame = max(1, count // len(frames))
    clouds = []
    for depth, pose, mask in zip(frames.depths, frames.poses, masks):
        pts = backproject_depth(depth, frames.intrinsics, pose, mask)[0]
        clouds.append(pts[rng.choice(len(pts), per_frame, replace=False)] if len(pts) > per_frame else pts)
    return np.concatenate(clouds) if clouds else np.zeros((0, 3))


def up_frame(up: np.ndarray) -> np.ndarray:
    """World -> a frame whose z is `up` (3, 3), x along the world axis most nearly horizontal."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    x = np.eye(3)[int(np.argmin(np.abs(up)))]
    x = x - (x @ up) * up
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(up, x), up])


def find_planes(points: np.ndarray, objects: np.ndarray, up: np.ndarray, floor: float | None, cameras: np.ndarray,
                seed: int = 0) -> list[RoomPlane]:
    """The floor (at height `floor` along `up`, when there is one) and the walls among the
    background's `points`; each plane's extent covers the objects' points (`objects`) standing on
    it or against it too, since what they hide of it the background's points cannot show."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    R = up_frame(up)
    walls = [(R[:2].T @ n2, d) for n2, d in find_walls(points @ R.T, floor, cameras @ R.T, seed)]
    planes = []
    if floor is not None:
        first = walls[0][0] if walls else R[0]
        along = np.cross(up, first)  # the floor's grid follows the first wall
        planes.append(_extent("floor", up, float(floor), np.stack([along, np.cross(up, along)]), points, objects,
                              None))
    for n, d in walls:
        across = np.cross(up, n)
        planes.append(_extent("wall", n, d, np.stack([across, up]), points, objects, floor))
    planes = [p for p in planes if p is not None]
    _reach_corners(planes)
    return planes


def _reach_corners(planes: list[RoomPlane]) -> None:
    """Stretch each wall along its length to where it meets another wall, and the floor to the
    walls' ends, where that is within `CORNER_REACH_M` of their extents: an armchair in a corner
    hides the corner, so no background point marks where the wall ends."""
    walls = [p for p in planes if p.kind == "wall"]
    for w in walls:
        for other in walls:
            along = other.normal @ w.axes[0]
            if other is w or abs(along) < 0.5:  # parallel walls never meet
                continue
            # x = a axes[0] + b axes[1] - offset normal on w, with other.normal . x + other.offset = 0
            a = (w.offset * (other.normal @ w.normal) - other.offset) / along
            if w.lo[0] - CORNER_REACH_M <= a <= w.hi[0] + CORNER_REACH_M:
                w.lo[0], w.hi[0] = min(w.lo[0], a), max(w.hi[0], a)
    for floor in (p for p in planes if p.kind == "floor"):
        for w in walls:
            for a in (w.lo[0], w.hi[0]):
                uv = (a * w.axes[0] - w.offset * w.normal) @ floor.axes.T
                if np.all(uv >= floor.lo - CORNER_REACH_M) and np.all(uv <= floor.hi + CORNER_REACH_M):
                    floor.lo, floor.hi = np.minimum(floor.lo, uv), np.maximum(floor.hi, uv)


def find_walls(local: np.ndarray, floor: float | None, cameras: np.ndarray, seed: int = 0) -> list[tuple[np.ndarray, float]]:
    """Vertical planes ``n . (x, y) = d`` among points in an up frame (z up), largest first, `n`
    (2,) facing the `cameras`: greedy RANSAC for lines in the points' plan view above the floor.

    A wall is a line holding points over `MIN_WALL_AREA_M2` of (length x height) cells; its
    inliers and everything within twice the tolerance are taken out before the next is looked
    for, so that the noisy depth of a far wall (several cm at 3 m) makes one wall, not several."""
    rng = np.random.default_rng(seed)
    base = float(np.percentile(local[:, 2], 1)) if floor is None else floor
    pts = local[local[:, 2] > base + WALL_ABOVE_FLOOR_M]
    walls: list[tuple[np.ndarray, float]] = []
    while len(walls) < MAX_WALLS and len(pts) >= MIN_WALL_POINTS:
        xy = pts[:, :2]
        a, b = xy[rng.integers(0, len(xy), WALL_TRIALS)], xy[rng.integers(0, len(xy), WALL_TRIALS)]
        t = b - a
        length = np.linalg.norm(t, axis=1)
        ok = length > 0.2
        n = np.stack([-t[ok, 1], t[ok, 0]], axis=1) / length[ok, None]
        d = np.einsum("ij,ij->i", n, a[ok])
        counts = np.concatenate([(np.abs(xy @ n[i:i + 64].T - d[i:i + 64]) < WALL_TOLERANCE_M).sum(axis=0)
                                 for i in range(0, len(n), 64)]) if len(n) else np.zeros(0, int)
        if not len(counts) or counts.max() < MIN_WALL_POINTS:
            break
        best_n, best_d = n[counts.argmax()], float(d[counts.argmax()])
        for _ in range(2):  # least-squares refits on the inliers
            inl = xy[np.abs(xy @ best_n - best_d) < WALL_TOLERANCE_M]
            centre = inl.mean(axis=0)
            best_n = np.linalg.svd(inl - centre, full_matrices=False)[2][1]
            best_d = float(best_n @ centre)
        on = np.abs(xy @ best_n - best_d) < WALL_TOLERANCE_M
        along = pts[on][:, :2] @ np.array([-best_n[1], best_n[0]])
        cells = np.unique(np.floor(np.stack([along, pts[on][:, 2]], axis=1) / 0.05).astype(int), axis=0)
        if best_n @ cameras[:, :2].mean(axis=0) - best_d < 0:
            best_n, best_d = -best_n, -best_d
        twin = any(best_n @ n2 > np.cos(np.radians(SAME_WALL_DEG)) and abs(best_d - d2) < SAME_WALL_M
                   for n2, d2 in walls)  # the noisy far side of a wall found already
        if len(cells) * 0.05 ** 2 >= MIN_WALL_AREA_M2 and not twin:
            walls.append((best_n, best_d))
        pts = pts[np.abs(xy @ best_n - best_d) >= 2 * WALL_TOLERANCE_M]
    return walls


def _extent(kind: str, normal: np.ndarray, height: float, axes: np.ndarray, points: np.ndarray,
            objects: np.ndarray, floor: float | None) -> RoomPlane | None:
    """The plane ``normal . x = height`` over the box of the background points on it and of the
    object points in front of it (on a floor: all; on a wall: within `WALL_REACH_M`), a wall from
    the floor up."""
    on = points[np.abs(points @ normal - height) < ON_SURFACE_M]
    if len(on) < 10:
        return None
    uv = on @ axes.T
    lo, hi = np.percentile(uv, 0.5, axis=0), np.percentile(uv, 99.5, axis=0)
    above = objects @ normal - height
    near = objects[(above > -ON_SURFACE_M) & ((above < WALL_REACH_M) | (kind == "floor"))]
    if len(near):
        lo, hi = np.minimum(lo, (near @ axes.T).min(axis=0)), np.maximum(hi, (near @ axes.T).max(axis=0))
    if floor is not None:
        lo[1] = min(lo[1], floor)
    return RoomPlane(kind, np.asarray(normal, np.float64), -float(height), axes, lo, hi)


def fill_plane(frames: RoomFrames, background: np.ndarray, fused: np.ndarray, plane: RoomPlane,
               cell_m: float) -> PlaneFill:
    """The faces that close the plane's holes behind the objects (see the module docstring);
    `background` (N, H, W) are the pixels the background was fused from (the rest hide it),
    `fused` (V, 3) the fused background's vertices."""
    size = np.maximum(np.ceil((plane.hi - plane.lo) / cell_m).astype(int), 1)
    ii, jj = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")
    uv = plane.lo + (np.stack([ii, jj], axis=-1).reshape(-1, 2) + 0.5) * cell_m
    centres = uv @ plane.axes - plane.offset * plane.normal
    seen = np.zeros(len(centres), np.int32)
    hidden = np.zeros(len(centres), np.int32)
    colour_sum = np.zeros((len(centres), 3), np.float64)
    for depth, pose, mask, color in zip(frames.depths, frames.poses, background, frames.colors):
        idx, pu, pv, z = project_to_pixels(centres, frames.intrinsics, pose)
        d = depth[pv, pu]
        tol = sensor_tolerance(d, ON_SURFACE_M)
        kept = mask[pv, pu]
        on = (d > 0) & kept & (np.abs(d - z) < tol)
        seen[idx[on]] += 1
        colour_sum[idx[on]] += color[pv[on], pu[on]]
        hidden[idx[(d > 0) & ~kept & (d < z - tol)]] += 1
    shape = tuple(size)
    seen_grid, hidden_grid = seen.reshape(shape) > 0, hidden.reshape(shape) > 0
    holes = hidden_grid & ~_covered(plane, fused, size, cell_m)
    fill = ndimage.binary_dilation(holes, iterations=FILL_GROW_CELLS) if holes.any() else holes
    stats = dict(cells=int(seen_grid.size), seen=int(seen_grid.sum()), hidden=int(hidden_grid.sum()),
                 filled=int(fill.sum()))
    if not fill.any():
        return PlaneFill(plane, None, **stats)
    colours = _spread_colours(colour_sum.reshape(shape + (3,)), seen.reshape(shape), cell_m)
    return PlaneFill(plane, _cells_mesh(plane, fill, colours, cell_m), **stats)


def _covered(plane: RoomPlane, fused: np.ndarray, size: np.ndarray, cell_m: float) -> np.ndarray:
    """(U, V) bool: cells holding a vertex of the fused surface within `ON_SURFACE_M` of the plane."""
    near = fused[np.abs(fused @ plane.normal + plane.offset) < ON_SURFACE_M]
    ij = np.floor((near @ plane.axes.T - plane.lo) / cell_m).astype(int)
    ij = ij[np.all((ij >= 0) & (ij < size), axis=1)]
    covered = np.zeros(tuple(size), bool)
    covered[ij[:, 0], ij[:, 1]] = True
    return covered


def _spread_colours(colour_sum: np.ndarray, count: np.ndarray, cell_m: float) -> np.ndarray:
    """(U, V, 3) colour in [0, 1] per cell: the Gaussian-weighted mean of the seen cells' colours
    around it, fading into the plane's median seen colour where no seen cell is near (a hole
    wider than the radius gets no streaks of its rim's colours); grey without any."""
    seen = count > 0
    if not seen.any():
        return np.full(count.shape + (3,), 0.5)
    own = colour_sum / np.maximum(count, 1)[..., None]
    overall = np.median(own[seen], axis=0)
    sigma = COLOUR_RADIUS_M / cell_m / 2.0
    weight = ndimage.gaussian_filter(seen.astype(np.float64), sigma)
    blurred = np.stack([ndimage.gaussian_filter(np.where(seen, own[..., c], 0.0), sigma) for c in range(3)], axis=-1)
    return (blurred + COLOUR_PRIOR * overall) / (weight + COLOUR_PRIOR)[..., None] / 255.0


def _cells_mesh(plane: RoomPlane, fill: np.ndarray, colours: np.ndarray, cell_m: float) -> trimesh.Trimesh:
    """Two triangles per filled cell on a shared corner grid, `BEHIND_M` behind the plane, facing
    the room; each corner takes the colour of a filled cell it bounds."""
    U, V = fill.shape
    ci, cj = np.nonzero(fill)
    corner_id = np.full((U + 1, V + 1), -1, np.int64)
    corners = np.unique(np.concatenate([np.stack([ci + a, cj + b], axis=1) for a in (0, 1) for b in (0, 1)]), axis=0)
    corner_id[corners[:, 0], corners[:, 1]] = np.arange(len(corners))
    uv = plane.lo + corners * cell_m
    vertices = uv @ plane.axes - (plane.offset + BEHIND_M) * plane.normal
    c00, c10 = corner_id[ci, cj], corner_id[ci + 1, cj]
    c01, c11 = corner_id[ci, cj + 1], corner_id[ci + 1, cj + 1]
    faces = np.concatenate([np.stack([c00, c10, c11], axis=1), np.stack([c00, c11, c01], axis=1)])
    if np.cross(plane.axes[0], plane.axes[1]) @ plane.normal < 0:  # wind them to face the room
        faces = faces[:, ::-1]
    cell_of_corner = np.stack([np.clip(corners[:, 0], 0, U - 1), np.clip(corners[:, 1], 0, V - 1)], axis=1)
    # a corner's own cell may be unfilled (its far edge): take the filled cell nearest to it
    nearest = ndimage.distance_transform_edt(~fill, return_distances=False, return_indices=True)
    src = nearest[:, cell_of_corner[:, 0], cell_of_corner[:, 1]]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return color_vertices(mesh, colours[src[0], src[1]])
