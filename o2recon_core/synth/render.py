"""Vectorised numpy ray caster for a `Layout`: exact z-depth, instance, label, normals, colour.

Every pixel centre gets one ray (through `camera.camera_rays`, so the pixel-centre and axis
conventions are camera.py's). Each primitive is only tested against the rays inside its
projected screen rectangle, which keeps a 1296x968 frame with ~40 primitives near a second on
one core. Depth is z-depth (`camera.ray_z_scale`), never the distance along the ray. The same
pass gives each object's amodal silhouette: its own hits, ignoring everything else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.camera import Intrinsics, camera_rays, pixel_grid, project, ray_z_scale
from o2recon_core.synth.labels import LABEL_ID
from o2recon_core.synth.layout import CEILING, FLOOR, WALL, Layout
from o2recon_core.synth.texture import albedo

ROOM = -1  # primitive index of the room's shell
_LIGHT_AMBIENT, _LIGHT_LAMP, _LIGHT_HEAD = 0.32, 0.62, 0.18


@dataclass
class Hits:
    """What one camera sees: per-pixel arrays of shape (H, W) unless noted."""

    intrinsics: Intrinsics
    pose: np.ndarray
    depth: np.ndarray  # z-depth in metres (float64)
    prim: np.ndarray  # primitive index, ROOM for the shell
    face: np.ndarray  # room face index (meaningful where prim == ROOM)
    points: np.ndarray  # (H, W, 3) world hit points
    normals: np.ndarray  # (H, W, 3) outward unit normals
    dirs: np.ndarray  # (H, W, 3) unit ray directions
    instance: np.ndarray  # instance id, 0 for the room
    label: np.ndarray  # label id
    amodal: dict[int, np.ndarray] | None  # instance id -> bool silhouette as if alone

    @property
    def view_cosine(self) -> np.ndarray:
        """|cos| of the angle between the ray and the surface normal (0 at grazing incidence)."""
        return np.abs(np.einsum("hwc,hwc->hw", self.normals, self.dirs))


class Renderer:
    """Casts rays against a layout's room and furniture primitives."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self.prims = [p for obj in layout.objects for p in obj.parts]
        self.prim_instance = np.array([obj.instance_id for obj in layout.objects for _ in obj.parts], dtype=np.int32)
        self.prim_label = np.array([LABEL_ID[obj.category] for obj in layout.objects for _ in obj.parts], dtype=np.int32)
        room = layout.room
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
        u, v = pixel_grid(K.width, K.height)
        origin, dirs = camera_rays(K, pose, u, v)
        origin = origin[0]
        t_room, face = self.layout.room.intersect(origin, dirs)
        H, W = K.height, K.width
        dirs_img = dirs.reshape(H, W, 3)
        best_t = t_room.reshape(H, W).copy()
        prim = np.full((H, W), ROOM, dtype=np.int32)
        masks = {obj.instance_id: np.zeros((H, W), bool) for obj in self.layout.objects} if amodal else None
        for i, (p, rect) in enumerate(zip(self.prims, self._screen_rects(K, pose))):
            if rect is None:
                continue
            u0, u1, v0, v1 = rect
            sub = dirs_img[v0:v1, u0:u1]
            t = p.intersect(origin, sub.reshape(-1, 3)).reshape(sub.shape[:2])
            if masks is not None:
                masks[int(self.prim_instance[i])][v0:v1, u0:u1] |= np.isfinite(t)
            closer = t < best_t[v0:v1, u0:u1]
            best_t[v0:v1, u0:u1][closer] = t[closer]
            prim[v0:v1, u0:u1][closer] = i
        points = origin + best_t.reshape(-1, 1) * dirs
        normals = self._normals(points, prim.ravel(), face)
        depth = (best_t.ravel() * ray_z_scale(dirs, pose)).reshape(H, W)
        instance = np.where(prim >= 0, self.prim_instance[np.maximum(prim, 0)], 0)
        room_labels = np.array([LABEL_ID[WALL]] * 4 + [LABEL_ID[FLOOR], LABEL_ID[CEILING]], dtype=np.int32)
        label = np.where(prim >= 0, self.prim_label[np.maximum(prim, 0)], room_labels[face.reshape(H, W)])
        return Hits(K, pose, depth, prim, face.reshape(H, W), points.reshape(H, W, 3), normals.reshape(H, W, 3),
                    dirs_img, instance.astype(np.int32), label.astype(np.int32), masks)

    def _groups(self, prim: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """(primitive index, flat pixel indices) for every primitive that was hit, room first."""
        order = np.argsort(prim, kind="stable")
        ids, starts = np.unique(prim[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        return [(int(i), order[s:e]) for i, s, e in zip(ids, starts, ends)]

    def _normals(self, points: np.ndarray, prim: np.ndarray, face: np.ndarray) -> np.ndarray:
        normals = np.empty_like(points)
        for i, idx in self._groups(prim):
            if i == ROOM:
                normals[idx] = self.layout.room.normals(face[idx])
            else:
                normals[idx] = self.prims[i].normals(points[idx])
        return normals

    def shade(self, hits: Hits) -> np.ndarray:
        """Colour image (H, W, 3) uint8: textured albedo under ambient, a ceiling lamp and a headlight."""
        pts, nrm, dirs = hits.points.reshape(-1, 3), hits.normals.reshape(-1, 3), hits.dirs.reshape(-1, 3)
        prim, face = hits.prim.ravel(), hits.face.ravel()
        colour = np.empty_like(pts)
        room = self.layout.room
        for i, idx in self._groups(prim):
            if i == ROOM:
                surf = room.surface(face[idx])
                uvw = room.texture_coords(pts[idx], face[idx])
                for name in (FLOOR, WALL, CEILING):
                    sel = surf == name
                    if np.any(sel):
                        colour[idx[sel]] = albedo(room.material(name), uvw[sel])
            else:
                p = self.prims[i]
                colour[idx] = albedo(p.material, p.local_coords(pts[idx]))
        to_light = self.light - pts
        dist = np.linalg.norm(to_light, axis=1, keepdims=True)
        lamp = np.clip(np.sum(nrm * to_light / dist, axis=1), 0.0, None) * (2.0 / (1.0 + dist[:, 0] ** 2 * 0.25))
        head = np.abs(np.sum(nrm * dirs, axis=1))
        light = _LIGHT_AMBIENT + _LIGHT_LAMP * lamp + _LIGHT_HEAD * head
        img = np.clip(colour * light[:, None], 0.0, 1.0) * 255.0
        return np.round(img).astype(np.uint8).reshape(hits.depth.shape + (3,))

    def unoccluded(self, K: Intrinsics, pose: np.ndarray, points: np.ndarray, tol: float = 0.003) -> np.ndarray:
        """True for surface points (N, 3) inside the image that no primitive hides from the camera at `pose`.

        A point is hidden when the ray from the camera centre hits something more than `tol` before
        reaching it; a point on the far side of its own part is hidden by that part's near side.
        Points are sorted by image row so each primitive is tested only against those in its
        screen rectangle.
        """
        origin = pose[:3, 3]
        vec = points - origin
        dist = np.linalg.norm(vec, axis=1)
        dirs = vec / np.maximum(dist[:, None], 1e-12)
        uv, _ = project(points, K, pose)
        order = np.argsort(uv[:, 1], kind="stable")
        rows = uv[order, 1]
        hidden = np.zeros(len(points), bool)
        for p, rect in zip(self.prims, self._screen_rects(K, pose)):
            if rect is None:
                continue
            u0, u1, v0, v1 = rect
            lo, hi = np.searchsorted(rows, [v0 - 1.0, v1], side="left")
            sel = order[lo:hi]
            sel = sel[(uv[sel, 0] >= u0 - 1.0) & (uv[sel, 0] <= u1)]
            if len(sel):
                hidden[sel] |= p.intersect(origin, dirs[sel]) < dist[sel] - tol
        return ~hidden
