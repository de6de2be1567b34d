"""Ground truth beside a generated scene (real ScanNet scans have none).

    gt/complete/<id>.ply      the object's full surface, world coordinates, metres
    gt/visible/<id>.ply       the part of it the scan's cameras saw
    gt/amodal/<id>/<frame>.png  uint8 0/255 at the instance-image resolution: the object's whole
                                silhouette as if nothing hid it (no file: not in view)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2recon_core.scan.images import decode_index_image, read_bytes
from o2recon_core.scan.scene import Scene


def _mesh_path(scene: Scene, kind: str, object_id: int) -> Path | None:
    gt = scene.gt_dir
    path = gt / kind / f"{int(object_id)}.ply" if gt is not None else None
    return path if path is not None and path.is_file() else None


def complete_mesh_path(scene: Scene, object_id: int) -> Path | None:
    return _mesh_path(scene, "complete", object_id)


def visible_mesh_path(scene: Scene, object_id: int) -> Path | None:
    return _mesh_path(scene, "visible", object_id)


def amodal_dir(scene: Scene, object_id: int) -> Path | None:
    """The object's amodal-mask folder, None when the scene has no amodal ground truth for it."""
    gt = scene.gt_dir
    folder = gt / "amodal" / str(int(object_id)) if gt is not None else None
    return folder if folder is not None and folder.is_dir() else None


def amodal_object_ids(scene: Scene) -> list[int]:
    """Objects with an amodal-mask folder (empty without ground truth)."""
    gt = scene.gt_dir
    root = gt / "amodal" if gt is not None else None
    if root is None or not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())


def amodal_mask(scene: Scene, object_id: int, frame_id: int, folder: Path | None = None) -> np.ndarray:
    """One frame's amodal silhouette on the depth grid (all False when no file: not in view)."""
    folder = folder or amodal_dir(scene, object_id)
    K = scene.depth_intrinsics
    path = folder / f"{int(frame_id)}.png" if folder is not None else None
    if path is None or not path.is_file():
        return np.zeros((K.height, K.width), dtype=bool)
    mask = decode_index_image(read_bytes(path), scene.label_size, path, "amodal mask") > 0
    return scene.to_depth_grid(mask.astype(np.uint8)) > 0


def amodal_masks(scene: Scene, object_id: int, frame_ids: list[int]) -> np.ndarray | None:
    """(N, H, W) bool amodal silhouettes on the depth grid, or None without ground truth."""
    folder = amodal_dir(scene, object_id)
    if folder is None:
        return None
    K = scene.depth_intrinsics
    out = np.zeros((len(frame_ids), K.height, K.width), dtype=bool)
    for i, fid in enumerate(frame_ids):
        out[i] = amodal_mask(scene, object_id, fid, folder)
    return out

