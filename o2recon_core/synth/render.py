"""Vectorised numpy ray caster for a `Layout`: exact z-depth, instance, label, normals, colour.

Every pixel centre gets one ray (through `camera.camera_rays`, so the pixel-centre and axis
conventions are camera.py's). Each primitive is only tested against the rays inside its
projected screen rectangle. Depth is z-depth (`camera.ray_z_scale`), never the distance along
the ray. The same pass gives each object's amodal silhouette: its own hits, ignoring
everything else.

Speed (a 1296x968 colour frame is 1.25 M rays): the per-pixel work runs in blocks of
`_BLOCK` pixels whose temporaries stay in cache, on 1-D arrays (numpy broadcasts (N, 3) by
(3,) several times slower), and on the hit pixels sorted by surface once per frame, so that
normals and textures work on contiguous slices. Every operation is per pixel and in the same
order as the plain (N, 3) formulas, so the images are the same to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np

from o2recon_core.camera import Intrinsics, camera_rays, pixel_grid, project, ray_z_scale
from o2recon_core.synth.labels import LABEL_ID
from o2recon_core.synth.layout import FACE_SURFACES, Layout, Room
from o2recon_core.synth.texture import albedo

ROOM = -1  # primitive index of the room's shell
_BLOCK = 1 << 14  # pixels per block of per-pixel work: its float64 temporaries stay in a core's cache
_LIGHT_AMBIENT, _LIGHT_LAMP, _LIGHT_HEAD = 0.32, 0.62, 0.18


def _blocks(n: int, width: int = 1) -> list[slice]:
    """Even slices of range(n) of items of `width` pixels (image rows), at most _BLOCK pixels each.

    numpy is several times faster on arrays that stay in cache, and every operation here is per
    pixel, so the result is the same to the bit. Even, so that no slice holds a single pixel
    unless all do: numpy's matmul takes another path for a lone row, which may round differently.
    """
    k = min(max(1, -(-n * width // _BLOCK)), max(n, 1))
    edges = [n * j // k for j in range(k + 1)]
    return [slice(a, b) for a, b in zip(edges, edges[1:])]


@lru_cache(maxsize=4)
def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """`camera.pixel_grid`, made once per image size (read-only)."""
    u, v = pixel_grid(width, height)
    u.flags.writeable = v.flags.writeable = False
    return u, v


class Group(NamedTuple):
    """The surface samples (a slice of `Hits.order`) of the pixels that see one primitive or room face."""

    prim: int  # primitive index, ROOM for the room
    face: int  # the room face (0..5) where prim == ROOM, else -1
    samples: slice

    def blocks(self) -> list[slice]:
        """`samples` cut as `_blocks` cuts."""
        start = self.samples.start
        return [slice(start + b.start, start + b.stop) for b in _blocks(self.samples.stop - start)]


@dataclass
class Hits:
    """What one camera sees: per-pixel arrays of shape (H, W), and the surface seen, sample by sample.

    The samples (points, normals, ray directions) are the pixels in `order`: grouped by
    primitive and room face (`groups`), ascending within a group. Normals and shading work on
    a group at a time, so there they are contiguous slices, not scattered pixels.
    """

    intrinsics: Intrinsics
    pose: np.ndarray
    prim: np.ndarray  # primitive index, ROOM for the shell
    face: np.ndarray  # room face index (meaningful where prim == ROOM)
    instance: np.ndarray  # instance id, 0 for the room
    label: np.ndarray  # label id
    amodal: dict[int, np.ndarray] | None  # instance id -> bool silhouette as if alone
    order: np.ndarray  # (H * W,) flat pixel index of each sample
    groups: list[Group]
    ray_length: np.ndarray  # (H * W,) distance along the ray to the hit, per sample
    points: np.ndarray  # (H * W, 3) world hit points, per sample
    normals: np.ndarray  # (H * W, 3) outward unit normals, per sample
    dirs: np.ndarray  # (H * W, 3) unit ray directions, per sample

    def image(self, per_sample: np.ndarray) -> np.ndarray:
        """Per-sample values (H * W, ...) back on the pixel grid (H, W, ...)."""
        out = np.empty_like(per_sample)
        if per_sample.ndim == 1:
            out[self.order] = per_sample
        else:  # per channel: scattering (N, C) rows is slower
            for k in range(per_sample.shape[1]):
                out[:, k][self.order] = per_sample[:, k]
        return out.reshape(self.prim.shape + per_sample.shape[1:])

    @cached_property
    def depth(self) -> np.ndarray:
        """z-depth in metres (float64); on first use (the colour camera's is not needed)."""
        return self.image(self.ray_length * ray_z_scale(self.dirs, self.pose))

    @property
    def view_cosine(self) -> np.ndarray:
        """|cos| of the angle between the ray and the surface normal (0 at grazing incidence)."""
        return self.image(np.abs(np.einsum("nc,nc->n", self.normals, self.dirs)))


class Renderer:
    """Casts rays against a layout's room and furniture primitives."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self.prims = [p for obj in layout.objects for p in obj.parts]
        n_faces = len(FACE_SURFACES)
        # per pixel a surface key: the room face (0..5) or n_faces + the primitive index; these
        # tables turn it into instance and label ids, and its small dtype sorts it by radix
        self.key_instance = np.array([0] * n_faces + [obj.instance_id for obj in layout.objects for _ in obj.parts],
                                     dtype=np.int32)
        self.key_label = np.array([LABEL_ID[s] for s in FACE_SURFACES] +
                                  [LABEL_ID[obj.category] for obj in layout.objects for _ in obj.parts], dtype=np.int32)
        self.key_dtype = np.min_scalar_type(len(self.key_label) - 1)
        self.prim_instance = self.key_instance[n_faces:]
        room = layout.room
        self.room_normals = Room.normals(np.arange(n_faces))
        self.corners = np.stack([p.corners() for p in self.prims])  # (P, 8, 3) bounds for screen culling
        self.light = np.array([room.width * 0.5, room.depth * 0.55, room.height - 0.1])

    def _screen_rects(self, K: Intrinsics, pose: np.ndarray) -> list[tuple[int, int, int, int] | None]:
        """Per primitive, the pixel rectangle (u0, u1, v0, v1) that holds its projection, None if off-screen."""
        uv, z = project(self.corners.reshape(-1, 3), K, pose)
        uv, z = uv.reshape(-1, 8, 2), z.reshape(-1, 8)
        rects: list[tuple[int, int, int, int] | None] = []
        for puv, pz in zip(uv, z):
            if np.all(pz <= 0):
                rects.append(None)
                continue
            if np.any(pz <= 1e-3):  # straddles the camera plane: test every pixel
                rects.append((0, K.width, 0, K.height))
                continue
            u0, v0 = np.floor(puv.min(axis=0)).astype(int) - 1
            u1, v1 = np.ceil(puv.max(axis=0)).astype(int) + 2
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, K.width), min(v1, K.height)
            rects.append(None if u0 >= u1 or v0 >= v1 else (int(u0), int(u1), int(v0), int(v1)))
        return rects

    def cast(self, K: Intrinsics, pose: np.ndarray, amodal: bool = False) -> Hits:
        u, v = _pixel_grid(K.width, K.height)
        origin, dirs = camera_rays(K, pose, u, v)
        origin = origin[0]
        H, W = K.height, K.width
        best_t, face = np.empty(H * W), np.empty(H * W, np.int64)
        for b in _blocks(H * W):
            best_t[b], face[b] = self.layout.room.intersect(origin, dirs[b])
        dirs_img = dirs.reshape(H, W, 3)
        best_t = best_t.reshape(H, W)
        prim = np.full((H, W), ROOM, dtype=np.int32)
        masks = {obj.instance_id: np.zeros((H, W), bool) for obj in self.layout.objects} if amodal else None
        for i, (p, rect) in enumerate(zip(self.prims, self._screen_rects(K, pose))):
            if rect is None:
                continue
            u0, u1, v0, v1 = rect
            for r in _blocks(v1 - v0, u1 - u0):
                rows = slice(v0 + r.start, v0 + r.stop)
                sub = dirs_img[rows, u0:u1]
                t = p.intersect(origin, sub.reshape(-1, 3)).reshape(sub.shape[:2])
                if masks is not None:
                    masks[int(self.prim_instance[i])][rows, u0:u1] |= np.isfinite(t)
                nearest = best_t[rows, u0:u1]
                closer = t < nearest
                np.copyto(nearest, t, where=closer)
                np.copyto(prim[rows, u0:u1], i, where=closer)
        key = np.where(prim.ravel() >= 0, prim.ravel() + len(FACE_SURFACES), face).astype(self.key_dtype)
        order, groups = self._groups(key)
        dirs_s = dirs.take(order, axis=0)
        ray_length = best_t.ravel().take(order)
        points, normals = np.empty_like(dirs_s), np.empty_like(dirs_s)
        for g in groups:
            for b in g.blocks():  # each block's points and normals while it is in cache
                for k in range(3):  # origin + t * dir
                    np.multiply(ray_length[b], dirs_s[b, k], out=points[b, k])
                    points[b, k] += origin[k]
                normals[b] = self.room_normals[g.face] if g.prim == ROOM else self.prims[g.prim].normals(points[b])
        instance, label = self.key_instance.take(key).reshape(H, W), self.key_label.take(key).reshape(H, W)
        return Hits(K, pose, prim, face.reshape(H, W), instance, label, masks, order, groups, ray_length, points,
                    normals, dirs_s)

    @staticmethod
    def _groups(key: np.ndarray) -> tuple[np.ndarray, list[Group]]:
        """The pixels sorted by surface key (see __init__; one stable radix sort), and the groups."""
        order = np.argsort(key, kind="stable")
        ends = np.cumsum(np.bincount(key))
        n_faces = len(FACE_SURFACES)
        return order, [Group(ROOM, k, slice(s, e)) if k < n_faces else Group(k - n_faces, -1, slice(s, e))
                       for k, (s, e) in enumerate(zip(np.append(0, ends[:-1]), ends)) if e > s]

    def _albedo(self, g: Group, points: np.ndarray) -> np.ndarray:
        """Surface colour (N, 3) of the group's surface at some of its points."""
        if g.prim == ROOM:
            room = self.layout.room
            return albedo(room.material(FACE_SURFACES[g.face]), room.texture_coords(points, g.face))
        prim = self.prims[g.prim]
        return albedo(prim.material, prim.local_coords(points))

    def shade(self, hits: Hits) -> np.ndarray:
        """Colour image (H, W, 3) uint8: textured albedo under ambient, a ceiling lamp and a headlight."""
        img = np.empty(hits.points.shape, np.uint8)
        for g in hits.groups:
            for b in g.blocks():
                img[b] = self._lit(self._albedo(g, hits.points[b]), hits.points[b], hits.normals[b], hits.dirs[b])
        return hits.image(img)

    def _lit(self, colour: np.ndarray, pts: np.ndarray, nrm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """`colour` (N, 3) under the lights, scaled to [0, 255] and rounded (in place).

        Per coordinate and in place, in the order of the (N, 3) sums this replaces
        (``((x0 + x1) + x2)``), so the result is the same to the bit.
        """
        lx, ly, lz = (self.light[k] - pts[:, k] for k in range(3))
        dist = lx * lx
        dist += ly * ly
        dist += lz * lz
        np.sqrt(dist, out=dist)
        lamp = nrm[:, 0] * lx
        lamp /= dist
        for n, l in ((nrm[:, 1], ly), (nrm[:, 2], lz)):
            term = n * l
            term /= dist
            lamp += term
        np.clip(lamp, 0.0, None, out=lamp)
        dist *= dist  # now the lamp's fall-off 2 / (1 + d^2 / 4)
        dist *= 0.25
        dist += 1.0
        lamp *= np.divide(2.0, dist, out=dist)
        head = nrm[:, 0] * dirs[:, 0]
        head += nrm[:, 1] * dirs[:, 1]
        head += nrm[:, 2] * dirs[:, 2]
        np.abs(head, out=head)
        lamp *= _LIGHT_LAMP
        lamp += _LIGHT_AMBIENT
        head *= _LIGHT_HEAD
        lamp += head
        for k in range(3):
            colour[:, k] *= lamp
        np.clip(colour, 0.0, 1.0, out=colour)
        colour *= 255.0
        return np.round(colour, out=colour)

    def unoccluded(self, K: Intrinsics, pose: np.ndarray, points: np.ndarray, tol: float = 0.003) -> np.ndarray:
        """True for surface points (N, 3) inside the image that no primitive hides from the camera at `pose`.

        A point is hidden when the ray from the camera centre hits something more than `tol` before
        reaching it; a point on the far side of its own part is hidden by that part's near side.
        Points are sorted by image row so each primitive is tested only against those in its
        screen rectangle.
        """
        origin = pose[:3, 3]
        dirs = np.empty_like(points)  # (points - origin) / |points - origin|, per coordinate as np.linalg.norm sums
        for k in range(3):
            np.subtract(points[:, k], origin[k], out=dirs[:, k])
        dist = np.sqrt((dirs[:, 0] * dirs[:, 0] + dirs[:, 1] * dirs[:, 1]) + dirs[:, 2] * dirs[:, 2])
        scale = np.maximum(dist, 1e-12)
        for k in range(3):
            dirs[:, k] /= scale
        uv, _ = project(points, K, pose)
        order = np.argsort(uv[:, 1], kind="stable")
        rows, cols = uv[:, 1].take(order), uv[:, 0].take(order)
        hidden = np.zeros(len(points), bool)
        for p, rect in zip(self.prims, self._screen_rects(K, pose)):
            if rect is None:
                continue
            u0, u1, v0, v1 = rect
            lo, hi = np.searchsorted(rows, [v0 - 1.0, v1], side="left")
            sel = order[lo:hi][(cols[lo:hi] >= u0 - 1.0) & (cols[lo:hi] <= u1)]
            if len(sel):
                hidden[sel] |= p.intersect(origin, dirs.take(sel, axis=0)) < dist[sel] - tol
        return ~hidden
