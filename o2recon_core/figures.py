"""Meshes and point clouds drawn as pictures with PIL alone: what results.png, the demo's comparison
and run-scene's scene.png share.

No GPU, no OpenGL, no plotting library: meshes are sampled into points (trimesh) and splatted
with a z-buffer (`splat`), Lambert-shaded by the sampled face normals for a headlight at the
camera (`surface_points`); point clouds without normals are shaded by distance (`point_shade`).
`object_camera` is the one fixed viewpoint per object (azimuth -60 deg, elevation 30 deg, looking
at the object's centre, z-up).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import ImageFont

from o2recon_core.camera import Intrinsics, look_at, project

CELL = 220
BG = (255, 255, 255)
#: The picture columns' colours: input points, TSDF, ours, complete ground truth.
COLUMN_COLOURS = {"input": (120, 120, 120), "tsdf": (70, 120, 200), "ours": (230, 130, 40), "gt": (80, 160, 90)}
SAMPLES = 40_000


def label_font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


def object_camera(center: np.ndarray, radius: float, size: int = CELL) -> tuple[Intrinsics, np.ndarray]:
    """The fixed viewpoint: the object's bounding sphere fills ~85% of a size x size image."""
    az, el = np.radians(-60.0), np.radians(30.0)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    distance = 3.0 * radius
    half_angle = np.arcsin(min(radius / distance, 0.99))
    f = 0.85 * (size / 2) / np.tan(half_angle)
    return Intrinsics(f, f, (size - 1) / 2, (size - 1) / 2, size, size), look_at(center + distance * direction, center)


def splat(points: np.ndarray, shade: np.ndarray, colour: tuple[int, int, int] | np.ndarray, K: Intrinsics,
          pose: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """Nearest-point-wins splat of points with per-point shade in [0, 1] and one colour, or one
    per point ((N, 3)); returns (H, W, 3) uint8."""
    image = np.full((K.height, K.width, 3), BG, np.uint8)
    if len(points) == 0:
        return image
    uv, z = project(points, K, pose)
    offsets = [(du, dv) for du in range(-radius_px, radius_px + 1) for dv in range(-radius_px, radius_px + 1)]
    u = np.concatenate([np.rint(uv[:, 0]) + du for du, _ in offsets])
    v = np.concatenate([np.rint(uv[:, 1]) + dv for _, dv in offsets])
    zz, ss = np.tile(z, len(offsets)), np.tile(shade, len(offsets))
    ok = (zz > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    pix = (v[ok] * K.width + u[ok]).astype(np.int64)
    order = np.lexsort((zz[ok], pix))
    first = np.unique(pix[order], return_index=True)[1]
    nearest = order[first]
    flat = image.reshape(-1, 3)
    colours = np.broadcast_to(np.asarray(colour, np.float64).reshape(-1, 3), (len(points), 3))
    source = np.tile(np.arange(len(points)), len(offsets))[ok][nearest]
    rgb = colours[source] * (0.25 + 0.75 * np.clip(ss[ok][nearest], 0, 1))[:, None]
    flat[pix[nearest]] = np.clip(rgb, 0, 255).astype(np.uint8)
    return image


def surface_points(path: Path, pose: np.ndarray, count: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of a mesh with their Lambert shade for a headlight at the camera; a point
    cloud file gives its points, shaded by distance."""
    import trimesh

    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        points = np.asarray(loaded.vertices, np.float64)
        return points, point_shade(points, pose)
    points, faces = trimesh.sample.sample_surface(loaded, count, seed=0)
    to_cam = pose[:3, 3] - points
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    return points, np.abs(np.sum(loaded.face_normals[faces] * to_cam, axis=1))


def point_shade(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Nearer points brighter: the input points have no normals."""
    d = np.linalg.norm(points - pose[:3, 3], axis=1)
    span = max(float(d.max() - d.min()), 1e-6) if len(d) else 1.0
    return 1.0 - (d - (d.min() if len(d) else 0.0)) / span
