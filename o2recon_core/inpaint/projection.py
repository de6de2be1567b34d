"""Mask projection from the sketched frames into every other frame, with depth tests.

Each sketched frame's (sketch OR visible) pixels are back-projected with the in-painted depth
and splatted into the other frames (all camera maths through `camera.py`). Unlike the release:
- points behind a target camera (z <= 0) are dropped;
- free-space check: the target's own sensor depth d says its ray is empty up to d, so a point
  that lands at z < d - tol sits in observed free space and cannot be part of the object; it is
  dropped. Points behind the observed surface (z > d) are hidden in that frame, which is exactly
  what in-painting must recover: they stay. tol = margin + 3 sigma of a Kinect-like sensor;
- surface check: a point at |z - d| <= tol on a pixel that is not the object lies on a surface
  the target sees (floor, table): had the object been there, the target would have seen it;
- each point covers the footprint its source pixel has in the target (the pixel centres within
  it, up to `max_splat` px wide), so a closer target camera gets no holes and a farther one no
  inflated masks;
- after the release's clean-up (majority, dilate, subtract visible, dilate), the dilated pixels
  inherit the nearest projected depth and pass the free-space check again, so dilation cannot
  spill onto background that the target camera sees behind the object.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.inpaint.morphology import dilate, fill_small_holes, majority, min_filter
from o2recon_core.scan.seen_through import saw_through, sensor_tolerance

NO_DEPTH = np.float32(1e6)  # 'nothing projected here' in a z-buffer


def contradicted(z: np.ndarray, sensor_depth: np.ndarray, margin: float,
                 other_surface: np.ndarray | None = None) -> np.ndarray:
    """True where a camera's measured depth d rules out an object point at depth z.

    Free space: z < d - tol, the camera saw through it. Surface check (`other_surface` given: per
    pixel, True where the measured surface is not the object): |z - d| <= tol there means the
    point lies on another surface (a floor, a table) that the camera sees; were the object there,
    the camera would see the object. Points behind the measured surface are never contradicted.
    """
    d = np.asarray(sensor_depth, dtype=np.float64)
    bad = saw_through(z, d, margin)
    if other_surface is not None:
        z = np.asarray(z, dtype=np.float64)
        bad |= (d > 0) & np.asarray(other_surface, bool) & (np.abs(z - d) <= sensor_tolerance(d, margin))
    return bad


@dataclass
class Splat:
    hit: np.ndarray  # (H, W) bool: pixels some kept point covers
    zbuf: np.ndarray  # (H, W) float32: nearest kept depth, NO_DEPTH elsewhere
    behind: int  # points dropped for z <= 0
    outside: int  # points that land outside the image
    rejected: int  # footprint pixels the target's depth contradicts (free space, other surface)


def splat_points(points: np.ndarray, pixel_size_m: np.ndarray, K: Intrinsics, pose: np.ndarray,
                 sensor_depth: np.ndarray | None, margin: float = 0.05, max_splat: int = 7,
                 other_surface: np.ndarray | None = None, surface_points: np.ndarray | None = None) -> Splat:
    """Splat world points into a camera; `pixel_size_m` is each point's source-pixel size in metres.

    `sensor_depth=None` disables the depth tests (the release's behaviour, for comparison);
    `other_surface` (the target's not-object pixels) adds the surface check (`contradicted`) for
    the points flagged in `surface_points` (None: all points).
    """
    H, W = K.height, K.width
    hit = np.zeros(H * W, bool)
    zbuf = np.full(H * W, NO_DEPTH, np.float32)
    uv, z = camera.project(points, K, pose)
    front = np.isfinite(z) & (z > 1e-6)
    behind = int(np.count_nonzero(~front))
    uv, z, size_m = uv[front], z[front], np.asarray(pixel_size_m, dtype=np.float64)[front]
    check = np.ones(len(points), bool) if surface_points is None else np.asarray(surface_points, bool)
    check = check[front]
    # the source pixel covers [u - s/2, u + s/2] in the target; splat onto the pixel centres inside
    half = np.clip(size_m * K.fx / z, 1.0, max(1, max_splat)) / 2.0
    lo_u, lo_v = np.ceil(uv[:, 0] - half - 1e-9), np.ceil(uv[:, 1] - half - 1e-9)
    n_u = np.maximum(np.floor(uv[:, 0] + half) - lo_u + 1, 1).astype(np.int64)
    n_v = np.maximum(np.floor(uv[:, 1] + half) - lo_v + 1, 1).astype(np.int64)
    lo_u, lo_v = lo_u.astype(np.int64), lo_v.astype(np.int64)
    inside = (lo_u + n_u > 0) & (lo_u < W) & (lo_v + n_v > 0) & (lo_v < H)
    outside = int(np.count_nonzero(~inside))
    lo_u, lo_v, n_u, n_v, z = lo_u[inside], lo_v[inside], n_u[inside], n_v[inside], z[inside].astype(np.float32)
    check = check[inside]
    dropped = 0
    for dy in range(int(n_v.max(initial=0))):
        for dx in range(int(n_u.max(initial=0))):
            sel = (dx < n_u) & (dy < n_v)
            u, v, zz, cc = lo_u[sel] + dx, lo_v[sel] + dy, z[sel], check[sel]
            ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            u, v, zz, cc = u[ok], v[ok], zz[ok], cc[ok]
            if sensor_depth is not None:
                bad = contradicted(zz, sensor_depth[v, u], margin,
                                   None if other_surface is None else other_surface[v, u] & cc)
                dropped += int(np.count_nonzero(bad))
                u, v, zz = u[~bad], v[~bad], zz[~bad]
            idx = v * W + u
            hit[idx] = True
            np.minimum.at(zbuf, idx, zz)
    return Splat(hit.reshape(H, W), zbuf.reshape(H, W), behind, outside, dropped)


def source_points(depth: np.ndarray, region: np.ndarray, K: Intrinsics, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of `region`'s pixels with depth, and each pixel's size on the surface (m)."""
    points, pix = camera.backproject_depth(depth, K, pose, mask=region)
    z = depth[pix[:, 0], pix[:, 1]].astype(np.float64)
    return points, z / K.fx


def unsupported_by(depth: np.ndarray, region: np.ndarray, K: Intrinsics, pose: np.ndarray,
                   supports: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Pixels of `region` (with `depth`) that another sketched frame says are not the object.

    Each support is (mask, pose) of another sketched frame: its sketch OR visible mask, dilated
    by the tolerance. Every point of the object projects inside the object's whole silhouette in
    that frame, which the sketch and the visible mask cover together, self-occluded points
    included; a point that lands in that frame's image outside it is the sketch's spill. Points
    behind that camera or outside its image are not judged.
    """
    points, pix = camera.backproject_depth(depth, K, pose, mask=region)
    bad = np.zeros(len(points), bool)
    for support, other_pose in supports:
        uv, z = camera.project(points, K, other_pose)
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        judged = np.isfinite(z) & (z > 1e-6) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        ju, jv = u[judged].astype(np.int64), v[judged].astype(np.int64)
        bad[np.flatnonzero(judged)[~support[jv, ju]]] = True
    out = np.zeros(region.shape, bool)
    out[pix[bad, 0], pix[bad, 1]] = True
    return out


def clean_projected(hit: np.ndarray, zbuf: np.ndarray, visible: np.ndarray, sensor_depth: np.ndarray | None,
                    min_count: int, clean_sizes: tuple[int, ...], context_sizes: tuple[int, ...],
                    margin: float = 0.05, max_hole: int = 0, surface_check: bool = False) -> np.ndarray:
    """The release's clean-up (majority, dilate, minus visible, dilate) plus the depth trim.

    With `sensor_depth` given, every pixel the clean-up added takes the nearest projected depth
    (a min-filter over the same windows) and leaves the mask if the target's depth contradicts it
    (free space; with `surface_check` also another surface at that depth); None skips the trim.
    Last, holes of at most `max_hole` px that the mask and the visible mask enclose together are
    filled (noisy depth drops single pixels in the trim).
    """
    mask = majority(hit, min_count)
    mask = dilate(mask, clean_sizes)
    mask &= ~visible
    mask = dilate(mask, context_sizes)
    if sensor_depth is not None:
        zprop = min_filter(zbuf, (3,) + tuple(clean_sizes) + tuple(context_sizes))
        mask &= ~((zprop < NO_DEPTH) & contradicted(zprop, sensor_depth, margin,
                                                    ~visible if surface_check else None))
    if mask.any():
        mask |= fill_small_holes(mask | visible, max_hole) & ~visible
    return mask


def smooth_projected_depth(zbuf: np.ndarray, region: np.ndarray, sigma_px: float = 1.5) -> np.ndarray:
    """A smooth depth map (0 = none) over `region` from a splat z-buffer.

    Splats are squares of one depth each, so the raw z-buffer is a staircase whose finite
    differences would give staircase normals; a normalised Gaussian (pixels with no splat carry
    no weight) turns it into a surface. Pixels of `region` farther than ~2 sigma from every
    splat stay 0.
    """
    known = zbuf < NO_DEPTH
    out = np.zeros(zbuf.shape, np.float32)
    if not known.any() or not region.any():
        return out
    k = 2 * int(np.ceil(2 * sigma_px)) + 1
    num = cv2.GaussianBlur(np.where(known, zbuf, 0).astype(np.float32), (k, k), sigma_px)
    den = cv2.GaussianBlur(known.astype(np.float32), (k, k), sigma_px)
    ok = region & (den > 0.05)
    out[ok] = num[ok] / den[ok]
    return out
