"""Visible-only baseline: TSDF fusion of one object's masked depth (Curless & Levoy 1996).

What the paper's method improves on: fusion reconstructs what the sensor saw and nothing else,
so an occluded object keeps its holes. Each voxel keeps a weighted running average of the
truncated projective distance ``clip((depth(pixel) - z_voxel) / truncation, -1, 1)`` over the
frames where it projects inside the object mask onto valid depth and lies no deeper than one
truncation behind the observed surface. Voxels no frame observed stay unknown and are masked
out of marching cubes, so the mesh never closes off space that was never seen.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates, maximum_filter

from o2recon_core.camera import backproject_depth, project
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.mesh import Grid, color_vertices, marching_cubes_volume
from o2recon_core.views import ObjectViews

#: Truncation in voxels when none is given: wide enough to average sensor noise of a few mm at
#: 1 cm voxels, narrow enough that thin parts (a 2 cm table top) keep a front and a back.
DEFAULT_TRUNCATION_VOXELS = 4.0
MAX_VOXELS = 16_000_000


def fuse_object(views: ObjectViews, voxel_size: float = 0.01, truncation: float | None = None,
                use_updated_masks: bool = False) -> trimesh.Trimesh:
    """Fused surface of the object's depth inside its masks, in world coordinates, with colours.

    `use_updated_masks` fuses the in-painting stage's masks (with whatever depth the views carry
    there) instead of the original visible masks.
    """
    if not voxel_size > 0 or (truncation is not None and not truncation > 0):
        raise ConfigError(f"voxel size ({voxel_size}) and truncation ({truncation}) must be positive")
    trunc = DEFAULT_TRUNCATION_VOXELS * voxel_size if truncation is None else float(truncation)
    masks = views.updated_masks if use_updated_masks else views.visible_masks
    K = views.intrinsics
    clouds = [backproject_depth(d, K, p, m)[0] for d, p, m in zip(views.depths, views.poses, masks)]
    cloud = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if len(cloud) == 0:
        raise O2ReconError(f"object {views.object_id}: no valid depth inside its masks; nothing to fuse")
    margin = trunc + 2 * voxel_size
    lo, hi = cloud.min(axis=0) - margin, cloud.max(axis=0) + margin
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel_size).astype(int) + 1)
    if np.prod(shape) > MAX_VOXELS:
        raise O2ReconError(f"object {views.object_id}: a {shape} grid at {voxel_size} m voxels is too large; "
                           f"use a larger voxel size (its box is {np.round(hi - lo, 2).tolist()} m)")
    grid = Grid(lo, float(voxel_size), shape)  # type: ignore[arg-type]
    band = _narrow_band(grid, cloud, trunc)
    centres = grid.coords(band)

    n = len(band)
    tsdf = np.zeros(n, np.float32)
    weight = np.zeros(n, np.float32)
    color_sum = np.zeros((n, 3), np.float32)
    color_weight = np.zeros(n, np.float32)
    for depth, pose, mask, color in zip(views.depths, views.poses, masks, views.colors):
        uv, z = project(centres, K, pose)
        with np.errstate(invalid="ignore"):
            u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
            inside = (z > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        idx = np.nonzero(inside)[0]
        pu, pv = u[idx].astype(int), v[idx].astype(int)
        d = depth[pv, pu]
        ok = mask[pv, pu] & np.isfinite(d) & (d > 0)
        sdf = np.where(ok, d - z[idx], -np.inf)
        ok &= sdf >= -trunc  # deeper than that behind the surface: occluded, no information
        idx, sdf, pu, pv = idx[ok], sdf[ok], pu[ok], pv[ok]
        obs = np.minimum(1.0, sdf / trunc).astype(np.float32)
        weight[idx] += 1.0
        tsdf[idx] += (obs - tsdf[idx]) / weight[idx]  # running weighted mean, weight 1 per frame
        near = np.abs(sdf) < trunc
        color_sum[idx[near]] += color[pv[near], pu[near]].astype(np.float32) / 255.0
        color_weight[idx[near]] += 1.0

    mesh = marching_cubes_volume(_scatter(grid, band, tsdf), lo, voxel_size, level=0.0,
                                 mask=_scatter(grid, band, weight) > 0)
    return color_vertices(mesh, _vertex_colors(mesh.vertices, grid, _scatter(grid, band, color_sum),
                                               _scatter(grid, band, color_weight)))


def _narrow_band(grid: Grid, cloud: np.ndarray, trunc: float) -> np.ndarray:
    """Flat indices of the voxels within about a truncation of a fused point: only they can hold
    a zero crossing, and skipping the rest makes fusion several times faster."""
    occupied = np.zeros(grid.shape, np.uint8)
    ijk = np.clip(np.round((cloud - grid.origin) / grid.voxel_size).astype(int), 0, np.array(grid.shape) - 1)
    occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 1
    reach = int(np.ceil(trunc / grid.voxel_size)) + 1
    return np.flatnonzero(maximum_filter(occupied, size=2 * reach + 1))


def _scatter(grid: Grid, band: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Band values back on the full grid (zeros elsewhere), shaped (*grid.shape, ...)."""
    full = np.zeros((grid.size,) + values.shape[1:], values.dtype)
    full[band] = values
    return full.reshape(grid.shape + values.shape[1:])


def _vertex_colors(vertices: np.ndarray, grid: Grid, color_sum: np.ndarray, color_weight: np.ndarray) -> np.ndarray:
    """Observed colour at each vertex: trilinear weighted averages, so unseen voxels add nothing."""
    coords = ((np.asarray(vertices) - grid.origin) / grid.voxel_size).T
    w = map_coordinates(color_weight, coords, order=1, mode="nearest")
    rgb = np.stack([map_coordinates(color_sum[..., c], coords, order=1, mode="nearest") for c in range(3)], axis=1)
    return np.where(w[:, None] > 0, rgb / np.maximum(w, 1e-12)[:, None], 0.5)
