"""The one TSDF volume of an object's masked depth (Curless & Levoy 1996), and what reads it.

Three stages use it: the visible-only baseline (`fuse_object`: its zero level set), the
trainer's observed-space SDF targets (`train/observed.py` queries it at the samples) and mesh
extraction, which keeps the fused surface where the object's own depth saw it
(`train/extract.py`). Each voxel keeps a running average of the truncated projective distance
``clip((depth(pixel) - z_voxel) / truncation, -1, 1)`` over the frames where it projects inside
the object mask onto valid depth and lies no deeper than one truncation behind the observed
surface. Voxels no frame observed have weight 0: unknown, never closed off by a spurious wall.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates, maximum_filter

from o2recon_core.camera import backproject_depth, project_to_pixels
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.mesh import Grid, color_vertices, marching_cubes_volume
from o2recon_core.views import ObjectViews

#: Truncation in voxels when none is given: wide enough to average sensor noise of a few mm at
#: 1 cm voxels, narrow enough that thin parts (a 2 cm table top) keep a front and a back.
DEFAULT_TRUNCATION_VOXELS = 4.0
#: Frames that must have seen through a voxel before it counts as empty (one could be a stray pixel).
FREE_MIN_FRAMES = 2
MAX_VOXELS = 16_000_000


@dataclass
class TSDFVolume:
    """A fused object in world coordinates: per voxel of `grid`, the truncated distance in units
    of `truncation` (in [-1, 1]), the number of frames that observed it, and colour sums."""

    grid: Grid
    truncation: float  # metres
    tsdf: np.ndarray  # grid.shape float32
    weight: np.ndarray  # grid.shape float32, 0 = never observed
    color_sum: np.ndarray  # grid.shape + (3,) float32, RGB in [0, 1] summed over near-surface hits
    color_weight: np.ndarray  # grid.shape float32
    #: grid.shape float32: frames whose depth, at any pixel (the object's or not), lies more than
    #: a truncation behind the voxel: the sensor saw through it, so it is empty space
    free: np.ndarray

    def mesh(self) -> trimesh.Trimesh:
        """The fused surface (observed voxels only), with the observed colours."""
        mesh = marching_cubes_volume(self.tsdf, self.grid.origin, self.grid.voxel_size, level=0.0,
                                     mask=self.weight > 0)
        return color_vertices(mesh, self.colors_at(mesh.vertices))

    def sample(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trilinear samples at world points (N, 3) over the observed voxels only: signed distance
        in metres, frame weight, and the (trilinear) share of the 8 neighbouring voxels that were
        observed (1 = fully inside observed space, 0 = none: distance and weight are then 0)."""
        coords = self._voxel_coords(points_world)
        share = map_coordinates(self.observed, coords, order=1, mode="constant", cval=0.0)
        safe = np.maximum(share, 1e-6)
        sdf = map_coordinates(self.tsdf, coords, order=1, mode="constant", cval=0.0) / safe * self.truncation
        weight = map_coordinates(self.weight, coords, order=1, mode="constant", cval=0.0)
        return np.where(share > 0, sdf, 0.0), weight, share

    def free_share(self, points_world: np.ndarray) -> np.ndarray:
        """Trilinear share (0..1) of the neighbouring voxels that `FREE_MIN_FRAMES` frames saw through."""
        return map_coordinates(self.seen_through, self._voxel_coords(points_world), order=1, mode="constant",
                               cval=0.0)

    @cached_property
    def observed(self) -> np.ndarray:
        """grid.shape float32: 1 where a frame observed the voxel. Built once, not per look-up
        (extraction samples the volume in chunks)."""
        return (self.weight > 0).astype(np.float32)

    @cached_property
    def seen_through(self) -> np.ndarray:
        """grid.shape float32: 1 where `FREE_MIN_FRAMES` frames saw through the voxel."""
        return (self.free >= FREE_MIN_FRAMES).astype(np.float32)

    def colors_at(self, points_world: np.ndarray) -> np.ndarray:
        """Observed colour (N, 3) in [0, 1] at world points; 0.5 grey where no frame saw colour.
        Weighted trilinear averages, so unseen voxels add nothing."""
        coords = self._voxel_coords(points_world)
        w = map_coordinates(self.color_weight, coords, order=1, mode="nearest")
        rgb = np.stack([map_coordinates(self.color_sum[..., c], coords, order=1, mode="nearest")
                        for c in range(3)], axis=1)
        return np.where(w[:, None] > 0, rgb / np.maximum(w, 1e-12)[:, None], 0.5)

    def _voxel_coords(self, points_world: np.ndarray) -> np.ndarray:
        return ((np.asarray(points_world, dtype=np.float64) - self.grid.origin) / self.grid.voxel_size).T


def fuse_views(views: ObjectViews, voxel_size: float = 0.01, truncation: float | None = None,
               use_updated_masks: bool = False, free_space_m: float = 0.0, chunk: int = 1 << 19) -> TSDFVolume:
    """Fuse the object's depth inside its masks (visible masks unless `use_updated_masks`: then
    the in-painting stage's masks with whatever depth the views carry there).

    Voxels are updated within a truncation of the fused points; `free_space_m` widens that
    reach, so that the empty space up to that far in front of the observed surface is recorded
    too (truncated at +1): what lets extraction carve a field that bulges into it. `chunk`
    (voxels fused at a time) bounds memory only."""
    if not voxel_size > 0 or (truncation is not None and not truncation > 0) or free_space_m < 0:
        raise ConfigError(f"voxel size ({voxel_size}) and truncation ({truncation}) must be positive, "
                          f"free space ({free_space_m}) not negative")
    trunc = DEFAULT_TRUNCATION_VOXELS * voxel_size if truncation is None else float(truncation)
    masks = views.updated_masks if use_updated_masks else views.visible_masks
    K = views.intrinsics
    clouds = [backproject_depth(d, K, p, m)[0] for d, p, m in zip(views.depths, views.poses, masks)]
    cloud = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if len(cloud) == 0:
        raise O2ReconError(f"object {views.object_id}: no valid depth inside its masks; nothing to fuse")
    reach = trunc + free_space_m
    margin = reach + 2 * voxel_size
    lo, hi = cloud.min(axis=0) - margin, cloud.max(axis=0) + margin
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel_size).astype(int) + 1)
    if np.prod(shape) > MAX_VOXELS:
        raise O2ReconError(f"object {views.object_id}: a {shape} grid at {voxel_size} m voxels is too large; "
                           f"use a larger voxel size (its box is {np.round(hi - lo, 2).tolist()} m)")
    grid = Grid(lo, float(voxel_size), shape)  # type: ignore[arg-type]
    band = _narrow_band(grid, cloud, reach)
    del cloud, clouds
    n = len(band)
    tsdf = np.zeros(n, np.float32)
    weight = np.zeros(n, np.float32)
    color_sum = np.zeros((n, 3), np.float32)
    color_weight = np.zeros(n, np.float32)
    free = np.zeros(n, np.float32)
    # the band in chunks, every frame per chunk: a voxel sees the frames in the same order, so the
    # running means are the same to the bit, and the per-frame projections of a whole sofa's band
    # (millions of voxels, a dozen float64 temporaries each) no longer set the run's peak memory
    for start in range(0, n, chunk):
        part = slice(start, min(start + chunk, n))
        _fuse_chunk(grid.coords(band[part]), views, masks, trunc, tsdf[part], weight[part], color_sum[part],
                    color_weight[part], free[part])
    return TSDFVolume(grid, trunc, _scatter(grid, band, tsdf), _scatter(grid, band, weight),
                      _scatter(grid, band, color_sum), _scatter(grid, band, color_weight), _scatter(grid, band, free))


def _fuse_chunk(centres: np.ndarray, views: ObjectViews, masks: np.ndarray, trunc: float, tsdf: np.ndarray,
                weight: np.ndarray, color_sum: np.ndarray, color_weight: np.ndarray, free: np.ndarray) -> None:
    """Every frame into the voxels at `centres` (world), updating the arrays (views of the band's) in place."""
    K = views.intrinsics
    for depth, pose, mask, color in zip(views.depths, views.poses, masks, views.colors):
        idx, pu, pv, z = project_to_pixels(centres, K, pose)
        d = depth[pv, pu]
        seen = np.isfinite(d) & (d > 0)
        free[idx[seen & (d - z > trunc)]] += 1.0
        ok = mask[pv, pu] & seen
        sdf = np.where(ok, d - z, -np.inf)
        ok &= sdf >= -trunc  # deeper than that behind the surface: occluded, no information
        idx, sdf, pu, pv = idx[ok], sdf[ok], pu[ok], pv[ok]
        obs = np.minimum(1.0, sdf / trunc).astype(np.float32)
        weight[idx] += 1.0
        tsdf[idx] += (obs - tsdf[idx]) / weight[idx]  # running weighted mean, weight 1 per frame
        near = np.abs(sdf) < trunc
        color_sum[idx[near]] += color[pv[near], pu[near]].astype(np.float32) / 255.0
        color_weight[idx[near]] += 1.0


def fuse_object(views: ObjectViews, voxel_size: float = 0.01, truncation: float | None = None,
                use_updated_masks: bool = False) -> trimesh.Trimesh:
    """The visible-only baseline: the fused surface of the object's masked depth, world
    coordinates, with colours. What the paper improves on: an occluded object keeps its holes."""
    return fuse_views(views, voxel_size, truncation, use_updated_masks).mesh()


def _narrow_band(grid: Grid, cloud: np.ndarray, reach: float) -> np.ndarray:
    """Flat indices of the voxels within about `reach` of a fused point: with a reach of one
    truncation only they can hold a zero crossing, and skipping the rest makes fusion several
    times faster."""
    occupied = np.zeros(grid.shape, np.uint8)
    ijk = np.clip(np.round((cloud - grid.origin) / grid.voxel_size).astype(int), 0, np.array(grid.shape) - 1)
    occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 1
    voxels = int(np.ceil(reach / grid.voxel_size)) + 1
    return np.flatnonzero(maximum_filter(occupied, size=2 * voxels + 1))


def _scatter(grid: Grid, band: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Band values back on the full grid (zeros elsewhere), shaped (*grid.shape, ...)."""
    full = np.zeros((grid.size,) + values.shape[1:], values.dtype)
    full[band] = values
    return full.reshape(grid.shape + values.shape[1:])
