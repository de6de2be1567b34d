"""Ray batches from `ObjectViews`: one image per iteration, half the rays inside the updated mask.

Rays (and prior normals) are returned in normalised object coordinates (the renderer's frame,
rotated into the canonical object frame). Depth stays z-depth,
divided by the normalisation scale; `z_scale` (camera.ray_z_scale) converts rendered distance
along a ray into the same z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from o2recon_core.camera import camera_rays, ray_z_scale
from o2recon_core.priors.planes import HiddenTargets
from o2recon_core.train.config import RayConfig
from o2recon_core.views import ObjectViews


@dataclass
class RayBatch:
    image_index: int
    origins: torch.Tensor  # (R, 3) normalised
    dirs: torch.Tensor  # (R, 3) unit
    z_scale: torch.Tensor  # (R,) z-depth per unit of ray distance
    color: torch.Tensor  # (R, 3) in [0, 1]
    updated: torch.Tensor  # (R,) bool: inside the updated (in-painted) mask
    visible: torch.Tensor  # (R,) bool: inside the original visible mask
    depth: torch.Tensor  # (R,) normalised z-depth, 0 = invalid
    depth_valid: torch.Tensor  # (R,) bool: visible and depth observed
    normal: torch.Tensor  # (R, 3) prior normal, in the normalised frame
    normal_valid: torch.Tensor  # (R,) bool
    # the planes prior's targets in hidden pixels (priors/planes.py): normalised z-depth, normal
    # in the normalised frame, weight (0 = no target)
    plane_depth: torch.Tensor | None = None  # (R,)
    plane_normal: torch.Tensor | None = None  # (R, 3)
    plane_weight: torch.Tensor | None = None  # (R,)

    @property
    def guide_t(self) -> torch.Tensor:
        """Observed surface distance along each ray (normalised), meaningful where depth_valid."""
        return self.depth / self.z_scale.clamp_min(1e-6)


class RaySampler:
    def __init__(self, views: ObjectViews, config: RayConfig, normals: np.ndarray | None = None,
                 normal_valid: np.ndarray | None = None, hidden: HiddenTargets | None = None) -> None:
        self.views = views
        self.hidden = hidden
        self.config = config
        n, h, w = views.depths.shape
        self.normals = normals if normals is not None else np.zeros((n, h, w, 3), np.float32)
        self.normal_valid = normal_valid if normal_valid is not None else np.zeros((n, h, w), bool)
        self._mask_pixels = [np.flatnonzero(m) for m in views.updated_masks]

    def sample(self, rng: np.random.Generator, device: torch.device | str = "cpu") -> RayBatch:
        """A batch from one random image; all randomness comes from `rng` (checkpointed)."""
        n, h, w = self.views.depths.shape
        i = int(rng.integers(n))
        R = self.config.rays_per_iter
        inside = self._mask_pixels[i]
        n_in = int(round(R * self.config.mask_fraction)) if inside.size else 0
        flat = np.concatenate([inside[rng.integers(inside.size, size=n_in)] if n_in else np.zeros(0, np.int64),
                               rng.integers(h * w, size=R - n_in)])
        return self.batch(i, flat, device)

    def batch(self, i: int, flat: np.ndarray, device: torch.device | str = "cpu") -> RayBatch:
        """The rays through pixels `flat` (indices into the H*W grid) of image `i`."""
        v = self.views
        h, w = v.depths.shape[1:]
        vv, uu = np.divmod(flat, w)
        pose = v.poses[i]
        origins, dirs = camera_rays(v.intrinsics, pose, uu, vv)
        depth = v.depths[i].reshape(-1)[flat].astype(np.float64) / v.scale
        depth = np.where(np.isfinite(depth), depth, 0.0)
        visible = v.visible_masks[i].reshape(-1)[flat]
        arrays = {
            "origins": v.to_normalized(origins), "dirs": v.directions_to_normalized(dirs),
            "z_scale": ray_z_scale(dirs, pose),  # both in world: rotation leaves it unchanged
            "color": v.colors[i].reshape(-1, 3)[flat] / 255.0, "depth": depth,
            "normal": v.directions_to_normalized(self.normals[i].reshape(-1, 3)[flat]),
        }
        if self.hidden is not None:
            plane_depth, plane_normal, arrays["plane_weight"] = self.hidden.lookup(i, flat)
            arrays["plane_depth"] = plane_depth / v.scale
            arrays["plane_normal"] = v.directions_to_normalized(plane_normal)
        t = {k: torch.as_tensor(np.asarray(a, dtype=np.float32), device=device) for k, a in arrays.items()}
        b = lambda a: torch.as_tensor(np.asarray(a, dtype=bool), device=device)  # noqa: E731
        return RayBatch(i, t["origins"], t["dirs"], t["z_scale"], t["color"],
                        b(v.updated_masks[i].reshape(-1)[flat]), b(visible), t["depth"],
                        b(visible & (depth > 0)), t["normal"],
                        b(self.normal_valid[i].reshape(-1)[flat]),
                        t.get("plane_depth"), t.get("plane_normal"), t.get("plane_weight"))
