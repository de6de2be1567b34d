"""Meshes from fields and volumes, and what happens to them before they are saved.

Used by extraction (an SDF sampled on a world grid -> `marching_cubes_volume` ->
`remove_unseen_faces` -> `color_vertices` -> `export_mesh`) and by the TSDF
baseline (`marching_cubes_volume` with a mask of observed voxels). Functions here are generic:
they know nothing about networks or scans, only arrays, cameras (`camera.py`) and trimesh.

Sign convention: an SDF is negative inside and positive outside; faces are wound so that
normals point outwards (positive volume for closed meshes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from o2recon_core.camera import Intrinsics, project
from o2recon_core.errors import O2ReconError
from o2recon_core.fileio import atomic_path

EXPORT_SUFFIXES = (".ply", ".obj", ".glb")


@dataclass(frozen=True)
class Grid:
    """A regular grid of sample points with cubic voxels: point (i, j, k) = origin + voxel * (i, j, k)."""

    origin: np.ndarray  # (3,)
    voxel_size: float
    shape: tuple[int, int, int]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def points(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Coordinates (N, 3) of the samples with flat (C-order, x slowest) indices [start, stop)."""
        stop = self.size if stop is None else min(stop, self.size)
        return self.coords(np.arange(start, stop))

    def coords(self, flat_indices: np.ndarray) -> np.ndarray:
        """Coordinates (N, 3) of the samples with the given flat (C-order) indices."""
        ijk = np.stack(np.unravel_index(np.asarray(flat_indices), self.shape), axis=1)
        return np.asarray(self.origin, dtype=np.float64) + ijk * self.voxel_size


def make_grid(bbox_min: Sequence[float], bbox_max: Sequence[float], resolution: int) -> Grid:
    """Grid with `resolution` samples along the box's longest side and the same spacing on the others.

    Cubic voxels keep marching cubes isotropic; the shorter sides get as many samples as it takes
    to reach at least `bbox_max`, starting exactly at `bbox_min`.
    """
    lo, hi = np.asarray(bbox_min, dtype=np.float64), np.asarray(bbox_max, dtype=np.float64)
    extent = hi - lo
    if resolution < 2 or not np.all(extent > 0):
        raise ValueError(f"need resolution >= 2 and a box with positive size, got {resolution} and {lo}..{hi}")
    voxel = float(extent.max()) / (resolution - 1)
    shape = tuple(int(n) for n in np.ceil(extent / voxel - 1e-9).astype(int) + 1)
    return Grid(lo, voxel, shape)  # type: ignore[arg-type]


def grid_points(bbox_min: Sequence[float], bbox_max: Sequence[float], resolution: int) -> np.ndarray:
    """All sample points (N, 3) of `make_grid`; for large grids use `Grid.points` in chunks instead."""
    return make_grid(bbox_min, bbox_max, resolution).points()


def sdf_to_mesh(sdf_fn: Callable[[np.ndarray], np.ndarray], bbox_min: Sequence[float],
                bbox_max: Sequence[float], resolution: int, chunk: int = 65536) -> trimesh.Trimesh:
    """Zero level set of `sdf_fn` inside the box, vertices in the same coordinates as the box.

    `sdf_fn` maps (N, 3) float64 points to N signed distances (any array-like of N values; a
    torch model wraps itself, e.g. ``lambda p: model(torch.from_numpy(p).float()).detach().numpy()``).
    """
    grid = make_grid(bbox_min, bbox_max, resolution)
    return marching_cubes_volume(sample_volume(sdf_fn, grid, chunk), grid.origin, grid.voxel_size)


def sample_volume(fn: Callable[[np.ndarray], np.ndarray], grid: Grid, chunk: int = 65536) -> np.ndarray:
    """`fn` at every sample of `grid`, shaped `grid.shape` (float32). `fn` maps (N, 3) points to N
    values and sees at most `chunk` points at a time, so that a 512^3 grid fits in memory."""
    volume = np.empty(grid.size, dtype=np.float32)
    for start in range(0, grid.size, chunk):
        pts = grid.points(start, start + chunk)
        values = np.asarray(fn(pts), dtype=np.float32).reshape(-1)
        if values.shape[0] != pts.shape[0]:
            raise ValueError(f"the sampled function returned {values.shape[0]} values for {pts.shape[0]} points")
        volume[start:start + len(pts)] = values
    return volume.reshape(grid.shape)


#: Samples per slab where a whole grid would be processed at once (4M: ~100 MB per float64 array).
SLAB_SAMPLES = 1 << 22


def sample_near_surface(fn: Callable[[np.ndarray], np.ndarray], grid: Grid, step: int = 4, safety: float = 1.5,
                        chunk: int = 65536) -> tuple[np.ndarray, float]:
    """`sample_volume` for a signed distance: exact near its zero level set, interpolated elsewhere.

    `fn` is evaluated on every `step`-th sample first; a sample whose trilinear estimate from
    those lies within `safety` coarse-cell diagonals of zero is evaluated itself, the rest keep
    the estimate. Marching cubes only looks at the cells the surface crosses, whose corners are
    all evaluated, so the mesh is the dense one's; what it can miss is a floater smaller than a
    coarse cell far from the surface, which extraction drops as a fragment anyway. An SDF's
    value bounds the distance to its surface, so the band (1.5 diagonals) holds every crossing
    while the field stays within 1.5x of unit gradient, which the eikonal term keeps it at.
    Returns the volume and the share of samples evaluated exactly.
    """
    from scipy.ndimage import map_coordinates

    axes = [np.unique(np.r_[np.arange(0, n, step), n - 1]) for n in grid.shape]
    coarse_grid_points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    coarse = np.empty(len(coarse_grid_points), np.float32)
    for start in range(0, len(coarse), chunk):
        ijk = coarse_grid_points[start:start + chunk]
        coarse[start:start + len(ijk)] = np.asarray(fn(grid.origin + ijk * grid.voxel_size), np.float32).reshape(-1)
    coarse = coarse.reshape([len(a) for a in axes])
    # each full-grid index as a fractional coarse index (the last coarse sample may be closer than `step`)
    frac = [np.interp(np.arange(n), a, np.arange(len(a))) for n, a in zip(grid.shape, axes)]
    band = np.float32(safety * step * grid.voxel_size * np.sqrt(3.0))
    # interpolated in slabs along x: map_coordinates copies its coordinates as float64, which for
    # a whole 384^3 grid would be 1.3 GB of the extraction's peak memory
    volume = np.empty(grid.shape, np.float32)
    rows = max(1, SLAB_SAMPLES // (grid.shape[1] * grid.shape[2]))
    for i in range(0, grid.shape[0], rows):
        slab = (len(frac[0][i:i + rows]), *grid.shape[1:])
        sparse = np.meshgrid(frac[0][i:i + rows], *frac[1:], indexing="ij", sparse=True)
        volume[i:i + rows] = map_coordinates(coarse, [np.broadcast_to(f, slab) for f in sparse], order=1,
                                             mode="nearest")
    volume = volume.reshape(-1)
    near = np.flatnonzero((volume < band) & (volume > -band))  # no float temporary of the whole grid
    for start in range(0, len(near), chunk):  # full chunks: the field's cost is per call as much as per point
        idx = near[start:start + chunk]
        volume[idx] = np.asarray(fn(grid.coords(idx)), np.float32).reshape(-1)
    return volume.reshape(grid.shape), len(near) / grid.size


def marching_cubes_volume(volume: np.ndarray, bbox_min: Sequence[float], voxel_size: float,
                          level: float = 0.0, mask: np.ndarray | None = None) -> trimesh.Trimesh:
    """Iso-surface of a sampled field; sample (i, j, k) sits at bbox_min + voxel_size * (i, j, k).

    `mask` marks the samples that carry information (e.g. voxels a TSDF observed). Faces with a
    vertex interpolated from an unmasked sample are dropped, so unknown space is never closed
    off by a spurious wall. Raises `O2ReconError` when there is no crossing of `level`.
    """
    volume = np.asarray(volume, dtype=np.float32)
    valid = np.isfinite(volume) if mask is None else (np.asarray(mask, dtype=bool) & np.isfinite(volume))
    if not valid.any() or not (volume[valid].min() < level < volume[valid].max()):
        raise O2ReconError(
            f"the field has no crossing of level {level} in the box starting at {np.round(bbox_min, 4).tolist()} "
            f"(voxel {voxel_size:g}): the surface is outside the box, or the field is empty or all inside")
    complete = bool(valid.all())
    work = volume if complete else np.where(valid, volume, np.float32(level + 1.0))  # no copy at 512^3 unless needed
    verts, faces, _, _ = marching_cubes(work, level=level, spacing=(voxel_size,) * 3, allow_degenerate=False)
    if not complete:
        idx = verts / voxel_size
        idx = np.where(np.abs(idx - np.round(idx)) < 1e-4, np.round(idx), idx)
        top = np.array(volume.shape) - 1
        lo = np.clip(np.floor(idx).astype(int), 0, top)
        hi = np.clip(np.ceil(idx).astype(int), 0, top)
        vert_ok = valid[lo[:, 0], lo[:, 1], lo[:, 2]] & valid[hi[:, 0], hi[:, 1], hi[:, 2]]
        faces = faces[vert_ok[faces].all(axis=1)]
        if len(faces) == 0:
            raise O2ReconError("the field's surface lies entirely outside the observed (masked) voxels")
    mesh = trimesh.Trimesh(verts + np.asarray(bbox_min, dtype=np.float64), faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def _keep_faces(mesh: trimesh.Trimesh, keep: np.ndarray) -> trimesh.Trimesh:
    """Copy with only the faces where `keep` is True; vertex colours follow their vertices."""
    out = mesh.copy()
    out.update_faces(np.asarray(keep, dtype=bool))
    out.remove_unreferenced_vertices()
    return out


def keep_largest_components(mesh: trimesh.Trimesh, min_fraction: float = 0.05,
                            protected: np.ndarray | None = None) -> trimesh.Trimesh:
    """Drop floating fragments: keep face-connected parts with >= min_fraction of the largest's faces.

    Relative to the largest part (not to the total) so that an object made of a few similar
    pieces, such as a table top and its legs cut apart by occlusion, keeps all of them. A part
    with a `protected` vertex (bool per vertex, e.g. on a surface the sensor saw) is kept
    whatever its size.
    """
    if len(mesh.faces) == 0:
        return mesh.copy()
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    counts = np.bincount(labels)
    keep = counts[labels] >= min_fraction * counts.max()
    if protected is not None:
        held = np.zeros(len(counts), bool)
        held[labels[np.asarray(protected)[mesh.faces].any(axis=1)]] = True
        keep |= held[labels]
    return _keep_faces(mesh, keep)


#: Taubin's shrink and inflate factors (lambda, -mu): their pass band k = 1/lambda - 1/mu = 0.11
#: keeps a surface's shape and removes what varies over a few vertices (G. Taubin, SIGGRAPH 1995).
TAUBIN_SHRINK = 0.5
TAUBIN_INFLATE = 0.53


def smooth_vertices(mesh: trimesh.Trimesh, movable: np.ndarray, iterations: int) -> trimesh.Trimesh:
    """Copy with the `movable` vertices (bool per vertex) smoothed by `iterations` of Taubin's
    alternating shrink/inflate steps over their ring of neighbours (uniform weights); the others
    are pinned. Unlike plain Laplacian smoothing it does not shrink the surface, so a 2 cm board
    keeps its thickness while the sensor's ripples on it go."""
    out = mesh.copy()
    movable = np.asarray(movable, dtype=bool)
    if iterations <= 0 or not movable.any() or len(mesh.faces) == 0:
        return out
    average = trimesh.smoothing.laplacian_calculation(out, equal_weight=True).tocsr()[movable]
    vertices = np.array(out.vertices, dtype=np.float64)
    for step in range(int(iterations)):
        factor = TAUBIN_SHRINK if step % 2 == 0 else -TAUBIN_INFLATE
        vertices[movable] += factor * (average @ vertices - vertices[movable])
    out.vertices = vertices
    return out


#: `remove_floaters`' defaults: a part is a floater when its area is below this share of the
#: largest part's and below `FLOATER_KEEP_AREA_M2` (a 40 cm chair leg, 3 cm thick, has ~0.05 m^2).
FLOATER_SHARE = 0.02
FLOATER_KEEP_AREA_M2 = 0.01


def remove_floaters(mesh: trimesh.Trimesh, share: float = FLOATER_SHARE,
                    keep_area_m2: float = FLOATER_KEEP_AREA_M2) -> trimesh.Trimesh:
    """Drop small floating pieces: face-connected parts whose surface area is below `share` of the
    largest part's and below `keep_area_m2`. By area, not faces, so that a decimated mesh (large
    faces on flat parts) is judged like the dense one; the absolute floor keeps a chair's legs,
    cut off from the seat by occlusion, in a room-sized mesh whose largest part is the floor."""
    if len(mesh.faces) == 0:
        return mesh.copy()
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    area = np.bincount(labels, weights=np.asarray(mesh.area_faces, dtype=np.float64))
    big = (area >= share * area.max()) | (area >= keep_area_m2)
    return _keep_faces(mesh, big[labels])


def barycentric_2d(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric coordinates (N, 3) of 2-D `points` (N, 2) in `triangles` (N, 3, 2), and whether
    each point lies inside its triangle (edges included; never in a degenerate one)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = ((points[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (points[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])) / area
        l2 = ((b[:, 0] - a[:, 0]) * (points[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (points[:, 0] - a[:, 0])) / area
        l0 = 1.0 - l1 - l2
        inside = (area != 0) & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    return np.stack([l0, l1, l2], axis=1), inside


def rasterize_first_hits(vertices: np.ndarray, faces: np.ndarray, K: Intrinsics, pose: np.ndarray,
                          stride: int, max_pairs: int = 2_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Depth and face id of the first hit along camera rays through every `stride`-th pixel.

    A z-buffer over a pixel grid is exact ray casting through those pixel centres: a pixel's ray
    meets a triangle where its screen-space barycentrics are all >= 0, and 1/z interpolates
    linearly in screen space. Faces with a vertex at or behind the camera plane are left out.
    Returns (depth (Hs, Ws), inf where nothing is hit; face id (Hs, Ws), -1 where nothing).
    """
    us = np.arange(stride // 2, K.width, stride, dtype=np.float64)
    vs = np.arange(stride // 2, K.height, stride, dtype=np.float64)
    nu, nv = len(us), len(vs)
    zbuf = np.full(nu * nv, np.inf)
    fbuf = np.full(nu * nv, -1, dtype=np.int64)
    uv, z = project(vertices, K, pose)
    tri_uv, tri_z = uv[faces], z[faces]  # (F, 3, 2), (F, 3)
    front = np.all(tri_z > 1e-9, axis=1) & np.all(np.isfinite(tri_uv), axis=(1, 2))
    i0 = np.ceil((tri_uv[:, :, 0].min(1) - us[0]) / stride)
    i1 = np.floor((tri_uv[:, :, 0].max(1) - us[0]) / stride)
    j0 = np.ceil((tri_uv[:, :, 1].min(1) - vs[0]) / stride)
    j1 = np.floor((tri_uv[:, :, 1].max(1) - vs[0]) / stride)
    with np.errstate(invalid="ignore"):
        i0, j0 = np.clip(i0, 0, None), np.clip(j0, 0, None)
        i1, j1 = np.clip(i1, None, nu - 1), np.clip(j1, None, nv - 1)
        w, h = i1 - i0 + 1, j1 - j0 + 1
        cand = np.nonzero(front & (w > 0) & (h > 0))[0]
    w, h = w[cand].astype(np.int64), h[cand].astype(np.int64)
    i0, j0 = i0[cand].astype(np.int64), j0[cand].astype(np.int64)
    counts = w * h
    bounds = np.cumsum(counts)
    start_face = 0
    while start_face < len(cand):
        base = bounds[start_face - 1] if start_face else 0
        stop_face = max(int(np.searchsorted(bounds, base + max_pairs, side="right")), start_face + 1)
        sl = slice(start_face, stop_face)
        c = counts[sl]
        rep = np.repeat(np.arange(start_face, stop_face), c)
        local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        pi = i0[rep] + local % w[rep]
        pj = j0[rep] + local // w[rep]
        f = cand[rep]
        lam, inside = barycentric_2d(np.stack([us[pi], vs[pj]], axis=1), tri_uv[f])
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = 1.0 / np.sum(lam / tri_z[f], axis=1)
        pix = (pj * nu + pi)[inside]
        depth, f = depth[inside], f[inside]
        order = np.lexsort((depth, pix))
        pix, depth, f = pix[order], depth[order], f[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        pix, depth, f = pix[first], depth[first], f[first]
        closer = depth < zbuf[pix]
        zbuf[pix[closer]], fbuf[pix[closer]] = depth[closer], f[closer]
        start_face = stop_face
    return zbuf.reshape(nv, nu), fbuf.reshape(nv, nu)


def _farthest_neighbour_hit(zbuf: np.ndarray, uv: np.ndarray, stride: int) -> np.ndarray:
    """Largest finite first-hit depth among the 2x2 rays around each pixel position; -inf if none.

    A face on the first surface between four rays lies about within their depths whatever the
    surface's slope, so this is the reference for faces too small to be hit themselves.
    """
    fu, fv = (uv[:, 0] - stride // 2) / stride, (uv[:, 1] - stride // 2) / stride
    best = np.full(len(uv), -np.inf)
    for gi in (np.floor(fu), np.floor(fu) + 1):
        for gj in (np.floor(fv), np.floor(fv) + 1):
            hit = zbuf[np.clip(gj, 0, zbuf.shape[0] - 1).astype(int), np.clip(gi, 0, zbuf.shape[1] - 1).astype(int)]
            best = np.maximum(best, np.where(np.isfinite(hit), hit, -np.inf))
    return best


def remove_unseen_faces(mesh: trimesh.Trimesh, poses: np.ndarray, intrinsics: Intrinsics | Sequence[Intrinsics],
                        stride: int = 2, tolerance: float | None = None,
                        spare: np.ndarray | None = None) -> trimesh.Trimesh:
    """Drop the faces that no training camera sees, as the authors do, by ray casting from every pose.

    Rays go through every `stride`-th pixel of each camera (`poses` are camera-to-world in the
    mesh's coordinates). A face is seen when it is the first hit of one of those rays, or when
    its centre projects into the image no farther than `tolerance` behind the first hits of the
    four rays around it (faces smaller than the ray spacing would otherwise be lost; where none
    of them hits anything, at a silhouette, the face counts as unseen from that pose). Only the mesh
    itself occludes: completed surfaces that lie inside a camera's frustum but behind other
    objects of the scene are kept, which is the point of the method; what goes is the inside
    and the far side that no view could ever show. `tolerance` defaults to 1% of the mesh's
    bounding-box diagonal. Faces where `spare` (F,) is True stay whether seen or not (a confident
    prior vouches for them: `priors/solid_box.py`, `priors/chair.py`).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    Ks = [intrinsics] * len(poses) if isinstance(intrinsics, Intrinsics) else list(intrinsics)
    if len(Ks) != len(poses):
        raise ValueError(f"{len(poses)} poses but {len(Ks)} intrinsics")
    if len(mesh.faces) == 0:
        return mesh.copy()
    vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    tol = 0.01 * float(np.linalg.norm(np.ptp(vertices, axis=0))) if tolerance is None else float(tolerance)
    centres = vertices[faces].mean(axis=1)
    seen = np.zeros(len(faces), dtype=bool)
    for pose, K in zip(poses, Ks):
        zbuf, fbuf = rasterize_first_hits(vertices, faces, K, pose, stride)
        seen[fbuf[fbuf >= 0]] = True
        idx, _, _ = _in_front(centres, ~seen, zbuf, K, pose, stride, tol)
        seen[idx] = True
    if spare is not None:
        seen |= np.asarray(spare, dtype=bool)
    return _keep_faces(mesh, seen)


def _in_front(points: np.ndarray, candidates: np.ndarray, zbuf: np.ndarray, K: Intrinsics, pose: np.ndarray,
              stride: int, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices of the `candidates` (bool per point) that project into the image no farther than
    `tol` behind the first hits around them (`_farthest_neighbour_hit`), with their pixel
    coordinates and depths: the points on the surface the camera sees."""
    uv, z = project(points, K, pose)
    with np.errstate(invalid="ignore"):
        in_view = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < K.width - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] < K.height - 0.5) & candidates
    idx = np.nonzero(in_view)[0]
    front = z[idx] <= _farthest_neighbour_hit(zbuf, uv[idx], stride) + tol
    return idx[front], uv[idx[front]], z[idx[front]]


def observed_vertices(mesh: trimesh.Trimesh, frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                      intrinsics: Intrinsics, band_m: float, stride: int = 1) -> np.ndarray:
    """Which vertices a camera saw (bool per vertex). `frames` gives (camera-to-world pose, the
    object's mask, sensor depth) on the `intrinsics` grid. A vertex is seen when in one of them
    it lies on the mesh's surface that camera sees (the mesh itself the only occluder, as in
    `remove_unseen_faces`, with rays through every `stride`-th pixel), at a pixel of the
    object's mask, and the sensor's depth there is within `band_m` of the vertex or missing.
    Missing depth counts as seen: grazing surfaces, projector shadows and depth edges return
    none, yet the camera saw them and the mask says they are this object's; depth that is there
    and disagrees says the vertex is not what the sensor saw (a bulge, a completed side)."""
    vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    seen = np.zeros(len(vertices), dtype=bool)
    if len(faces) == 0:
        return seen
    tol = 0.01 * float(np.linalg.norm(np.ptp(vertices, axis=0)))
    for pose, mask, depth in frames:
        pose = np.asarray(pose, dtype=np.float64)
        zbuf, _ = rasterize_first_hits(vertices, faces, intrinsics, pose, stride)
        idx, uv, z = _in_front(vertices, ~seen, zbuf, intrinsics, pose, stride, tol)
        pu = np.clip(np.round(uv[:, 0]).astype(int), 0, intrinsics.width - 1)
        pv = np.clip(np.round(uv[:, 1]).astype(int), 0, intrinsics.height - 1)
        d = np.asarray(depth)[pv, pu]
        ok = np.asarray(mask)[pv, pu] & (~(d > 0) | (np.abs(d - z) < band_m))
        seen[idx[ok]] = True
    return seen


def color_vertices(mesh: trimesh.Trimesh, colors: np.ndarray) -> trimesh.Trimesh:
    """Copy of `mesh` with per-vertex RGB(A) colours, given as floats in 0..1 or as uint8."""
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[0] != len(mesh.vertices) or colors.shape[1] not in (3, 4):
        raise ValueError(f"need ({len(mesh.vertices)}, 3|4) colours, got {colors.shape}")
    if colors.dtype != np.uint8:
        colors = np.round(np.clip(np.nan_to_num(colors.astype(np.float64)), 0.0, 1.0) * 255).astype(np.uint8)
    if colors.shape[1] == 3:
        colors = np.concatenate([colors, np.full((len(colors), 1), 255, dtype=np.uint8)], axis=1)
    out = mesh.copy()
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=colors)
    return out


def export_mesh(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write `mesh` atomically as PLY (binary), OBJ or GLB by suffix; vertex colours are kept."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in EXPORT_SUFFIXES:
        raise O2ReconError(f"{path}: unknown mesh format {suffix or '(no suffix)'}; use one of {', '.join(EXPORT_SUFFIXES)}")
    with atomic_path(path) as tmp:
        data = mesh.export(file_type=suffix[1:])
        tmp.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    return path
