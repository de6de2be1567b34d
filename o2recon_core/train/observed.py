"""Observed-space SDF targets: the object's fused depth, queried at the trainer's samples.

Per-ray projective distances (`losses.sdf_band_loss`) only constrain a sample along the one ray
that drew it. The TSDF volume of the object's masked frames (`fusion/tsdf.py`) averages every
frame that saw a voxel, so a sample anywhere near the observed surface (drawn by a ray through
the in-painted region, a grazing ray, a novel view) gets the fused distance as its target: the
surface is pinned where the sensor saw it, to the precision of fusion, whatever the rays.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from o2recon_core.fusion.tsdf import TSDFVolume, fuse_views
from o2recon_core.views import ObjectViews


class ObservedSDF:
    """Trilinear TSDF lookups in the field's normalised frame (``x_world = rotation^T x * scale + center``)."""

    def __init__(self, volume: TSDFVolume, center: np.ndarray, scale: float, device: torch.device | str,
                 rotation: np.ndarray | None = None) -> None:
        g = volume.grid
        # (1, 2, nx, ny, nz): grid_sample reads the last three dims as (D, H, W) = (x, y, z)
        channels = np.stack([volume.tsdf, volume.observed])[None]
        self.volume = torch.as_tensor(channels, dtype=torch.float32, device=device)
        extent = (np.array(g.shape) - 1) * g.voxel_size
        # normalised point -> grid_sample coordinate in [-1, 1] (align_corners=True): q = x M + add
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        self._mul = torch.as_tensor(R * (2.0 * scale / extent), dtype=torch.float32, device=device)
        self._add = torch.as_tensor(2.0 * (np.asarray(center) - g.origin) / extent - 1.0, dtype=torch.float32,
                                    device=device)
        self.truncation = volume.truncation / scale  # normalised units

    @classmethod
    def fuse(cls, views: ObjectViews, voxel_size: float, device: torch.device | str) -> "ObservedSDF":
        """Fuse the visible masks' depth (never the in-painted masks: that depth is not the object's)."""
        return cls(fuse_views(views, voxel_size), views.center, views.scale, device, views.rotation)

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Target SDF (P,) in normalised units at normalised points `x` (P, 3), and where it holds:
        inside observed space (all 8 neighbours observed) and inside the truncation band."""
        q = x.detach() @ self._mul + self._add
        grid = q[:, [2, 1, 0]].reshape(1, -1, 1, 1, 3)  # grid_sample wants (W, H, D) = (z, y, x)
        s = F.grid_sample(self.volume, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        tsdf, observed = s.reshape(2, -1)
        valid = (observed > 0.999) & (tsdf.abs() < 0.999)
        return tsdf * self.truncation, valid

