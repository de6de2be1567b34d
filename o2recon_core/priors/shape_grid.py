"""The learned shape prior's voxel grids: an object's evidence in, its occupancy out.

Both live on the same grid: `resolution`^3 voxels over the cube [-1, 1]^3 of the views'
normalised frame (``views.to_normalized``: the canonical rotation, scaled to the bounding
sphere the trainer fits, `train/bounds.py`), array axes (x, y, z), z up. The network sees what
the field sees, in the same place, whether the views come from a generated scene (training
data) or from a user's scan (run time): `evidence_grid` is the one function for both.

Evidence channels (`CHANNELS`), per voxel centre:
- *surface*: a fused visible depth point lies in the voxel;
- *free*: not surface, and seen not to be the object (`observations.evidence`: two views' depth
  lies beyond it, or on it outside the updated mask) or seen through by two of the scan's frames
  (`views.seen_through`);
- *unknown*: neither;
- *hull*: inside the updated mask of every view it projects into (the visual hull of the
  in-painted silhouettes).
"""

from __future__ import annotations

import numpy as np

from o2recon_core.camera import project_to_pixels
from o2recon_core.priors.observations import evidence, visible_cloud
from o2recon_core.views import ObjectViews

CHANNELS = ("surface", "free", "unknown", "hull")
#: Voxels per side of the grids (over the normalised cube [-1, 1]^3).
RESOLUTION = 32
#: Visible points binned into the surface channel (a fixed random subset).
SURFACE_POINTS = 200_000
#: The scan's frames that must see through a voxel centre before it is free.
SEEN_THROUGH_FRAMES = 2


def voxel_centres(resolution: int = RESOLUTION) -> np.ndarray:
    """Normalised centres (R, R, R, 3) of the grid's voxels, array axes x, y, z."""
    c = (np.arange(resolution) + 0.5) * (2.0 / resolution) - 1.0
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)


def voxel_index(points_norm: np.ndarray, resolution: int = RESOLUTION) -> tuple[np.ndarray, np.ndarray]:
    """Integer voxel indices (P, 3) of normalised points and which of them fall inside the cube."""
    ijk = np.floor((np.asarray(points_norm) + 1.0) * (resolution / 2.0)).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < resolution), axis=1)
    return ijk, inside


def evidence_grid(views: ObjectViews, resolution: int = RESOLUTION, seed: int = 0) -> np.ndarray:
    """The object's evidence (4, R, R, R) float32 in {0, 1}, channels `CHANNELS`; `views` in the
    normalisation the field trains in (after `fit_bounding_sphere`)."""
    R = resolution
    surface = np.zeros((R, R, R), bool)
    points, _ = visible_cloud(views, SURFACE_POINTS, seed)
    if len(points):
        ijk, inside = voxel_index(views.to_normalized(points), R)
        ijk = ijk[inside]
        surface[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    world = views.to_world(voxel_centres(R).reshape(-1, 3))
    free = evidence(views, world).empty
    if views.seen_through is not None:
        free |= views.seen_through.empty(world, min_frames=SEEN_THROUGH_FRAMES)
    in_image, in_mask = np.zeros(len(world), int), np.zeros(len(world), int)
    for pose, mask in zip(views.poses, views.updated_masks):
        idx, pu, pv, _ = project_to_pixels(world, views.intrinsics, pose)
        in_image[idx] += 1
        in_mask[idx[mask[pv, pu]]] += 1
    hull = (in_image > 0) & (in_mask == in_image)
    free = free.reshape(R, R, R) & ~surface
    unknown = ~surface & ~free
    return np.stack([surface, free, unknown, hull.reshape(R, R, R)]).astype(np.float32)


def occupancy_grid(vertices_norm: np.ndarray, faces: np.ndarray, resolution: int = RESOLUTION,
                   supersample: int = 3) -> np.ndarray:
    """Share (R, R, R) float32 of each voxel inside a closed mesh given in the normalised frame:
    `supersample`^3 points per voxel, each inside where a vertical line through it crosses the
    mesh an odd number of times below it (the ground truth `gt/complete` meshes are watertight).
    """
    R, S = resolution, supersample
    n = R * S
    step = 2.0 / n
    # sample columns off any vertex or edge of axis-aligned furniture (a line through an edge counts twice)
    xy = (np.arange(n) + 0.5) * step - 1.0 + 1.234567e-5
    v = np.asarray(vertices_norm, dtype=np.float64)
    tri = v[np.asarray(faces)]  # (T, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    keep = np.abs(det) > 1e-14  # vertical faces never cross a vertical line
    a, b, c, det = a[keep], b[keep], c[keep], det[keep]
    lo = np.clip(np.ceil((np.minimum(np.minimum(a, b), c)[:, :2] + 1.0) / step - 0.5), 0, n)
    hi = np.clip(np.floor((np.maximum(np.maximum(a, b), c)[:, :2] + 1.0) / step - 0.5), -1, n - 1)
    counts = np.zeros((n, n, n + 1), np.int32)  # crossings per column below each sample
    span = np.maximum(hi - lo + 1, 0).astype(np.int64)
    sizes = span[:, 0] * span[:, 1]
    for start in range(0, len(sizes), 20_000):  # bounded memory: (triangle, column) pairs per chunk
        sl = slice(start, start + 20_000)
        t = np.repeat(np.arange(start, min(start + 20_000, len(sizes))), sizes[sl])
        if len(t) == 0:
            continue
        offsets = np.arange(len(t)) - np.repeat(np.cumsum(sizes[sl]) - sizes[sl], sizes[sl])
        i = (lo[t, 0] + offsets // span[t, 1]).astype(np.int64)
        j = (lo[t, 1] + offsets % span[t, 1]).astype(np.int64)
        px, py = xy[i], xy[j]
        w1 = ((px - a[t, 0]) * (c[t, 1] - a[t, 1]) - (c[t, 0] - a[t, 0]) * (py - a[t, 1])) / det[t]
        w2 = ((b[t, 0] - a[t, 0]) * (py - a[t, 1]) - (px - a[t, 0]) * (b[t, 1] - a[t, 1])) / det[t]
        hit = (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
        z = (1 - w1 - w2) * a[t, 2] + w1 * b[t, 2] + w2 * c[t, 2]
        k = np.clip(np.ceil((z[hit] + 1.0) / step - 0.5), 0, n).astype(np.int64)  # first sample above
        np.add.at(counts, (i[hit], j[hit], k), 1)
    inside = (np.cumsum(counts, axis=2)[:, :, :n] % 2).astype(np.float32)
    return inside.reshape(R, S, R, S, R, S).mean(axis=(1, 3, 5))
