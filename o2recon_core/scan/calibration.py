"""Cameras and poses as both readers find them: checks that turn bad calibration into clear errors
and bad poses into skipped frames (with the reason kept for the user).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from o2recon_core.camera import Intrinsics, is_valid_pose
from o2recon_core.errors import ScanError


def intrinsics_from_matrix(K: np.ndarray, size: tuple[int, int], where: str | Path) -> Intrinsics:
    """A 4x4 (ScanNet) or 3x3 intrinsic matrix to `Intrinsics`, refusing skew and bad focal lengths."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape not in ((4, 4), (3, 3)):
        raise ScanError(where, f"intrinsic matrix has shape {K.shape}, expected 4x4 or 3x3")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ScanError(where, "intrinsic matrix has non-finite or non-positive focal lengths")
    if abs(K[0, 1]) > 1e-6 or abs(K[1, 0]) > 1e-6 or abs(K[2, 0]) > 1e-6 or abs(K[2, 1]) > 1e-6:
        raise ScanError(where, "intrinsic matrix has skew or a non-pinhole form, which is unsupported")
    return Intrinsics.from_matrix(K[:3, :3], *size)


def require_identity_extrinsic(E: np.ndarray, where: str | Path, which: str) -> None:
    """ScanNet's colour and depth cameras share the pose; anything else would misregister silently."""
    E = np.asarray(E, dtype=np.float64)
    if E.shape != (4, 4) or not np.allclose(E, np.eye(4), atol=1e-5):
        raise ScanError(where, f"{which} extrinsic is not the identity; colour and depth cameras with "
                               "different poses are unsupported")


def pose_problem(pose: np.ndarray) -> str | None:
    """Why a camera-to-world pose cannot be used, or None if it is fine."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        return f"pose has shape {pose.shape}, expected 4x4"
    if not np.all(np.isfinite(pose)):
        return "pose is not finite (tracking lost: -inf/nan)"
    if not is_valid_pose(pose):
        return "pose is not a rigid transform"
    return None


def sort_poses(poses: dict[int, np.ndarray], skipped: dict[int, str]) -> tuple[list[int], dict[int, np.ndarray]]:
    """Keep frames with usable poses (sorted ids); record the others' reasons in `skipped`."""
    good: dict[int, np.ndarray] = {}
    for fid in sorted(poses):
        problem = pose_problem(poses[fid])
        if problem is None:
            good[fid] = np.asarray(poses[fid], dtype=np.float64)
        else:
            skipped[fid] = problem
    return list(good), good
