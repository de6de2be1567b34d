"""The `Scene` type every reader returns: frames, cameras, instance and label images.

Readers (`export.py` for ScanNet export folders, `sens.py` for raw .sens files plus label zips)
implement `FrameSource`; `Scene` adds what is common: pose validation, registration of colour
and labels onto the depth camera, label names. Frames are read lazily, one at a time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from o2recon_core.camera import Intrinsics, resample_to_camera


class FrameSource(Protocol):
    """Raw per-frame reads; each raises `ScanError` naming the file when it cannot."""

    def read_color(self, frame_id: int) -> np.ndarray:  # (Hc, Wc, 3) uint8 RGB
        ...

    def read_depth(self, frame_id: int) -> np.ndarray:  # (Hd, Wd) uint16, millimetres
        ...

    def read_instance(self, frame_id: int) -> np.ndarray:  # (Hl, Wl) integer instance ids, 0 = none
        ...

    def read_label(self, frame_id: int) -> np.ndarray:  # (Hl, Wl) integer label ids
        ...


@dataclass
class RGBDFrame:
    """One frame registered on the depth camera's pixel grid."""

    frame_id: int
    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    instance: np.ndarray  # (H, W) int32
    label: np.ndarray  # (H, W) int32
    intrinsics: Intrinsics
    pose: np.ndarray  # (4, 4) camera-to-world


@dataclass
class Scene:
    """A ScanNet-style RGB-D scan with instance and label images.

    `frame_ids` lists only frames that can be used (valid pose); `skipped` says why each other
    frame was left out, so a user can see what happened to their data.
    """

    name: str
    path: Path
    source: FrameSource
    color_intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    label_size: tuple[int, int]  # (width, height) of instance/label images
    frame_ids: list[int]
    poses: dict[int, np.ndarray]
    label_names: dict[int, str] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)
    depth_scale: float = 1000.0  # raw depth units per metre

    @property
    def label_intrinsics(self) -> Intrinsics:
        """Label images are drawn on the colour camera, at their own resolution."""
        return self.color_intrinsics.scaled(*self.label_size)

    @property
    def gt_dir(self) -> Path | None:
        """Ground truth beside a generated scene (`gt/`), None for real scans."""
        gt = self.path / "gt" if self.path.is_dir() else self.path.parent / "gt"
        return gt if gt.is_dir() else None

    def label_name(self, label_id: int) -> str:
        return self.label_names.get(int(label_id), f"label {int(label_id)}")

    def color(self, frame_id: int) -> np.ndarray:
        return self.source.read_color(frame_id)

    def depth(self, frame_id: int) -> np.ndarray:
        """Depth in metres on the depth grid, 0 where the sensor saw nothing."""
        return self.source.read_depth(frame_id).astype(np.float32) / np.float32(self.depth_scale)

    def instance(self, frame_id: int) -> np.ndarray:
        return self.source.read_instance(frame_id).astype(np.int32)

    def label(self, frame_id: int) -> np.ndarray:
        return self.source.read_label(frame_id).astype(np.int32)

    def to_depth_grid(self, label_image: np.ndarray) -> np.ndarray:
        """An image at instance/label resolution (ids, masks) moved onto the depth grid, values kept."""
        return resample_to_camera(label_image, self.label_intrinsics, self.depth_intrinsics, nearest=True)

    def rgbd(self, frame_id: int) -> RGBDFrame:
        """Colour, instance and label images registered onto the depth camera's grid."""
        K = self.depth_intrinsics
        color = resample_to_camera(self.color(frame_id), self.color_intrinsics, K)
        instance = self.to_depth_grid(self.instance(frame_id))
        label = self.to_depth_grid(self.label(frame_id))
        return RGBDFrame(frame_id, color, self.depth(frame_id), instance, label, K, self.poses[frame_id])
