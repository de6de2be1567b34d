"""Novel views: pose sampling statistics, projected boxes, and a differentiable render of an
analytic sphere."""

from types import SimpleNamespace

import numpy as np
import torch

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.train.novel_views import (BACKGROUND, projected_box, render_novel_view,
                                            sample_novel_pose)

K = Intrinsics(577.6, 578.7, 318.9, 242.7, 640, 480)
CUBE = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def yaw_pitch(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.arctan2(p[..., 1], p[..., 0]), np.arcsin(p[..., 2] / np.linalg.norm(p, axis=-1))


def test_novel_poses_look_at_centre_within_radius_bounds():
    rng = np.random.default_rng(0)
    train = np.stack([camera.look_at(e, [0.1, 0, 0]) for e in ([2.0, 0, 0.5], [0, -3.0, 1.0], [-2.5, 1, 0])])
    d = np.linalg.norm(train[:, :3, 3], axis=1)
    for bbox_radius in (1.0, 4.0):
        lo, hi = min(bbox_radius, d.min()), 0.9 * max(bbox_radius, d.max())
        radii = []
        for _ in range(200):
            pose = sample_novel_pose(rng, train, bbox_radius)
            assert camera.is_valid_pose(pose)
            eye = pose[:3, 3]
            np.testing.assert_allclose(pose[:3, 2], -eye / np.linalg.norm(eye), atol=1e-9)  # looks at 0
            assert pose[:3, 1] @ [0, 0, 1] <= 1e-9  # image up (-y) towards world +z
            radii.append(np.linalg.norm(eye))
        radii = np.array(radii)
        assert radii.min() >= lo - 1e-9 and radii.max() <= hi + 1e-9
        assert radii.min() < lo + 0.1 * (hi - lo) and radii.max() > hi - 0.1 * (hi - lo)  # fills the range


def test_yaw_and_pitch_perturbation_statistics():
    rng = np.random.default_rng(1)
    eye = np.array([np.cos(0.3), np.sin(0.3), 0.0]) * 2.0
    train = camera.look_at(eye, np.zeros(3))[None]
    eyes = np.stack([sample_novel_pose(rng, train, 1.0)[:3, 3] for _ in range(3000)])
    yaw, pitch = yaw_pitch(eyes)
    dyaw = np.angle(np.exp(1j * (yaw - 0.3)))
    assert abs(dyaw.mean()) < 0.04 and abs(dyaw.std() - 0.5) < 0.03
    assert abs(pitch.mean()) < 0.04 and abs(pitch.std() - 0.5) < 0.03


def test_projected_box_covers_corners_and_clips():
    pose = camera.look_at([0.3, -3.0, 0.2], [0, 0, 0])
    x0, y0, x1, y1 = projected_box(K, pose, CUBE)
    uv, _ = camera.project(CUBE, K, pose)
    assert x0 <= uv[:, 0].min() + 0.5 and uv[:, 0].max() - 0.5 <= x1 - 1
    assert y0 <= uv[:, 1].min() + 0.5 and uv[:, 1].max() - 0.5 <= y1 - 1
    assert x1 - x0 < np.ptp(uv[:, 0]) + 2 and y1 - y0 < np.ptp(uv[:, 1]) + 2
    assert projected_box(K, camera.look_at([0, -0.9, 0], [0, 0, 0]), 2 * CUBE) == (0, 0, 640, 480)
    near = camera.look_at([0.0, -1.0, 0], [0, 0, 0])  # corners project beyond the image
    assert projected_box(K, near, CUBE) == (0, 0, 640, 480)


class SoftSphere(torch.nn.Module):
    """Analytic renderer: a sphere with a soft edge, constant colour, exact normals."""

    def __init__(self, centre: list[float], radius: float) -> None:
        super().__init__()
        self.centre = torch.tensor(centre)
        self.radius = torch.nn.Parameter(torch.tensor(radius))
        self.rgb = torch.nn.Parameter(torch.tensor([0.8, 0.1, 0.1]))
        self.calls: list[int] = []

    def forward(self, origins: torch.Tensor, dirs: torch.Tensor) -> SimpleNamespace:
        self.calls.append(len(origins))
        oc = self.centre - origins
        t_mid = (oc * dirs).sum(-1, keepdim=True)
        miss = (oc - t_mid * dirs).norm(dim=-1)
        weight = torch.sigmoid((self.radius - miss) / 0.005)
        t_hit = t_mid - torch.sqrt(torch.clamp(self.radius ** 2 - miss.unsqueeze(-1) ** 2, min=0))
        n = torch.nn.functional.normalize(origins + t_hit * dirs - self.centre, dim=-1)
        return SimpleNamespace(color=weight[:, None] * self.rgb, normal_sum=weight[:, None] * n, opacity=weight)


def test_render_novel_view_centres_the_silhouette_and_is_differentiable():
    sphere = SoftSphere([0.2, 0.0, 0.1], 0.3)  # off the box centre: the crop must follow it
    pose = camera.look_at([0.2, -2.5, 0.1], [0.2, 0.0, 0.1])
    color, normal = render_novel_view(sphere, pose, K, CUBE, scale=0.25, size=96)
    assert color.shape == normal.shape == (1, 3, 96, 96)
    box = projected_box(K.scaled(160, 120), pose, CUBE)
    assert sphere.calls == [(box[2] - box[0]) * (box[3] - box[1])]  # only the box is rendered
    inside = (color[0, 1] < 0.5).numpy()  # red sphere on white
    ys, xs = np.nonzero(inside)
    assert abs(xs.mean() - 47.5) < 1.5 and abs(ys.mean() - 47.5) < 1.5
    assert abs((xs.max() - xs.min() + 1) - 96 / 1.2) < 4  # silhouette fills 1/1.2 of the crop
    np.testing.assert_allclose(color[0, :, 0, 0].detach(), BACKGROUND, atol=1e-4)
    np.testing.assert_allclose(color[0, :, 48, 48].detach(), [0.8, 0.1, 0.1], atol=1e-2)
    # the sphere's centre faces the camera: camera-space normal (0, 0, -1) -> colour (0.5, 0.5, 0)
    np.testing.assert_allclose(normal[0, :, 48, 48].detach(), [0.5, 0.5, 0.0], atol=0.03)
    (color.sum() + normal.sum()).backward()
    assert sphere.rgb.grad is not None and sphere.rgb.grad.abs().min() > 0
    assert sphere.radius.grad is not None and sphere.radius.grad.abs() > 0


def test_empty_silhouette_falls_back_to_the_whole_box():
    sphere = SoftSphere([0.0, 0.0, 0.0], -0.1)  # renders nothing
    pose = camera.look_at([0.0, -2.5, 0.0], [0.0, 0.0, 0.0])
    color, normal = render_novel_view(sphere, pose, K, CUBE, size=32)
    np.testing.assert_allclose(color.detach(), BACKGROUND, atol=1e-4)
    np.testing.assert_allclose(normal.detach(), BACKGROUND, atol=1e-4)
