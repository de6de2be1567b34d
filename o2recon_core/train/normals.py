"""Normal priors: per-pixel surface normals that supervise the field's SDF gradient.

Two sources behind one small protocol:
- `DepthNormalPrior` (the default, no weights): normals from the sensor depth, and in the
  regions the in-painting added from the stage's depth estimate there (`inpainted_depths`, kept
  by the stage only with its level-range fill, whose hidden fronts are vertical).
- `TorchScriptNormalPrior`: a learned monocular estimator loaded from a local TorchScript file.
  It sees the (in-painted) colour images, so it is the only source of normals for pixels without
  valid depth, e.g. the regions the in-painting filled in.

All normals are unit vectors in WORLD coordinates (rotations only, so they are also the normals
of the normalised object frame), oriented towards the camera that saw them.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from o2recon_core.camera import Intrinsics, pixel_grid, unproject
from o2recon_core.errors import ModelError
from o2recon_core.views import ObjectViews


@runtime_checkable
class NormalPrior(Protocol):
    """Anything that turns an object's views into world-space normal maps and their validity."""

    name: str

    def normals(self, views: ObjectViews) -> tuple[np.ndarray, np.ndarray]:
        """(N, H, W, 3) float32 unit world normals and (N, H, W) bool valid."""
        ...


def _to_world(normals_cam: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """Rotate (H, W, 3) camera-space normals into the world."""
    return (normals_cam @ cam_to_world[:3, :3].T).astype(np.float32)


@lru_cache(maxsize=4)
def _unit_depth_points(K: Intrinsics) -> np.ndarray:
    """Camera-space points (H, W, 3) at z = 1 for every pixel: rays, and points once scaled by depth."""
    u, v = pixel_grid(K.width, K.height)
    points = unproject(u, v, np.ones_like(u), K, np.eye(4)).reshape(K.height, K.width, 3).astype(np.float32)
    points.setflags(write=False)
    return points


def _face_camera(normals_cam: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Flip camera-space normals that point away from the camera (n . ray > 0)."""
    facing = np.sum(normals_cam * _unit_depth_points(K), axis=-1, keepdims=True)
    return np.where(facing > 0, -normals_cam, normals_cam)


class DepthNormalPrior:
    """Normals from depth: light smoothing, back-projection, cross product of central differences.

    Smoothing is a normalised Gaussian convolution (invalid pixels carry no weight) against
    sensor noise. A pixel is invalid where its depth is 0, where any 4-neighbour's depth jumps by
    more than `max_relative_jump` (an occlusion edge, not a surface), or within reach of such
    pixels through the smoothing kernel and the difference stencil, and on the image border.
    """

    name = "depth"

    def __init__(self, smooth_sigma: float = 1.0, max_relative_jump: float = 0.05) -> None:
        self.smooth_sigma = float(smooth_sigma)
        self.max_relative_jump = float(max_relative_jump)

    def normals_from_depth(self, depth: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Camera-space (OpenCV axes) unit normals (H, W, 3) and validity (H, W) for one depth map."""
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != (K.height, K.width):
            raise ValueError(f"depth of shape {depth.shape} does not match intrinsics {K.width}x{K.height}")
        valid = np.isfinite(depth) & (depth > 0)
        d = np.where(valid, depth, 0.0).astype(np.float32)
        bad = ~valid
        for axis in (0, 1):  # relative jumps to the next pixel, marked on both sides
            a, b = (d[1:], d[:-1]) if axis == 0 else (d[:, 1:], d[:, :-1])
            jump = np.abs(a - b) > self.max_relative_jump * np.maximum(np.minimum(a, b), 1e-6)
            if axis == 0:
                bad[1:] |= jump
                bad[:-1] |= jump
            else:
                bad[:, 1:] |= jump
                bad[:, :-1] |= jump
        reach = 1
        if self.smooth_sigma > 0:
            k = int(np.ceil(2 * self.smooth_sigma))
            reach += k
            w = valid.astype(np.float32)
            num = cv2.GaussianBlur(d, (2 * k + 1, 2 * k + 1), self.smooth_sigma, borderType=cv2.BORDER_REPLICATE)
            den = cv2.GaussianBlur(w, (2 * k + 1, 2 * k + 1), self.smooth_sigma, borderType=cv2.BORDER_REPLICATE)
            d = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
        bad = cv2.dilate(bad.astype(np.uint8), np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) > 0
        bad[:reach], bad[-reach:], bad[:, :reach], bad[:, -reach:] = True, True, True, True

        points = _unit_depth_points(K) * d[..., None]
        du = np.zeros_like(points)
        dv = np.zeros_like(points)
        du[:, 1:-1] = points[:, 2:] - points[:, :-2]
        dv[1:-1] = points[2:] - points[:-2]
        n = np.cross(du, dv)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        ok = ~bad & (norm[..., 0] > 1e-12)
        n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)
        return _face_camera(n, K).astype(np.float32), ok

    def normals(self, views: ObjectViews) -> tuple[np.ndarray, np.ndarray]:
        """World normals of the object's own pixels: the sensor depth inside the visible masks, the
        in-painting's depth estimate (`inpainted_depths`) where it added pixels. Elsewhere the
        sensor sees the occluder or the background, whose normals are not the object's."""
        depths = views.depths
        mine = views.visible_masks
        if views.inpainted_depths is not None:
            estimated = views.inpainted_depths > 0
            depths = np.where(estimated, views.inpainted_depths, depths)
            mine = mine | estimated
        out = np.zeros((*views.depths.shape, 3), np.float32)
        valid = np.zeros(views.depths.shape, bool)
        for i, (depth, pose) in enumerate(zip(depths, views.poses)):
            n_cam, valid[i] = self.normals_from_depth(depth, views.intrinsics)
            out[i] = _to_world(n_cam, pose)
        return out, valid & mine


class TorchScriptNormalPrior:
    """A learned monocular normal estimator from a local TorchScript file (no download).

    The module maps images (B, 3, H, W), float RGB in [0, 1], to camera-space normals
    (B, 3, H, W) in OpenCV axes (x right, y down, z forward). Outputs are normalised, flipped to
    face the camera and rotated into the world with the views' poses. Because it reads colour,
    it also gives normals where there is no depth (in-painted regions): valid wherever its
    output is finite and non-zero. `input_size` (height, width) resizes the images for models
    trained at a fixed resolution; the normals are resized back to the views' grid.
    """

    name = "torchscript"

    def __init__(self, path: str | Path, device: str | torch.device = "cpu",
                 input_size: tuple[int, int] | None = None, batch_size: int = 4) -> None:
        self.path = Path(path)
        self.device = torch.device(device)
        self.input_size = input_size
        self.batch_size = int(batch_size)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: normal estimator file not found (expected a TorchScript .pt file)")
        try:
            self.module = torch.jit.load(str(self.path), map_location=self.device).eval()
        except (RuntimeError, ValueError) as exc:
            raise ModelError(f"{self.path}: not a loadable TorchScript module ({exc})") from exc

    @torch.no_grad()
    def _predict(self, images: torch.Tensor) -> torch.Tensor:
        """Camera-space unit normals (B, H, W, 3) for (B, 3, H, W) images, at the input resolution."""
        H, W = images.shape[-2:]
        x = images if self.input_size is None else F.interpolate(
            images, size=self.input_size, mode="bilinear", align_corners=False, antialias=True)
        try:
            out = self.module(x)
        except RuntimeError as exc:
            raise ModelError(f"{self.path}: the normal estimator failed on a {tuple(x.shape)} batch ({exc})") from exc
        if not isinstance(out, torch.Tensor) or out.shape[:2] != x.shape[:2] or out.shape[2:] != x.shape[2:]:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ModelError(f"{self.path}: the normal estimator returned {shape} for input {tuple(x.shape)}; "
                             "expected camera-space normals of the same (B, 3, H, W) shape")
        if out.shape[2:] != (H, W):
            out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=False)
        return F.normalize(out.float(), dim=1, eps=1e-8).permute(0, 2, 3, 1)

    def normals(self, views: ObjectViews) -> tuple[np.ndarray, np.ndarray]:
        """World normals everywhere the estimator answers, in-painted regions included."""
        n_views, H, W = views.colors.shape[:3]
        out = np.zeros((n_views, H, W, 3), np.float32)
        valid = np.zeros((n_views, H, W), bool)
        for start in range(0, n_views, self.batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(views.colors[start:start + self.batch_size]))
            images = batch.to(self.device).permute(0, 3, 1, 2).float() / 255.0
            n_cam = self._predict(images).cpu().numpy().astype(np.float64)
            for j, n in enumerate(n_cam):
                i = start + j
                ok = np.all(np.isfinite(n), axis=-1) & (np.linalg.norm(n, axis=-1) > 0.5)
                n = np.where(ok[..., None], n, 0.0)
                out[i] = _to_world(_face_camera(n, views.intrinsics), views.poses[i])
                valid[i] = ok
        return out, valid


def load_normal_prior(path: Path | None, device: str | torch.device = "cpu") -> NormalPrior:
    """The normal prior for a user setting: None means normals from depth (no weights needed)."""
    if path is None:
        return DepthNormalPrior()
    return TorchScriptNormalPrior(path, device)
