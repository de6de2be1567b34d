"""Tiny ScanNet-layout scenes for the reader and object tests: spheres seen from a ring of cameras.

Depth, instance ids and amodal silhouettes are ray-cast exactly, so tests can check registration
and normalisation against known geometry. Colour, depth and label images have different sizes
and intrinsics, as in ScanNet.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from o2recon_core.camera import Intrinsics, camera_rays, look_at, pixel_grid, ray_z_scale

DEPTH_K = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
COLOR_K = Intrinsics(105.0, 104.0, 64.0, 47.0, 128, 96)


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    instance: int
    label: int
    rgb: tuple[int, int, int]


#: Object 1 (a "chair", ScanNet label 2) at the origin; object 2 (a "table") in front of it for
#: part of the ring, so it hides object 1 in some frames.
SPHERES = (Sphere((0.0, 0.0, 0.0), 0.3, 1, 2, (200, 40, 40)),
           Sphere((0.9, 0.0, 0.0), 0.15, 2, 7, (40, 200, 40)))


def ring_poses(n: int, radius: float = 1.6, height: float = 0.3) -> list[np.ndarray]:
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return [look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), np.zeros(3)) for a in angles]


def render(K: Intrinsics, pose: np.ndarray, spheres=SPHERES) -> tuple[np.ndarray, np.ndarray]:
    """z-depth (0 = background) and instance ids on K's grid."""
    u, v = pixel_grid(K.width, K.height)
    origins, dirs = camera_rays(K, pose, u.ravel(), v.ravel())
    best_t = np.full(len(dirs), np.inf)
    ids = np.zeros(len(dirs), np.int32)
    for s in spheres:
        oc = origins - np.asarray(s.center)
        b = np.sum(oc * dirs, axis=1)
        disc = b * b - (np.sum(oc * oc, axis=1) - s.radius ** 2)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc > 0) & (t > 0) & (t < best_t)
        best_t[hit], ids[hit] = t[hit], s.instance
    z = np.where(np.isfinite(best_t), best_t * ray_z_scale(dirs, pose), 0.0)
    return z.reshape(K.height, K.width), ids.reshape(K.height, K.width)


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{x:.8g}" for x in row) for row in M) + "\n")


def k4(K: Intrinsics) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = K.matrix
    return M


def frame_images(pose: np.ndarray, label_size: tuple[int, int], spheres=SPHERES):
    """Colour (RGB uint8), depth (uint16 mm), instance and label images for one pose."""
    z_d, _ = render(DEPTH_K, pose, spheres)
    _, ids_c = render(COLOR_K, pose, spheres)
    color = np.full((COLOR_K.height, COLOR_K.width, 3), 90, np.uint8)
    for s in spheres:
        color[ids_c == s.instance] = s.rgb
    _, inst = render(COLOR_K.scaled(*label_size), pose, spheres)
    label = np.zeros_like(inst)
    for s in spheres:
        label[inst == s.instance] = s.label
    return color, np.round(z_d * 1000).astype(np.uint16), inst.astype(np.uint8), label.astype(np.uint16)


def write_export_scene(root: Path, n_frames: int = 24, label_size: tuple[int, int] | None = None,
                       with_gt: bool = False, tsv: bool = False, spheres=SPHERES) -> Path:
    """Write a scene in ScanNet's export layout; returns its folder."""
    label_size = label_size or (COLOR_K.width, COLOR_K.height)
    for sub in ("color", "depth", "pose", "instance-filt", "label-filt"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    write_matrix(root / "intrinsic" / "intrinsic_color.txt", k4(COLOR_K))
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", k4(DEPTH_K))
    for i, pose in enumerate(ring_poses(n_frames)):
        color, depth, inst, label = frame_images(pose, label_size, spheres)
        Image.fromarray(color).save(root / "color" / f"{i}.jpg", quality=95)
        Image.fromarray(depth).save(root / "depth" / f"{i}.png")
        Image.fromarray(inst).save(root / "instance-filt" / f"{i}.png")
        Image.fromarray(label).save(root / "label-filt" / f"{i}.png")
        write_matrix(root / "pose" / f"{i}.txt", pose)
        if with_gt:
            for s in spheres:
                _, alone = render(COLOR_K.scaled(*label_size), pose, [s])
                if alone.any():
                    out = root / "gt" / "amodal" / str(s.instance) / f"{i}.png"
                    out.parent.mkdir(parents=True, exist_ok=True)
                    Image.fromarray((alone > 0).astype(np.uint8) * 255).save(out)
    if tsv:
        (root / "scannetv2-labels.combined.tsv").write_text(
            "id\traw_category\tcategory\tcount\tnyu40id\tnyu40class\n"
            "2\toffice chair\tchair\t10\t5\tchair\n7\tcoffee table\ttable\t5\t7\ttable\n")
    return root
