"""Novel views for the semantic step: sample a pose near the training cameras, render the
object's projected box at low resolution, and crop it to CLIP's input, differentiably.

Everything here lives in normalised object coordinates (object centre at the origin, inside the
unit sphere); poses are OpenCV camera-to-world (see `camera.py`).

Image conventions, shared with the reference images in `semantic.py`:
- the background is white (`BACKGROUND = 1.0`): CLIP sees object photos on white far more often
  than on black, and the reference crops are masked to the same white;
- normal images are CAMERA-space normals (OpenCV axes) coloured as (n + 1) / 2, so a surface
  facing the camera is the same colour in every view, as in the reference normal image.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from o2recon_core.camera import Z_UP, Intrinsics, camera_rays, look_at, project

#: The colour behind the object in every image given to CLIP.
BACKGROUND = 1.0
#: How much larger than the object's box the square crops are (the paper's 1.2).
CROP_ENLARGE = 1.2
#: Pitch limit (rad) keeping the look-at away from the poles, where the up direction is degenerate.
MAX_PITCH = np.pi / 2 - 0.05


class RayImages(Protocol):
    """What `render_novel_view` needs of a renderer's output (`render.RenderResult` has it)."""

    color: torch.Tensor  # (R, 3) weight-accumulated colour, sum_i w_i c_i
    normal_sum: torch.Tensor  # (R, 3) weight-accumulated world normals, sum_i w_i n_i
    opacity: torch.Tensor  # (R,) sum_i w_i


RenderRays = Callable[[torch.Tensor, torch.Tensor], RayImages]


def sample_novel_pose(rng: np.random.Generator, train_poses_norm: np.ndarray, bbox_radius: float,
                      angle_std: float = 0.5, up: np.ndarray = Z_UP) -> np.ndarray:
    """A camera-to-world pose looking at the object centre, near a random training camera, image-up
    towards the scan's `up` (unit, in the same normalised frame as the poses).

    Yaw (about `up`) and pitch (above the floor plane) of a random training camera's position
    around the centre are perturbed with
    N(0, angle_std) (the pitch clipped to +-MAX_PITCH); the radius is uniform in
    [min(r_bbox, d_min), 0.9 max(r_bbox, d_max)], d_* the training cameras' distances to the
    centre (the supplementary's rule; the bounds are swapped if the upper one ends up lower).
    """
    positions = np.asarray(train_poses_norm, dtype=np.float64)[:, :3, 3]
    dist = np.linalg.norm(positions, axis=1)
    basis = _up_basis(np.asarray(up, dtype=np.float64))  # rows: two horizontal axes, then up
    p = basis @ positions[rng.integers(len(positions))]
    yaw = np.arctan2(p[1], p[0]) + rng.normal(0.0, angle_std)
    pitch = np.arcsin(np.clip(p[2] / max(np.linalg.norm(p), 1e-12), -1, 1)) + rng.normal(0.0, angle_std)
    pitch = float(np.clip(pitch, -MAX_PITCH, MAX_PITCH))
    lo, hi = sorted((min(bbox_radius, dist.min()), 0.9 * max(bbox_radius, dist.max())))
    r = rng.uniform(lo, hi)
    eye = r * np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)]) @ basis
    return look_at(eye, np.zeros(3), basis[2])


def _up_basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, up: a right-handed frame whose third axis is the unit `up`; the world's
    own axes for up = +z, so z-up scans sample exactly as before."""
    up = up / np.linalg.norm(up)
    e1 = np.array([1.0, 0.0, 0.0]) - up[0] * up
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.array([0.0, 1.0, 0.0]) - up[1] * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def projected_box(intrinsics: Intrinsics, pose: np.ndarray, corners: np.ndarray) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1), x1/y1 exclusive, covering the projected corners, clipped to the
    image. A corner behind the camera (camera inside the box) gives the whole image."""
    uv, z = project(np.asarray(corners, dtype=np.float64), intrinsics, pose)
    W, H = intrinsics.width, intrinsics.height
    if np.any(z <= 1e-6):
        return 0, 0, W, H
    # pixel i covers [i - 0.5, i + 0.5]
    x0, y0 = np.floor(uv.min(axis=0) + 0.5).astype(int)
    x1, y1 = np.floor(uv.max(axis=0) + 0.5).astype(int) + 1
    return int(np.clip(x0, 0, W)), int(np.clip(y0, 0, H)), int(np.clip(x1, 0, W)), int(np.clip(y1, 0, H))


def normal_image(normals_cam: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Colour-coded camera-space normals over the background.

    `normals_cam` is weight-accumulated (sum_i w_i n_i, as a volume renderer gives it, or a unit
    normal times `weight` for images); the result is weight * (n + 1) / 2 + (1 - weight) * BACKGROUND.
    """
    w = weight.unsqueeze(-1)
    return (normals_cam + w) / 2 + (1 - w) * BACKGROUND


def square_crop(images: torch.Tensor, box: tuple[float, float, float, float], size: int) -> torch.Tensor:
    """Bilinear, differentiable crop of (B, C, h, w) images to the square around `box` (pixel
    edges x0, y0, x1, y1 in the images' pixel coordinates), resized to size x size; outside
    the images is background."""
    x0, y0, x1, y1 = box
    side = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    h, w = images.shape[-2:]
    t = (torch.arange(size, dtype=images.dtype, device=images.device) + 0.5) / size - 0.5
    gx = ((cx + t * side) / w) * 2 - 1  # pixel edge coordinate -> grid_sample's [-1, 1]
    gy = ((cy + t * side) / h) * 2 - 1
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1).unsqueeze(0)
    grid = grid.expand(images.shape[0], -1, -1, -1)
    out = F.grid_sample(images - BACKGROUND, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out + BACKGROUND


def square_box(mask: torch.Tensor, enlarge: float = CROP_ENLARGE) -> tuple[float, float, float, float] | None:
    """Square box (pixel edges x0, y0, x1, y1) around a (h, w) bool mask, its side `enlarge` x
    the mask box's longer side; None for an empty mask."""
    ys, xs = torch.nonzero(mask, as_tuple=True)
    if len(xs) == 0:
        return None
    x0, x1 = xs.min().item(), xs.max().item() + 1.0  # pixel j spans the edges [j, j + 1]
    y0, y1 = ys.min().item(), ys.max().item() + 1.0
    cx, cy, half = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0) * enlarge / 2
    return cx - half, cy - half, cx + half, cy + half


def render_novel_view(render_rays: RenderRays, pose: np.ndarray, intrinsics: Intrinsics,
                      bbox_corners_norm: np.ndarray, scale: float = 0.25, size: int = 224,
                      device: str | torch.device = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Colour and normal images (1, 3, size, size) of the field seen from `pose`, for CLIP.

    Only the object's projected box is rendered, on the `intrinsics` grid scaled by `scale`
    (the paper renders at 1/4). `render_rays(origins, dirs)` takes float32 (R, 3) tensors on
    `device` (normalised coordinates, unit directions) and returns `RayImages` (colour and world
    normals weight-accumulated, and the opacity). Colour is composited over white, normals
    are turned into camera space and coloured (see `normal_image`); the square crop around the
    silhouette (weight > 0.5) x1.2 (the whole box if the silhouette is empty) is resized to
    `size`. Gradients flow back into whatever `render_rays` depends on.
    """
    W, H = max(1, round(intrinsics.width * scale)), max(1, round(intrinsics.height * scale))
    K = intrinsics.scaled(W, H)
    x0, y0, x1, y1 = projected_box(K, pose, bbox_corners_norm)
    if x1 <= x0 or y1 <= y0:  # the box is off-screen: render the whole image
        x0, y0, x1, y1 = 0, 0, W, H
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    origins, dirs = camera_rays(K, pose, u, v)
    out = render_rays(torch.as_tensor(origins, dtype=torch.float32, device=device),
                      torch.as_tensor(dirs, dtype=torch.float32, device=device))
    h, w = y1 - y0, x1 - x0
    weight = out.opacity.reshape(h, w)
    color = out.color.reshape(h, w, 3) + (1 - weight.unsqueeze(-1)) * BACKGROUND
    R = torch.as_tensor(pose[:3, :3], dtype=out.normal_sum.dtype, device=out.normal_sum.device)
    normal = normal_image((out.normal_sum @ R).reshape(h, w, 3), weight)  # world -> camera: n R
    images = torch.stack([color, normal]).permute(0, 3, 1, 2)
    box = square_box(weight.detach() > 0.5) or (0.0, 0.0, float(w), float(h))
    crops = square_crop(images, box, size)
    return crops[:1], crops[1:]
