"""Analytic primitives and procedural furniture built from them.

The primitives: z-rotated boxes, vertical cylinders, z-rotated rounded boxes (soft cushions,
rolled arms) and solids of revolution about a vertical axis (`Lathe`: a turned lamp base, a
pouf), every one with an exact ray intersection.

Each primitive answers what the ray caster needs (ray hits, normals, texture coordinates, a
screen-space bound) and what the ground truth needs (a closed triangle mesh). Furniture is
built in an object frame (origin on the floor at the footprint centre, front facing -y) and
placed with `place`; the object's complete surface is the union of its parts' meshes.
Each category has one or more `VARIANTS` (a slatted chair, an open bookshelf, a chest of
drawers...) so that scenes hold the thin structure real furniture has; `build` picks one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

from o2recon_core.synth.texture import Material

_EPS = 1e-6
_FACE_NORMALS = np.zeros((6, 3))  # a box's one-hot local normals: -x +x -y +y -z +z
_FACE_NORMALS[np.arange(6), np.arange(6) // 2] = np.tile([-1.0, 1.0], 3)
MESH_CHORD_ERROR = 3e-4  # metres: how far a cylinder's facets may lie inside the true surface


def _sections(radius: float) -> int:
    """Facets round a circle of `radius` whose chords lie at most MESH_CHORD_ERROR inside it."""
    return max(8, math.ceil(math.pi / math.acos(1.0 - min(MESH_CHORD_ERROR / radius, 1.0))))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Box:
    """A box with half extents `half`, centred at `center`, rotated by `yaw` about world z."""

    center: np.ndarray
    half: np.ndarray
    yaw: float
    material: Material

    def placed(self, offset: np.ndarray, yaw: float) -> "Box":
        return replace(self, center=_rot_z(yaw) @ self.center + offset, yaw=self.yaw + yaw)

    def _local(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = _rot_z(self.yaw)
        return R.T @ (origin - self.center), dirs @ R  # dirs @ R == (R.T @ d.T).T

    def _offsets(self, points: np.ndarray) -> np.ndarray:
        """points - center, per coordinate (numpy broadcasts an (N, 3) array against a 3-vector
        several times slower)."""
        rel = np.empty_like(points)
        for k in range(3):
            np.subtract(points[:, k], self.center[k], out=rel[:, k])
        return rel

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance along each unit ray to the first hit in front of `origin`, inf where none.

        Slab test, one axis at a time on 1-D arrays (the same operations as on (N, 3) arrays).
        """
        o, d = self._local(origin, dirs)
        slabs = []
        for k in range(3):
            dk = d[:, k]  # d is ours to change
            dk[np.abs(dk) < 1e-12] = 1e-12
            inv = np.divide(1.0, dk)
            t1 = (-self.half[k] - o[k]) * inv
            t2 = np.multiply(inv, self.half[k] - o[k], out=inv)
            slabs.append((np.minimum(t1, t2), np.maximum(t1, t2, out=t1)))
        (lo0, hi0), (lo1, hi1), (lo2, hi2) = slabs
        t_near = np.maximum(np.maximum(lo0, lo1, out=lo0), lo2, out=lo0)
        t_far = np.minimum(np.minimum(hi0, hi1, out=hi0), hi2, out=hi0)
        hit = (t_far >= t_near) & (t_near > _EPS)
        return np.where(hit, t_near, np.inf)

    def local_coords(self, points: np.ndarray) -> np.ndarray:
        """Box-frame coordinates from the min corner (metres): the texture space."""
        local = self._offsets(points) @ _rot_z(self.yaw)
        for k in range(3):
            local[:, k] += self.half[k]
        return local

    def normals(self, points: np.ndarray) -> np.ndarray:
        """The normal of the face each point is nearest to (relative to the half extents): one of
        six, looked up, as the one-hot local normal turned to the world would give."""
        local = self._offsets(points) @ _rot_z(self.yaw)
        l0, l1, l2 = local[:, 0], local[:, 1], local[:, 2]
        r0, r1, r2 = (np.abs(c) / h for c, h in zip((l0, l1, l2), self.half))
        axis = np.where(r0 >= r1, np.where(r0 >= r2, 0, 2), np.where(r1 >= r2, 1, 2))  # argmax: first of equals
        positive = np.where(axis == 0, l0, np.where(axis == 1, l1, l2)) > 0
        return (_FACE_NORMALS @ _rot_z(self.yaw).T).take(2 * axis + positive, axis=0)

    def corners(self) -> np.ndarray:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return (signs * self.half) @ _rot_z(self.yaw).T + self.center

    def mesh(self) -> trimesh.Trimesh:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rot_z(self.yaw), self.center
        return trimesh.creation.box(extents=2.0 * self.half, transform=T)


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: axis through (x, y) = center[:2], radius, from z0 to z1."""

    center: np.ndarray  # (x, y, ignored z)
    radius: float
    z0: float
    z1: float
    material: Material

    def placed(self, offset: np.ndarray, yaw: float) -> "Cylinder":
        c = _rot_z(yaw) @ self.center + offset
        return replace(self, center=np.array([c[0], c[1], 0.0]))

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        ox, oy, oz = origin[0] - self.center[0], origin[1] - self.center[1], origin[2]
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - self.radius ** 2
        disc = b * b - 4.0 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            t_side = (-b - sq) / (2.0 * np.maximum(a, 1e-18))
            z_side = oz + t_side * dz
            side_ok = (disc >= 0) & (a > 1e-12) & (t_side > _EPS) & (z_side >= self.z0) & (z_side <= self.z1)
            best = np.where(side_ok, t_side, np.inf)
            dz_safe = np.where(np.abs(dz) < 1e-12, 1e-12, dz)
            for zc in (self.z0, self.z1):
                t_cap = (zc - oz) / dz_safe
                px, py = ox + t_cap * dx, oy + t_cap * dy
                cap_ok = (t_cap > _EPS) & (px * px + py * py <= self.radius ** 2)
                best = np.where(cap_ok & (t_cap < best), t_cap, best)
        return best

    def local_coords(self, points: np.ndarray) -> np.ndarray:
        """(arc length around the axis, height above z0, radial distance), metres."""
        rel = points[:, :2] - self.center[:2]
        ang = np.arctan2(rel[:, 1], rel[:, 0])
        return np.stack([ang * self.radius, points[:, 2] - self.z0, np.linalg.norm(rel, axis=1)], axis=1)

    def normals(self, points: np.ndarray) -> np.ndarray:
        rel = points[:, :2] - self.center[:2]
        r = np.linalg.norm(rel, axis=1)
        n = np.zeros_like(points)
        dist_side = np.abs(r - self.radius)
        dist_cap = np.minimum(np.abs(points[:, 2] - self.z0), np.abs(points[:, 2] - self.z1))
        side = dist_side < dist_cap
        n[side, :2] = rel[side] / np.maximum(r[side, None], 1e-12)
        cap = ~side
        n[cap, 2] = np.where(np.abs(points[cap, 2] - self.z1) < np.abs(points[cap, 2] - self.z0), 1.0, -1.0)
        return n

    def corners(self) -> np.ndarray:
        r = self.radius
        xy = np.array([[sx * r, sy * r] for sx in (-1, 1) for sy in (-1, 1)]) + self.center[:2]
        return np.array([[x, y, z] for x, y in xy for z in (self.z0, self.z1)])

    def mesh(self) -> trimesh.Trimesh:
        T = np.eye(4)
        T[:3, 3] = [self.center[0], self.center[1], 0.5 * (self.z0 + self.z1)]
        return trimesh.creation.cylinder(radius=self.radius, height=self.z1 - self.z0,
                                         sections=_sections(self.radius), transform=T)


@dataclass(frozen=True)
class RoundedBox(Box):
    """A box whose edges and corners are rounded with `radius` (the set of points within `radius`
    of the inner box of half extents `half - radius`): a cushion, a rolled arm.

    `half` is the outer half extent, as for a box, so placing, bounds and texture space are the
    box's. Radius up to the smallest half extent (a capsule-like bolster).
    """

    radius: float = 0.0

    @property
    def inner(self) -> np.ndarray:
        return self.half - self.radius

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """The outer box's slab entry where that lands on a flat face; elsewhere the nearest first hit
        on the 8 corner spheres and the 12 edge cylinders. Each of those pieces lies inside the solid
        and together with the flat faces they cover its surface, so the nearest is the hit. (Testing
        only the entry's octant, as a well-known shader does, misses rays that cross the rounding
        of a thin box from one octant into the next.)"""
        t = Box.intersect(self, origin, dirs)
        todo = np.flatnonzero(np.isfinite(t))
        if not len(todo):
            return t
        o, d = self._local(origin, dirs.take(todo, axis=0))
        tt = t.take(todo)
        s, r = self.inner, self.radius
        q = np.abs(o + tt[:, None] * d) - s  # > 0 along the axes where the entry is off the flat part
        flat = np.minimum(np.minimum(np.maximum(q[:, 0], q[:, 1]), np.maximum(q[:, 1], q[:, 2])),
                          np.maximum(q[:, 2], q[:, 0])) < 0.0  # at most one axis off: on a face
        curved = np.flatnonzero(~flat)
        d = d.take(curved, axis=0)
        best = np.full(len(curved), np.inf)
        signs = (-1.0, 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            for corner in ([sx, sy, sz] for sx in signs for sy in signs for sz in signs):
                oc = o - s * np.array(corner)
                b = d[:, 0] * oc[0] + d[:, 1] * oc[1] + d[:, 2] * oc[2]
                h = b * b - (float(oc @ oc) - r * r)
                tc = -b - np.sqrt(np.maximum(h, 0.0))
                best = np.where((h > 0.0) & (tc > _EPS) & (tc < best), tc, best)
            for axis in range(3):  # the four edge cylinders along `axis`
                u, v = (axis + 1) % 3, (axis + 2) % 3
                a = d[:, u] * d[:, u] + d[:, v] * d[:, v]
                a_safe = np.maximum(a, 1e-18)
                for su in signs:
                    for sv in signs:
                        ou, ov = o[u] - su * s[u], o[v] - sv * s[v]
                        b = ou * d[:, u] + ov * d[:, v]
                        h = b * b - a * (ou * ou + ov * ov - r * r)
                        te = (-b - np.sqrt(np.maximum(h, 0.0))) / a_safe
                        ok = (h > 0.0) & (a > 1e-12) & (te > _EPS) & (te < best) & (np.abs(o[axis] + d[:, axis] * te) <= s[axis])
                        best = np.where(ok, te, best)
        tt[curved] = best
        t[todo] = tt
        return t

    def normals(self, points: np.ndarray) -> np.ndarray:
        """The direction from the nearest point of the inner box: the exact normal, unit."""
        R = _rot_z(self.yaw)
        local = self._offsets(points) @ R
        s = self.inner
        out = local - np.clip(local, -s, s)
        length = np.linalg.norm(out, axis=1)
        n = out / np.maximum(length, 1e-12)[:, None]
        inside = length < 1e-9  # only a point off the surface, inside the inner box: the box's face
        if inside.any():
            n[inside] = Box.normals(self, points[inside]) @ R
        return n @ R.T

    def mesh(self) -> trimesh.Trimesh:
        """The outer box's faces on a grid that is fine in the rounded bands (nodes at equal angles),
        pushed onto the rounded surface: closed, chords at most MESH_CHORD_ERROR inside it."""
        s, r = self.inner, self.radius
        # each band turns 45 degrees (an eighth of a circle); the corners' triangles sag more than chords
        steps = max(2, math.ceil(1.3 * _sections(r) / 8))
        tan = r * np.tan(np.linspace(0.0, math.pi / 4, steps + 1))
        nodes = [np.unique(np.concatenate([-(sk + tan), sk + tan])) for sk in s]
        verts, faces = [], []
        for axis in range(3):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            gu, gv = np.meshgrid(nodes[u], nodes[v], indexing="ij")
            nu, nv = gu.shape
            q = np.arange(nu * nv).reshape(nu, nv)
            a, b, c, d = q[:-1, :-1].ravel(), q[1:, :-1].ravel(), q[1:, 1:].ravel(), q[:-1, 1:].ravel()
            quad = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])  # counter-clockwise about +axis
            for side in (-1.0, 1.0):
                p = np.empty((nu * nv, 3))
                p[:, axis], p[:, u], p[:, v] = side * (s[axis] + r), gu.ravel(), gv.ravel()
                faces.append(sum(map(len, verts)) + (quad if side > 0 else quad[:, ::-1]))
                verts.append(p)
        v = np.concatenate(verts)
        inner = np.clip(v, -s, s)
        out = v - inner
        v = inner + r * out / np.linalg.norm(out, axis=1, keepdims=True)
        mesh = trimesh.Trimesh(v @ _rot_z(self.yaw).T + self.center, np.concatenate(faces), process=True)
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.remove_unreferenced_vertices()
        return mesh


@dataclass(frozen=True)
class Lathe:
    """A solid of revolution about the vertical axis through (x, y) = center[:2]: the closed profile
    polygon `profile` ((r, z) vertices, counter-clockwise in the (r, z) half-plane, first and last on
    the axis) turned once round. Each profile edge sweeps a cone frustum, a cylinder or a flat ring,
    so rays meet it exactly (one quadratic per edge)."""

    center: np.ndarray  # (x, y, ignored z)
    profile: np.ndarray  # (n, 2) (r, z), r >= 0, profile[0] and profile[-1] on the axis (r = 0)
    material: Material

    def placed(self, offset: np.ndarray, yaw: float) -> "Lathe":
        c = _rot_z(yaw) @ self.center + offset
        return replace(self, center=np.array([c[0], c[1], 0.0]))

    @property
    def radius(self) -> float:
        return float(self.profile[:, 0].max())

    def _edges(self) -> list[tuple[float, float, float, float]]:
        p = self.profile
        return [(float(p[i, 0]), float(p[i, 1]), float(p[i + 1, 0]), float(p[i + 1, 1]))
                for i in range(len(p) - 1) if not (p[i, 0] == 0.0 and p[i + 1, 0] == 0.0)]

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Nearest positive root over the edges' surfaces: a ring where the edge is level, else the
        cone (x^2 + y^2 = w(z)^2, with w the edge's radius along z, w >= 0 and z on the edge)."""
        ox, oy, oz = origin[0] - self.center[0], origin[1] - self.center[1], origin[2]
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        a_xy = dx * dx + dy * dy
        b_xy = ox * dx + oy * dy  # half the linear coefficient
        c_xy = ox * ox + oy * oy
        best = np.full(len(dirs), np.inf)
        dz_safe = np.where(np.abs(dz) < 1e-12, 1e-12, dz)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for ra, za, rb, zb in self._edges():
                if za == zb:  # a flat ring
                    t = (za - oz) / dz_safe
                    rho2 = c_xy + t * (2.0 * b_xy + t * a_xy)
                    ok = (t > _EPS) & (rho2 >= min(ra, rb) ** 2) & (rho2 <= max(ra, rb) ** 2) & (t < best)
                    best = np.where(ok, t, best)
                    continue
                k = (rb - ra) / (zb - za)
                w0, kd = ra + k * (oz - za), k * dz  # the edge's radius at the ray's t: w0 + kd t
                A = a_xy - kd * kd
                B = b_xy - w0 * kd
                C = c_xy - w0 * w0
                disc = B * B - A * C
                q = -(B + np.copysign(np.sqrt(np.maximum(disc, 0.0)), B))  # stable roots q / A and C / q
                lo, hi = min(za, zb), max(za, zb)
                for t in (q / A, C / q):
                    z = oz + t * dz
                    ok = (disc >= 0.0) & (t > _EPS) & (z >= lo) & (z <= hi) & (w0 + kd * t >= 0.0) & (t < best)
                    best = np.where(ok, t, best)
        return best

    def local_coords(self, points: np.ndarray) -> np.ndarray:
        """(arc length round the axis at the widest radius, height above the base, radial distance)."""
        rel = points[:, :2] - self.center[:2]
        ang = np.arctan2(rel[:, 1], rel[:, 0])
        z0 = float(self.profile[:, 1].min())
        return np.stack([ang * self.radius, points[:, 2] - z0, np.linalg.norm(rel, axis=1)], axis=1)

    def normals(self, points: np.ndarray) -> np.ndarray:
        """The outward normal of the profile edge nearest to the point in its (r, z) half-plane, turned round."""
        rel = points[:, :2] - self.center[:2]
        rho = np.hypot(rel[:, 0], rel[:, 1])
        z = points[:, 2]
        best = np.full(len(points), np.inf)
        n_r, n_z = np.zeros(len(points)), np.zeros(len(points))
        for ra, za, rb, zb in self._edges():
            er, ez = rb - ra, zb - za
            length2 = er * er + ez * ez
            f = np.clip(((rho - ra) * er + (z - za) * ez) / length2, 0.0, 1.0)
            dist2 = (rho - ra - f * er) ** 2 + (z - za - f * ez) ** 2
            closer = dist2 < best
            best = np.where(closer, dist2, best)
            length = math.sqrt(length2)
            n_r = np.where(closer, ez / length, n_r)  # counter-clockwise profile: outward is (ez, -er)
            n_z = np.where(closer, -er / length, n_z)
        radial = rel / np.maximum(rho, 1e-12)[:, None]
        return np.stack([n_r * radial[:, 0], n_r * radial[:, 1], n_z], axis=1)

    def corners(self) -> np.ndarray:
        r, (z0, z1) = self.radius, (float(self.profile[:, 1].min()), float(self.profile[:, 1].max()))
        return np.array([[self.center[0] + sx * r, self.center[1] + sy * r, z]
                         for sx in (-1, 1) for sy in (-1, 1) for z in (z0, z1)])

    def mesh(self) -> trimesh.Trimesh:
        """Each profile vertex off the axis becomes a ring of facets (chords at most MESH_CHORD_ERROR
        inside the widest circle), those on it a single vertex; rings joined by quads and fans."""
        n = _sections(self.radius)
        ang = 2.0 * math.pi * np.arange(n) / n
        cos, sin = np.cos(ang), np.sin(ang)
        verts, rings = [], []
        for r, z in self.profile:
            start = sum(map(len, verts))
            if r == 0.0:
                verts.append(np.array([[0.0, 0.0, z]]))
                rings.append(np.full(n, start))
            else:
                verts.append(np.stack([r * cos, r * sin, np.full(n, z)], axis=1))
                rings.append(start + np.arange(n))
        faces = []
        for a, b in zip(rings, rings[1:]):
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            faces += [np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)]
        v = np.concatenate(verts) + np.array([self.center[0], self.center[1], 0.0])
        mesh = trimesh.Trimesh(v, np.concatenate(faces), process=True)
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.remove_unreferenced_vertices()
        if mesh.volume < 0:
            mesh.invert()
        return mesh


Primitive = Box | Cylinder | RoundedBox | Lathe


@dataclass
class Furniture:
    """One object instance: its category and variant, parts in the object frame, and where it stands.

    The union mesh is built in the object frame and moved afterwards: parts that are coplanar
    there stay exactly coplanar, so the boolean union stays watertight after vertex merging.
    """

    category: str
    variant: str  # which of the category's VARIANTS built it
    local_parts: list[Primitive]
    position: np.ndarray  # (x, y) of the footprint centre
    yaw: float  # 0: front towards -y
    instance_id: int = 0

    @property
    def parts(self) -> list[Primitive]:
        """The parts in world coordinates."""
        return place(self.local_parts, float(self.position[0]), float(self.position[1]), self.yaw)

    def mesh(self) -> trimesh.Trimesh:
        """Closed surface of the union of the parts in world coordinates (internal faces removed)."""
        meshes = [p.mesh() for p in self.local_parts]
        union = meshes[0] if len(meshes) == 1 else trimesh.boolean.union(meshes, engine="manifold")
        T = np.eye(4)
        T[:3, :3], T[:2, 3] = _rot_z(self.yaw), self.position
        return union.apply_transform(T)

    def bounds(self) -> np.ndarray:
        """World axis-aligned box (2, 3) of the parts."""
        pts = np.concatenate([p.corners() for p in self.parts])
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    def footprint(self) -> np.ndarray:
        """Corners (4, 2) of the object's oriented floor footprint, for placement checks."""
        local = np.concatenate([p.corners() for p in self.parts])[:, :2] - self.position
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        R = np.array([[c, -s], [s, c]])
        aligned = local @ R  # back into the object frame
        lo, hi = aligned.min(axis=0), aligned.max(axis=0)
        box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        return box @ R.T + self.position


# --- furniture builders (object frame: floor at z = 0, front towards -y) ------------------------

def _box(x: float, y: float, z: float, sx: float, sy: float, sz: float, mat: Material) -> Box:
    """Box from its centre (x, y) and bottom z, with full sizes."""
    return Box(np.array([x, y, z + sz / 2.0]), np.array([sx, sy, sz]) / 2.0, 0.0, mat)


def _cyl(x: float, y: float, z0: float, z1: float, r: float, mat: Material) -> Cylinder:
    return Cylinder(np.array([x, y, 0.0]), r, z0, z1, mat)


def _legs(w: float, d: float, inset: float, h: float, size: float, mat: Material, round_: bool) -> list[Primitive]:
    xs, ys = (-w / 2 + inset, w / 2 - inset), (-d / 2 + inset, d / 2 - inset)
    if round_:
        return [_cyl(x, y, 0.0, h + 0.002, size / 2, mat) for x in xs for y in ys]
    return [_box(x, y, 0.0, size, size, h + 0.002, mat) for x in xs for y in ys]


def _rails(xs: float, ys: float, z: float, height: float, thick: float, mat: Material,
           front_back: bool = True) -> list[Primitive]:
    """Bars between legs at (+-xs, +-ys): along both sides, and front and back unless told not.

    The bars end on the leg axes, so each end lies inside a leg; the front and back bars are
    1 mm smaller all round, so no face of theirs is coplanar with a side bar's.
    """
    parts: list[Primitive] = [_box(sx * xs, 0, z, thick, 2 * ys, height, mat) for sx in (-1, 1)]
    if front_back:
        parts += [_box(0, sy * ys, z + 0.001, 2 * xs, thick - 0.002, height - 0.002, mat) for sy in (-1, 1)]
    return parts


def panel_chair(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    w, d, seat_h = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
    back_h = rng.uniform(0.4, 0.5)
    t = 0.05
    parts = _legs(w, d, 0.03, seat_h - t, 0.04, m["frame"], round_=bool(rng.random() < 0.5))
    parts.append(_box(0, 0, seat_h - t, w, d, t, m["seat"]))
    parts.append(_box(0, d / 2 - 0.025, seat_h - 0.001, w, 0.05, back_h, m["seat"]))
    return parts


def _bar_back_chair(rng: np.random.Generator, m: dict[str, Material], round_: bool) -> list[Primitive]:
    """Thin legs (2.5-4 cm), maybe stretchers, and a back of 3-5 bars (2-3 cm, gaps 3-6 cm) under a top rail.

    Square bars are slats, round ones spindles. The gaps are chosen so that the back, posts
    included, is never wider than the seat; with few bars it is narrower, as on real chairs.
    """
    w, d, seat_h = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.48), rng.uniform(0.43, 0.48)
    t, leg, inset = rng.uniform(0.03, 0.04), rng.uniform(0.025, 0.04), rng.uniform(0.02, 0.03)
    frame = m["frame"]
    parts = _legs(w, d, inset, seat_h - t, leg, frame, round_)
    if rng.random() < 0.5:
        xs, ys = w / 2 - inset, d / 2 - inset
        parts += _rails(xs, ys, rng.uniform(0.12, 0.2), 0.018, 0.7 * leg, frame, front_back=bool(rng.random() < 0.5))
    parts.append(_box(0, 0, seat_h - t, w, d, t, m["seat"]))
    n, bar = int(rng.integers(3, 6)), rng.uniform(0.02, 0.03)
    post = rng.uniform(0.036, 0.042) if round_ else rng.uniform(0.03, 0.04)
    gap = rng.uniform(0.03, min(0.06, (w - 2 * post - n * bar) / (n + 1)))
    back_w = n * bar + (n + 1) * gap + 2 * post
    back_h, rail_h = rng.uniform(0.38, 0.48), rng.uniform(0.05, 0.08)
    rail_t = bar + 0.004 if round_ else 0.022  # thicker than a spindle, thinner than a post
    y, top = d / 2 - post / 2, seat_h + back_h
    for sx in (-1, 1):  # posts stand 1 cm above the rail
        x = sx * (back_w - post) / 2
        parts.append(_cyl(x, y, seat_h - 0.001, top + 0.01, post / 2, frame) if round_
                     else _box(x, y, seat_h - 0.001, post, post, back_h + 0.011, frame))
    parts.append(_box(0, y, top - rail_h, back_w - post, rail_t, rail_h, frame))
    for i in range(n):
        x = -back_w / 2 + post + gap + bar / 2 + i * (bar + gap)
        parts.append(_cyl(x, y, seat_h - 0.001, top - rail_h + 0.001, bar / 2, frame) if round_
                     else _box(x, y, seat_h - 0.001, bar, 0.015, back_h - rail_h + 0.002, frame))
    return parts


def slatted_chair(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    return _bar_back_chair(rng, m, round_=False)


def spindle_chair(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    return _bar_back_chair(rng, m, round_=True)


def armchair(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    w, d = rng.uniform(0.78, 0.9), rng.uniform(0.78, 0.88)
    arm_w, back_t, base_z, seat_h = 0.13, 0.16, 0.08, rng.uniform(0.42, 0.46)
    parts = _legs(w, d, 0.05, base_z, 0.05, m["frame"], round_=True)
    parts.append(_box(0, 0, base_z, w, d, seat_h - base_z - 0.08, m["body"]))
    parts.append(_box(0, -back_t / 2, seat_h - 0.081, w - 2 * arm_w, d - back_t, 0.08, m["cushion"]))
    for sx in (-1, 1):
        parts.append(_box(sx * (w - arm_w) / 2, 0, base_z, arm_w, d, rng.uniform(0.58, 0.65) - base_z, m["body"]))
    parts.append(_box(0, d / 2 - back_t / 2, base_z, w, back_t, rng.uniform(0.85, 0.95) - base_z, m["body"]))
    return parts


def sofa(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    w, d = rng.uniform(1.8, 2.1), rng.uniform(0.85, 0.95)
    arm_w, back_t, base_z, seat_h = 0.2, 0.22, 0.08, rng.uniform(0.42, 0.46)
    parts = _legs(w, d, 0.06, base_z, 0.05, m["frame"], round_=False)
    parts.append(_box(0, 0, base_z, w, d, seat_h - base_z - 0.1, m["body"]))
    inner = w - 2 * arm_w
    n = 3 if w > 1.95 else 2
    for i in range(n):
        cx = -inner / 2 + inner * (i + 0.5) / n
        parts.append(_box(cx, -back_t / 2, seat_h - 0.101, inner / n - 0.01, d - back_t, 0.1, m["cushion"]))
    for sx in (-1, 1):
        parts.append(_box(sx * (w - arm_w) / 2, 0, base_z, arm_w, d, rng.uniform(0.6, 0.66) - base_z, m["body"]))
    parts.append(_box(0, d / 2 - back_t / 2, base_z, w, back_t, rng.uniform(0.82, 0.9) - base_z, m["body"]))
    return parts


def pedestal_table(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    h, r = rng.uniform(0.72, 0.76), rng.uniform(0.45, 0.55)
    return [_cyl(0, 0, 0.0, 0.03, 0.28, m["frame"]), _cyl(0, 0, 0.029, h - 0.035, 0.05, m["frame"]),
            _cyl(0, 0, h - 0.036, h, r, m["top"])]


def block_leg_table(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    h, w, d = rng.uniform(0.72, 0.76), rng.uniform(1.1, 1.4), rng.uniform(0.7, 0.85)
    parts = _legs(w, d, 0.06, h - 0.04, 0.06, m["frame"], round_=False)
    parts.append(_box(0, 0, h - 0.04, w, d, 0.04, m["top"]))
    return parts


def thin_leg_table(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """Legs of 2.5-4 cm (square or round) under a thin top, usually with an apron of rails below it."""
    h, w, d = rng.uniform(0.72, 0.76), rng.uniform(1.1, 1.4), rng.uniform(0.7, 0.85)
    top_t, leg, inset = rng.uniform(0.025, 0.04), rng.uniform(0.025, 0.04), rng.uniform(0.04, 0.07)
    under = h - top_t
    parts = _legs(w, d, inset, under, leg, m["frame"], round_=bool(rng.random() < 0.5))
    if rng.random() < 0.6:
        apron = rng.uniform(0.06, 0.09)
        parts += _rails(w / 2 - inset, d / 2 - inset, under - apron, apron + 0.001, 0.8 * leg, m["frame"])
    parts.append(_box(0, 0, under, w, d, top_t, m["top"]))
    return parts


def desk(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    w, d, h = rng.uniform(1.2, 1.45), rng.uniform(0.6, 0.7), rng.uniform(0.72, 0.76)
    t = 0.03
    drawer_w = rng.uniform(0.38, 0.45)
    parts = [_box(0, 0, h - t, w, d, t, m["top"]),
             _box(-w / 2 + t / 2 + 0.01, 0, 0.0, t, d - 0.02, h - t + 0.001, m["frame"]),
             _box(0, d / 2 - 0.03, h - 0.35, w - 0.04, 0.02, 0.35 - t + 0.001, m["frame"])]
    parts.append(_box(w / 2 - drawer_w / 2 - 0.01, 0, 0.0, drawer_w, d - 0.02, h - t + 0.001, m["body"]))
    for i in range(3):  # drawer fronts on the drawer unit
        z = 0.05 + i * (h - t - 0.08) / 3
        parts.append(_box(w / 2 - drawer_w / 2 - 0.01, -d / 2 + 0.005, z, drawer_w - 0.04, 0.012,
                          (h - t - 0.08) / 3 - 0.02, m["accent"]))
    return parts


_PLINTH = 0.08  # cabinet plinth height, metres


def _carcass(rng: np.random.Generator, m: dict[str, Material]) -> tuple[float, float, float, list[Primitive]]:
    """A cabinet's size (w, d, h) and its plinth and body; the body's front face is at y = -d / 2 + 0.01."""
    w, d, h = rng.uniform(0.8, 1.0), rng.uniform(0.42, 0.5), rng.uniform(0.95, 1.5)
    return w, d, h, [_box(0, 0.005, 0.0, w - 0.04, d - 0.03, _PLINTH, m["frame"]),
                     _box(0, 0, _PLINTH - 0.001, w, d - 0.02, h - _PLINTH + 0.001, m["body"])]


def door_cabinet(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    w, d, h, parts = _carcass(rng, m)
    for sx in (-1, 1):  # two doors with handles
        parts.append(_box(sx * w / 4, -d / 2 + 0.006, 0.1, w / 2 - 0.02, 0.015, h - 0.13, m["accent"]))
        parts.append(_box(sx * 0.05, -d / 2 - 0.014, h * 0.55, 0.02, 0.03, 0.14, m["frame"]))
    return parts


def drawer_cabinet(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """A chest of drawers: 3-5 rows (two columns on some wide ones) of fronts 1-1.8 cm proud of the
    body with 1-2 cm gaps between them, each with a bar handle 1-2 cm proud of the front."""
    w, d, h, parts = _carcass(rng, m)
    rows = int(np.clip(round((h - _PLINTH) / rng.uniform(0.2, 0.3)), 3, 5))
    cols = 2 if w > 0.9 and rng.random() < 0.5 else 1
    gap, proud, margin = rng.uniform(0.01, 0.02), rng.uniform(0.01, 0.018), 0.015
    fw = (w - 2 * margin - (cols - 1) * gap) / cols
    fh = (h - _PLINTH - 2 * margin - (rows - 1) * gap) / rows
    face = -d / 2 + 0.01 - proud  # the fronts' outer face; they reach 3 mm into the body
    hw, hh, hp = min(rng.uniform(0.1, 0.16), fw - 0.08), rng.uniform(0.012, 0.02), rng.uniform(0.01, 0.02)
    for i in range(rows):
        z = _PLINTH + margin + i * (fh + gap)
        for j in range(cols):
            x = -w / 2 + margin + fw / 2 + j * (fw + gap)
            parts.append(_box(x, face + (proud + 0.003) / 2, z, fw, proud + 0.003, fh, m["accent"]))
            parts.append(_box(x, face - hp / 2 + 0.0005, z + 0.6 * fh, hw, hp + 0.001, hh, m["frame"]))
    return parts


Cell = tuple[float, float, float, float, float, float]  # a shelf compartment: x0, x1, z0, z1, y0, y1


def _shelf_unit(rng: np.random.Generator, m: dict[str, Material], columns: int) -> tuple[list[Primitive], list[Cell]]:
    """Side panels, a back panel, a recessed kick plate and ~2 cm boards: open compartments 25-35 cm deep.

    Returns the parts and each compartment (`Cell`): its opening and how far back it goes
    (y0: the boards' front edge, y1: the back panel's front face). Boards, back panel and
    divider reach 1 mm into what holds them, so the union has no faces that only touch.
    """
    w, h, cavity = rng.uniform(0.8, 1.0), rng.uniform(1.7, 1.95), rng.uniform(0.25, 0.35)
    side, board, back = rng.uniform(0.018, 0.025), rng.uniform(0.018, 0.022), rng.uniform(0.006, 0.012)
    kick = rng.uniform(0.04, 0.08)
    d = cavity + back
    y0, y1 = -d / 2 + 0.003, d / 2 - back
    inner, frame = w - 2 * side + 0.002, m["frame"]
    yc, depth = (y0 + y1 + 0.001) / 2, y1 + 0.001 - y0  # boards: from y0 into the back panel
    parts: list[Primitive] = [_box(sx * (w - side) / 2, 0, 0.0, side, d, h, frame) for sx in (-1, 1)]
    parts.append(_box(0, d / 2 - back / 2, kick + 0.001, inner, back, h - kick - 0.002, frame))
    parts.append(_box(0, -d / 2 + 0.024, 0.0, inner, 0.018, kick + 0.001, frame))
    rows = int(np.clip(round((h - kick - board) / rng.uniform(0.3, 0.38)), 4, 6))
    pitch = (h - kick - board) / rows
    parts += [_box(0, yc, kick + i * pitch, inner, depth, board, frame) for i in range(rows + 1)]
    half = w / 2 - side
    spans = [(-half, half)] if columns == 1 else [(-half, -board / 2), (board / 2, half)]
    if columns == 2:
        parts.append(_box(0, yc, kick + board - 0.001, board, depth, h - kick - 2 * board + 0.002, frame))
    cells = [(x0, x1, kick + i * pitch + board, kick + (i + 1) * pitch, y0, y1)
             for i in range(rows) for x0, x1 in spans]
    return parts, cells


def _books(rng: np.random.Generator, cells: list[Cell], share: float, mat: Material) -> list[Primitive]:
    """In a `share` of the compartments, a row of books 15-24 cm deep, pushed back or standing near the front.

    Real books are shallower than the shelf, so the compartment's depth stays visible in front
    of or behind them.
    """
    parts: list[Primitive] = []
    for x0, x1, z0, z1, y0, y1 in cells:
        if rng.random() >= share:
            continue
        bw, bh, bd = rng.uniform(0.3, 0.85) * (x1 - x0), rng.uniform(0.55, 0.85) * (z1 - z0), rng.uniform(0.15, 0.24)
        x = x0 + 0.002 + rng.uniform(0.0, x1 - x0 - bw - 0.004) + bw / 2
        y = y1 + 0.001 - bd / 2 if rng.random() < 0.6 else y0 + 0.02 + bd / 2
        parts.append(_box(x, y, z0 - 0.001, bw, bd, bh + 0.001, mat))
    return parts


def bookshelf(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """One column of compartments, books in most of them."""
    parts, cells = _shelf_unit(rng, m, columns=1)
    return parts + _books(rng, cells, 0.8, m["books"])


def open_bookshelf(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """One or two columns of compartments, most of them empty: the cavities are the point."""
    parts, cells = _shelf_unit(rng, m, columns=int(rng.integers(1, 3)))
    return parts + _books(rng, cells, 0.35, m["books"])


def lamp(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    h = rng.uniform(1.45, 1.65)
    shade_r, shade_h = rng.uniform(0.17, 0.22), rng.uniform(0.24, 0.3)
    return [_cyl(0, 0, 0.0, 0.03, rng.uniform(0.14, 0.17), m["frame"]),
            _cyl(0, 0, 0.029, h - shade_h + 0.02, 0.016, m["frame"]),
            _cyl(0, 0, h - shade_h, h, shade_r, m["shade"])]


def round_ottoman(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    return [_cyl(0, 0, 0.0, rng.uniform(0.38, 0.45), rng.uniform(0.27, 0.33), m["cushion"])]


def legged_ottoman(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    h, s = rng.uniform(0.38, 0.45), rng.uniform(0.5, 0.65)
    return _legs(s, s, 0.04, 0.05, 0.04, m["frame"], round_=True) + [_box(0, 0, 0.049, s, s, h - 0.049, m["cushion"])]


# --- curved furniture: soft cushions, turned and upholstered solids of revolution ---------------

def _rounded(x: float, y: float, z: float, sx: float, sy: float, sz: float, radius: float, mat: Material) -> RoundedBox:
    """Rounded box from its centre (x, y) and bottom z, with full sizes."""
    return RoundedBox(np.array([x, y, z + sz / 2.0]), np.array([sx, sy, sz]) / 2.0, 0.0, mat, radius)


def _turned(z: np.ndarray, r: np.ndarray, mat: Material, samples: int = 40) -> Lathe:
    """A turned solid through control radii `r` at heights `z` (a smooth, overshoot-free PCHIP curve),
    closed by its flat base and top."""
    zs = np.linspace(z[0], z[-1], samples)
    rs = PchipInterpolator(z, r)(zs)
    profile = np.concatenate([[[0.0, zs[0]]], np.stack([rs, zs], axis=1), [[0.0, zs[-1]]]])
    return Lathe(np.zeros(3), profile, mat)


def pouf(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """A round upholstered pouf: a superellipse (|r/R|^p + |2(z - h/2)/h|^p = 1, p 2.6-3.6) turned
    round, so the side bulges and the top and bottom edges roll over softly."""
    radius, h, p = rng.uniform(0.26, 0.34), rng.uniform(0.36, 0.44), rng.uniform(2.6, 3.6)
    theta = np.linspace(-math.pi / 2, math.pi / 2, 49)
    c, s = np.cos(theta), np.sin(theta)
    r = radius * np.abs(c) ** (2.0 / p)
    z = 0.5 * h * (1.0 + np.sign(s) * np.abs(s) ** (2.0 / p))
    r[0] = r[-1] = 0.0
    return [Lathe(np.zeros(3), np.stack([r, z], axis=1), m["cushion"])]


def turned_lamp(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """A floor lamp on a lathe-turned, vase-like base (foot, belly, neck, lip), a thin stem and a
    conical shade."""
    h, base_h = rng.uniform(1.4, 1.6), rng.uniform(0.5, 0.7)
    belly, neck = rng.uniform(0.16, 0.22), rng.uniform(0.045, 0.07)
    foot, lip = rng.uniform(0.08, 0.12), neck + rng.uniform(0.015, 0.03)
    zc = base_h * np.array([0.0, rng.uniform(0.35, 0.5), rng.uniform(0.78, 0.86), 1.0])
    base = _turned(zc, np.array([foot, belly, neck, lip]), m["body"])
    shade_h, shade_lo = rng.uniform(0.24, 0.3), rng.uniform(0.19, 0.24)
    shade_hi = shade_lo * rng.uniform(0.6, 0.75)
    z0 = h - shade_h
    shade = Lathe(np.zeros(3), np.array([[0.0, z0], [shade_lo, z0], [shade_hi, h], [0.0, h]]), m["shade"])
    return [base, _cyl(0, 0, base_h - 0.005, z0 + 0.02, 0.013, m["frame"]), shade]


def cushioned_sofa(rng: np.random.Generator, m: dict[str, Material]) -> list[Primitive]:
    """A soft sofa: a rounded base, rolled arms (rounded to half their width), a rounded back and
    2-3 pillowy seat and back cushions, on short round legs."""
    w, d = rng.uniform(1.8, 2.1), rng.uniform(0.88, 0.98)
    arm_w, back_t, base_z = rng.uniform(0.2, 0.26), rng.uniform(0.18, 0.24), 0.1
    seat_t, seat_h = rng.uniform(0.14, 0.18), rng.uniform(0.44, 0.48)
    base_top = seat_h - seat_t + 0.01  # the cushions sink 1 cm into the base
    inner = w - 2 * arm_w
    parts: list[Primitive] = [_cyl(sx * (inner / 2 - 0.05), sy * (d / 2 - 0.08), 0.0, base_z + 0.02, 0.022, m["frame"])
                              for sx in (-1, 1) for sy in (-1, 1)]
    parts.append(_rounded(0, 0, base_z, inner + 0.06, d - 0.02, base_top - base_z, 0.03, m["body"]))
    arm_h = rng.uniform(0.58, 0.66)
    for sx in (-1, 1):
        parts.append(_rounded(sx * (w - arm_w) / 2, 0, base_z - 0.02, arm_w, d, arm_h - base_z + 0.02,
                              0.48 * arm_w, m["body"]))
    back_h = rng.uniform(0.8, 0.88)
    parts.append(_rounded(0, d / 2 - back_t / 2, base_z, inner + 0.06, back_t, back_h - base_z, 0.07, m["body"]))
    n = 3 if w > 1.95 else 2
    cushion_r = rng.uniform(0.4, 0.48) * seat_t
    back_c, seat_d = rng.uniform(0.14, 0.18), d - back_t - 0.02
    for i in range(n):
        cx, cw = -inner / 2 + inner * (i + 0.5) / n, inner / n - 0.005
        parts.append(_rounded(cx, -d / 2 + seat_d / 2 + 0.01, seat_h - seat_t, cw, seat_d, seat_t, cushion_r, m["cushion"]))
        parts.append(_rounded(cx, d / 2 - back_t - back_c / 2 + 0.03, seat_h - 0.02, cw, back_c,
                              back_h - seat_h + 0.04, 0.45 * back_c, m["cushion"]))
    return parts


Builder = Callable[[np.random.Generator, dict[str, Material]], list[Primitive]]


@dataclass(frozen=True)
class Variant:
    """One way of building a category; `weight` is its share of the category's objects (in the
    rooms that furnish with it: a `curved` variant, whose surfaces are round or soft rather than
    flat, stands only in the layout's curved rooms, see layout.py)."""

    name: str
    weight: float
    build: Builder
    curved: bool = False


VARIANTS: dict[str, tuple[Variant, ...]] = {
    "chair": (Variant("panel", 0.3, panel_chair), Variant("slatted", 0.35, slatted_chair),
              Variant("spindle", 0.35, spindle_chair)),
    "armchair": (Variant("upholstered", 1.0, armchair),),
    "sofa": (Variant("upholstered", 1.0, sofa), Variant("cushioned", 1.0, cushioned_sofa, curved=True)),
    "table": (Variant("pedestal", 0.3, pedestal_table), Variant("block legs", 0.2, block_leg_table),
              Variant("thin legs", 0.5, thin_leg_table)),
    "desk": (Variant("drawer unit", 1.0, desk),),
    "cabinet": (Variant("doors", 0.5, door_cabinet), Variant("drawers", 0.5, drawer_cabinet)),
    "bookshelf": (Variant("books", 0.5, bookshelf), Variant("open", 0.5, open_bookshelf)),
    "lamp": (Variant("floor", 1.0, lamp), Variant("turned", 1.0, turned_lamp, curved=True)),
    "ottoman": (Variant("round", 0.5, round_ottoman), Variant("legged", 0.5, legged_ottoman),
                Variant("pouf", 1.0, pouf, curved=True)),
}


def is_curved(category: str, variant: str) -> bool:
    """Whether the named variant is one of the curved ones (the benchmark's non-box objects)."""
    return any(v.curved for v in VARIANTS.get(category, ()) if v.name == variant)


def build(category: str, rng: np.random.Generator, m: dict[str, Material],
          only: tuple[str, ...] | None = None, curved: bool = False) -> tuple[str, list[Primitive]]:
    """A seeded pick among the category's variants that are `curved` or not (or those named in
    `only`), built: (name, object-frame parts)."""
    pool = VARIANTS[category]
    if only is not None:
        variants = tuple(v for v in pool if v.name in only)
    else:  # a category without curved variants has its usual ones in a curved room too
        variants = tuple(v for v in pool if v.curved == curved) or pool
    weights = np.array([v.weight for v in variants])
    variant = variants[int(rng.choice(len(variants), p=weights / weights.sum()))]
    return variant.name, variant.build(rng, m)


def place(parts: list[Primitive], x: float, y: float, yaw: float) -> list[Primitive]:
    """Object-frame parts moved to floor position (x, y) and turned by `yaw` (0: front towards -y)."""
    offset = np.array([x, y, 0.0])
    return [p.placed(offset, yaw) for p in parts]
