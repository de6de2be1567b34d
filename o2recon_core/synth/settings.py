"""What a generated scene's size is: ScanNet's resolutions and frame count, or the small test size."""

from __future__ import annotations

from dataclasses import dataclass

from o2recon_core.camera import Intrinsics

COLOR_K = Intrinsics(1170.19, 1170.19, 647.75, 483.75, 1296, 968)
DEPTH_K = Intrinsics(577.870605, 577.870605, 319.5, 239.5, 640, 480)


@dataclass(frozen=True)
class SynthSettings:
    color: Intrinsics
    depth: Intrinsics
    n_frames: int
    n_invalid_poses: int
    gt_face_size: float  # edge length of the faces whose visibility is tested, metres


def settings_for(small: bool) -> SynthSettings:
    """ScanNet resolutions by default; --small: 1/4 colour, 1/4 depth, ~1/3 of the frames."""
    if small:
        return SynthSettings(COLOR_K.scaled(324, 242), DEPTH_K.scaled(160, 120), 26, 2, 0.05)
    return SynthSettings(COLOR_K, DEPTH_K, 80, 4, 0.025)
