"""Normal priors: depth normals on analytic renders, a scripted estimator through the real loader."""

from pathlib import Path

import numpy as np
import pytest
import torch

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ModelError
from o2recon_core.train.normals import DepthNormalPrior, TorchScriptNormalPrior, load_normal_prior
from o2recon_core.views import ObjectViews

K = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)


def ray_grid(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v = camera.pixel_grid(K.width, K.height)
    origins, dirs = camera.camera_rays(K, pose, u, v)
    return origins, dirs, camera.ray_z_scale(dirs, pose)


def render_plane(pose: np.ndarray, point: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z-depth of a plane and its true normal (facing the camera) at every pixel."""
    o, d, zs = ray_grid(pose)
    t = ((point - o) @ normal) / (d @ normal)
    n = normal if normal @ (pose[:3, 3] - point) > 0 else -normal
    depth = np.where(t > 0, t * zs, 0.0).reshape(K.height, K.width)
    return depth.astype(np.float32), np.broadcast_to(n, (K.height, K.width, 3))


def render_sphere(pose: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Z-depth of a sphere (0 where the ray misses) and its analytic outward normal."""
    o, d, zs = ray_grid(pose)
    oc = o - centre
    b = np.sum(d * oc, axis=1)
    disc = b ** 2 - (np.sum(oc * oc, axis=1) - radius ** 2)
    hit = disc > 0
    t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), 0.0)
    normal = (o + t[:, None] * d - centre) / radius
    depth = np.where(hit, t * zs, 0.0).reshape(K.height, K.width)
    return depth.astype(np.float32), normal.reshape(K.height, K.width, 3)


def make_views(depths: np.ndarray, poses: np.ndarray, colors: np.ndarray | None = None) -> ObjectViews:
    n = len(depths)
    colors = np.zeros((n, K.height, K.width, 3), np.uint8) if colors is None else colors
    masks = depths > 0
    return ObjectViews(object_id=1, label="ball", scene_path="", frame_ids=list(range(n)), intrinsics=K,
                       poses=poses, colors=colors, depths=depths, visible_masks=masks, updated_masks=masks.copy(),
                       center=np.zeros(3), scale=1.0)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def test_depth_normals_of_plane_and_sphere_are_accurate_in_world():
    pose_a = camera.look_at([0.3, -2.0, 1.2], [0.0, 0.0, 0.5])
    pose_b = camera.look_at([-1.5, -1.0, 0.3], [0.1, 0.0, 0.4])
    plane_n = np.array([0.2, -0.5, 1.0]) / np.linalg.norm([0.2, -0.5, 1.0])
    d_plane, n_plane = render_plane(pose_a, np.array([0, 0, 0.0]), plane_n)
    d_sphere, n_sphere = render_sphere(pose_b, np.array([0.1, 0.0, 0.4]), 0.5)
    views = make_views(np.stack([d_plane, d_sphere]), np.stack([pose_a, pose_b]))
    normals, valid = DepthNormalPrior().normals(views)
    assert normals.shape == (2, K.height, K.width, 3) and normals.dtype == np.float32
    assert valid.shape == (2, K.height, K.width) and valid.dtype == bool
    np.testing.assert_allclose(np.linalg.norm(normals[valid], axis=-1), 1.0, atol=1e-5)
    assert valid[0].mean() > 0.8 and valid[1].sum() > 0.5 * (d_sphere > 0).sum()
    err_plane = angle_deg(normals[0][valid[0]], n_plane[valid[0]])
    err_sphere = angle_deg(normals[1][valid[1]], n_sphere[valid[1]])
    assert err_plane.max() < 0.5
    assert np.median(err_sphere) < 1.0 and np.percentile(err_sphere, 95) < 3.0
    assert not valid[1][d_sphere == 0].any()  # no normals where there is no depth


def test_depth_discontinuity_and_holes_are_invalid_and_noise_is_smoothed():
    pose = camera.look_at([0.0, -2.0, 0.0], [0.0, 0.0, 0.0])
    depth, n_true = render_plane(pose, np.array([0, 0, 0.0]), np.array([0, 1.0, 0]))
    depth[:, 100:] *= 0.8  # a step: an occlusion edge at column 100
    depth[40:50, 20:30] = 0  # a hole
    noisy = depth + np.random.default_rng(0).normal(0, 0.002, depth.shape).astype(np.float32) * (depth > 0)
    views = make_views(np.stack([depth, noisy]), np.stack([pose, pose]))
    normals, valid = DepthNormalPrior().normals(views)
    assert not valid[0][:, 98:102].any() and not valid[0][40:50, 20:30].any()
    assert valid[0][:, 10:90].mean() > 0.8
    _, raw_valid = DepthNormalPrior(smooth_sigma=0).normals(views)
    raw, _ = DepthNormalPrior(smooth_sigma=0).normals(views)
    both = valid[1] & raw_valid[1]
    smoothed_err = np.median(angle_deg(normals[1][both], n_true[both]))
    raw_err = np.median(angle_deg(raw[1][both], n_true[both]))
    assert smoothed_err < 0.6 * raw_err


class TinyNormalNet(torch.nn.Module):
    """A conv net standing in for a learned estimator (camera-space normals out)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 3, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x) + torch.tensor([0.0, 0.0, -3.0]).view(1, 3, 1, 1)


def test_torchscript_prior_loads_scripted_module_and_rotates_to_world(tmp_path: Path):
    path = tmp_path / "normals.pt"
    torch.jit.script(TinyNormalNet()).save(str(path))
    pose = camera.look_at([0.0, -2.0, 0.5], [0.0, 0.0, 0.5])
    colors = np.random.default_rng(1).integers(0, 255, (3, K.height, K.width, 3), dtype=np.uint8)
    views = make_views(np.zeros((3, K.height, K.width), np.float32), np.stack([pose] * 3), colors)
    prior = load_normal_prior(path)
    assert isinstance(prior, TorchScriptNormalPrior) and prior.name == "torchscript"
    normals, valid = prior.normals(views)
    assert valid.all()  # a learned prior answers where there is no depth
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-5)
    # the net's output is dominated by camera -z (towards the camera): world -y for this pose
    assert np.mean(normals[..., 1]) < -0.8
    # a fixed input resolution gives normals back on the views' grid
    resized, _ = TorchScriptNormalPrior(path, input_size=(64, 64)).normals(views)
    assert resized.shape == normals.shape


def test_torchscript_prior_errors_name_the_problem(tmp_path: Path):
    with pytest.raises(ModelError, match="missing.pt"):
        load_normal_prior(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="TorchScript"):
        TorchScriptNormalPrior(junk)
    wrong = tmp_path / "wrong.pt"
    torch.jit.script(torch.nn.Conv2d(3, 1, 1)).save(str(wrong))
    views = make_views(np.zeros((1, K.height, K.width), np.float32), camera.look_at([0, -2, 0], [0, 0, 0])[None])
    with pytest.raises(ModelError, match="expected camera-space normals"):
        TorchScriptNormalPrior(wrong).normals(views)


def test_default_prior_is_depth():
    assert isinstance(load_normal_prior(None), DepthNormalPrior)


def test_depth_prior_reads_the_inpainted_depth_where_the_sensor_has_none(tmp_path: Path):
    """The lower half of a plane is hidden (no sensor depth); the in-painting's depth estimate
    there gives the same normals as the sensor would, and the estimate survives save/load."""
    pose = camera.look_at([0.3, -2.0, 1.2], [0.0, 0.0, 0.5])
    plane_n = np.array([0.2, -0.5, 1.0]) / np.linalg.norm([0.2, -0.5, 1.0])
    depth, n_true = render_plane(pose, np.zeros(3), plane_n)
    seen = depth.copy()
    seen[K.height // 2:] = 0.0
    views = make_views(seen[None], pose[None])
    _, before = DepthNormalPrior().normals(views)
    assert not before[0, K.height // 2 + 3:].any()
    views.inpainted_depths = np.where(seen > 0, 0.0, depth)[None].astype(np.float32)
    views.save(tmp_path)
    loaded = ObjectViews.load(tmp_path)
    np.testing.assert_array_equal(loaded.inpainted_depths, views.inpainted_depths)
    normals, valid = DepthNormalPrior().normals(loaded)
    hidden = valid[0].copy()
    hidden[: K.height // 2] = False
    assert hidden.sum() > 0.8 * (K.height // 2 - 2) * (K.width - 4)
    assert angle_deg(normals[0][hidden], n_true[hidden]).max() < 0.5
    assert (loaded.depths[0, K.height // 2:] == 0).all()  # the sensor depth itself is untouched
