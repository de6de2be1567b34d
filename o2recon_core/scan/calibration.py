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


#: How far (a share of the image side) the principal point may lie from the image centre before
#: the image size is taken to disagree with the intrinsics (ScanNet's lie within 1%).
PRINCIPAL_POINT_TOLERANCE = 0.2
#: How far a label image's aspect ratio may differ from the colour image's (labels are drawn on it).
ASPECT_TOLERANCE = 0.05


def size_problem(K: np.ndarray, size: tuple[int, int]) -> str | None:
    """Why images of `size` (width, height) cannot be the ones intrinsic matrix `K` describes, or None.

    The matrix holds no size; but its principal point lies near the image centre, so an image resized
    or cropped without its intrinsics puts it far off centre (or outside the image)."""
    w, h = size
    cx, cy = float(K[0][2]), float(K[1][2])
    if abs(cx + 0.5 - w / 2) > PRINCIPAL_POINT_TOLERANCE * w or abs(cy + 0.5 - h / 2) > PRINCIPAL_POINT_TOLERANCE * h:
        return (f"the intrinsics put the principal point at ({cx:.1f}, {cy:.1f}), far from the centre of a "
                f"{w}x{h} image: images resized or cropped without their intrinsics?")
    return None


def aspect_problem(size: tuple[int, int], color_size: tuple[int, int]) -> str | None:
    """Why label images of `size` cannot be drawn on the colour camera of `color_size`, or None."""
    ratio, expected = size[0] / size[1], color_size[0] / color_size[1]
    if abs(ratio / expected - 1.0) > ASPECT_TOLERANCE:
        return (f"{size[0]}x{size[1]} has another aspect ratio than the {color_size[0]}x{color_size[1]} "
                "colour images they are drawn on")
    return None


def common_size(sizes: dict[int, tuple[int, int]], what: str, where: str | Path,
                skipped: dict[int, str]) -> tuple[int, int]:
    """The size most of the frames' `what` images have; frames of another size go to `skipped`.

    Never the first frame's size blindly: one odd frame must not misregister all the others. When no
    size holds a majority the scan is refused, since which frames are right cannot be told."""
    counts: dict[tuple[int, int], int] = {}
    for size in sizes.values():
        counts[size] = counts.get(size, 0) + 1
    size = max(counts, key=lambda s: (counts[s], s))
    if 2 * counts[size] <= len(sizes):
        listed = ", ".join(f"{w}x{h} in {n} frame(s)" for (w, h), n in sorted(counts.items(), key=lambda i: -i[1]))
        raise ScanError(where, f"the {what} images disagree in size ({listed}): no size holds a majority")
    for fid, other in sizes.items():
        if other != size:
            skipped[fid] = f"{what} image is {other[0]}x{other[1]}, expected {size[0]}x{size[1]} like the scan's other {what} images"
    return size


def skipped_summary(skipped: dict[int, str], examples: int = 3) -> str:
    """The skipped frames counted per reason, most common first, with the first few frame ids of each."""
    by_reason: dict[str, list[int]] = {}
    for fid in sorted(skipped):
        by_reason.setdefault(skipped[fid], []).append(fid)
    parts = []
    for reason, fids in sorted(by_reason.items(), key=lambda item: (-len(item[1]), item[1][0])):
        shown = ", ".join(str(f) for f in fids[:examples]) + (", ..." if len(fids) > examples else "")
        parts.append(f"{len(fids)} {reason} (frame{'s' if len(fids) > 1 else ''} {shown})")
    return f"{len(skipped)} frame(s) skipped: " + "; ".join(parts)


def no_usable_frames(where: str | Path, skipped: dict[int, str]) -> ScanError:
    """The error for a scan none of whose frames can be used, with every reason counted."""
    return ScanError(where, f"no usable frames: {skipped_summary(skipped)}")
