"""Ground truth that needs the whole sequence: which surface the depth camera saw, how hidden objects are.

- Visible surface: the complete mesh is cut into faces no longer than `face_size` (longest-edge
  bisection, so thin cylinder facets are not over-refined); a face counts as seen when its
  centroid, in some valid-pose frame, lies inside the depth image, within the sensor's range,
  on a side facing the camera, and nothing hides it (exact ray test against the primitives).
  `gt/visible/<id>.ply` is the mesh of the seen faces.
- Occlusion: per object, 1 - (instance pixels) / (amodal pixels) summed over valid frames, on
  the instance-image grid. Frame-border truncation is not counted (the amodal mask is clipped
  to the image too).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from o2recon_core.camera import Intrinsics, project
from o2recon_core.synth.render import Renderer


def bisect_to_size(triangles: np.ndarray, size: float) -> np.ndarray:
    """Split triangles (N, 3, 3) at the midpoint of their longest edge until no edge exceeds `size`.

    The result covers exactly the same surface; it may have T-junctions, which sampling and
    distance queries do not mind.
    """
    done = []
    tri = np.asarray(triangles, dtype=np.float64)
    while len(tri):
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
        length = np.linalg.norm(edges, axis=2)
        long = length.max(axis=1) > size
        done.append(tri[~long])
        tri, k = tri[long], length[long].argmax(axis=1)
        # rotate each triangle so its longest edge is (a, b), then split at the midpoint m of ab
        idx = (k[:, None] + np.arange(3)) % 3
        a, b, c = (tri[np.arange(len(tri)), idx[:, j]] for j in range(3))
        m = 0.5 * (a + b)
        tri = np.concatenate([np.stack([a, m, c], axis=1), np.stack([m, b, c], axis=1)])
    return np.concatenate(done) if done else np.zeros((0, 3, 3))


class VisibleSurface:
    """Accumulates, frame by frame, which faces of each object's complete surface were observed."""

    def __init__(self, complete: dict[int, trimesh.Trimesh], face_size: float) -> None:
        self.meshes: dict[int, trimesh.Trimesh] = {}
        for obj_id, mesh in complete.items():
            tri = bisect_to_size(mesh.triangles, face_size)
            self.meshes[obj_id] = trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3))
        # all objects' faces in one array, so each frame is a single vectorised pass
        self.owner = np.concatenate([np.full(len(m.faces), i) for i, m in self.meshes.items()])
        self.centroids = np.concatenate([m.triangles_center for m in self.meshes.values()])
        self.normals = np.concatenate([m.face_normals for m in self.meshes.values()])
        self.seen = np.zeros(len(self.owner), bool)

    def observe(self, renderer: Renderer, K: Intrinsics, pose: np.ndarray, depth_range: tuple[float, float]) -> None:
        todo = np.flatnonzero(~self.seen)  # a face seen once stays seen
        pts, nrm = self.centroids.take(todo, axis=0), self.normals.take(todo, axis=0)
        uv, z = project(pts, K, pose)
        cam = pose[:3, 3]
        facing = nrm[:, 0] * (cam[0] - pts[:, 0])  # n . (camera - centroid), summed as np.sum sums (x + y) + z
        for k in (1, 2):
            facing += nrm[:, k] * (cam[k] - pts[:, k])
        facing = facing > 0
        inside = (uv[:, 0] > -0.5) & (uv[:, 0] < K.width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < K.height - 0.5)
        cand = np.nonzero(facing & inside & (z >= depth_range[0]) & (z <= depth_range[1]))[0]
        self.seen[todo[cand]] = renderer.unoccluded(K, pose, pts.take(cand, axis=0))

    def merge(self, seen: np.ndarray) -> None:
        """Add the faces another process's frames saw (same scene, same face order)."""
        self.seen |= seen

    def _seen_faces(self, obj_id: int) -> np.ndarray:
        return self.seen[self.owner == obj_id]

    def visible_mesh(self, obj_id: int) -> trimesh.Trimesh:
        """The seen faces as one mesh (empty when none was seen)."""
        seen = self._seen_faces(obj_id)
        return self.meshes[obj_id].submesh([np.nonzero(seen)[0]], append=True) if seen.any() else trimesh.Trimesh()

    def seen_fraction(self, obj_id: int) -> float:
        """Share of the complete surface area that was observed."""
        area = self.meshes[obj_id].area_faces
        return float(area[self._seen_faces(obj_id)].sum() / area.sum())


@dataclass
class Occlusion:
    """Visible vs amodal pixel counts per object over the valid frames."""

    visible_px: dict[int, int] = field(default_factory=dict)
    amodal_px: dict[int, int] = field(default_factory=dict)
    frames: dict[int, int] = field(default_factory=dict)  # frames where the object is visible at all

    def observe(self, instance: np.ndarray, amodal: dict[int, np.ndarray]) -> None:
        counts = np.bincount(instance.ravel(), minlength=max(amodal, default=0) + 1)
        for obj_id, mask in amodal.items():
            vis = int(counts[obj_id])
            self.visible_px[obj_id] = self.visible_px.get(obj_id, 0) + vis
            self.amodal_px[obj_id] = self.amodal_px.get(obj_id, 0) + int(np.count_nonzero(mask))
            self.frames[obj_id] = self.frames.get(obj_id, 0) + int(vis > 0)

    def merge(self, other: "Occlusion") -> None:
        """Add another set of frames' counts."""
        for mine, theirs in ((self.visible_px, other.visible_px), (self.amodal_px, other.amodal_px),
                             (self.frames, other.frames)):
            for obj_id, count in theirs.items():
                mine[obj_id] = mine.get(obj_id, 0) + count

    def ratio(self, obj_id: int) -> float:
        """Fraction of the object's in-image silhouette that other things hide (0 = never hidden)."""
        amodal = self.amodal_px.get(obj_id, 0)
        return 0.0 if amodal == 0 else 1.0 - self.visible_px[obj_id] / amodal
