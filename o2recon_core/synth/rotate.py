"""A scan's world turned rigidly: the same scene in other coordinates, for rotation tests.

`rotate_scene` copies an export folder (a generated scene or any ScanNet export), turning every
camera pose and every ground-truth mesh (`gt/complete`, `gt/visible`) by one rigid transform;
images are untouched (the cameras turn with the world, so every frame looks the same). A scene
that only differs from its original by this transform must reconstruct to the same object in
the turned coordinates: that is what the rotation test and `benchmarks/rotation.py` check.

`y_up_with_yaw` is the transform of the issue's check: a yaw about the original up (z), then
z-up -> y-up (a phone capture's convention).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import trimesh

from o2recon_core.errors import ConfigError
from o2recon_core.fileio import atomic_path, write_json, write_text
from o2recon_core.scan.export import read_matrix
from o2recon_core.synth.writer import META, _matrix_text

GT_MESH_KINDS = ("complete", "visible")


def y_up_with_yaw(yaw_deg: float) -> np.ndarray:
    """4x4: turn a z-up world by `yaw_deg` about z, then make it y-up (old z -> new y)."""
    a = np.radians(yaw_deg)
    yaw = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    z_to_y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # x->x, y->-z, z->y
    T = np.eye(4)
    T[:3, :3] = z_to_y @ yaw
    return T


def rotate_scene(src: str | Path, dst: str | Path, transform: np.ndarray) -> Path:
    """Copy the export folder `src` to `dst` with poses and gt meshes turned by the rigid 4x4
    `transform` (world -> new world); records it in scene_meta.json as `world_transform`."""
    src, dst = Path(src), Path(dst)
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) \
            or np.linalg.det(T[:3, :3]) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ConfigError("rotate_scene: the transform must be a rigid 4x4 (a rotation and a translation)")
    if not (src / "pose").is_dir():
        raise ConfigError(f"{src}: not a ScanNet export folder (no pose/)")
    if dst.exists():
        raise ConfigError(f"{dst}: already exists; choose a new folder")
    shutil.copytree(src, dst)
    for path in sorted((dst / "pose").glob("*.txt")):
        pose = read_matrix(path)
        if np.all(np.isfinite(pose)):  # a lost-tracking pose (-inf) stays lost
            write_text(path, _matrix_text(T @ pose))
    for kind in GT_MESH_KINDS:
        for path in sorted((dst / "gt" / kind).glob("*.ply")):
            mesh = trimesh.load(path, process=False)
            mesh.apply_transform(T)
            with atomic_path(path) as tmp:
                mesh.export(tmp, file_type="ply")
    meta_path = dst / META
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        previous = np.asarray(meta.get("world_transform", np.eye(4)), dtype=np.float64)
        write_json(meta_path, {**meta, "world_transform": (T @ previous).tolist()})
    return dst
