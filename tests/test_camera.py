"""Camera conventions: projection/back-projection inverse, registration, look-at, poses."""

import numpy as np
import pytest

from o2recon_core import camera
from o2recon_core.camera import Intrinsics

K_DEPTH = Intrinsics(577.6, 578.7, 318.9, 242.7, 640, 480)
K_COLOR = Intrinsics(1170.2, 1170.2, 647.7, 483.8, 1296, 968)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    eye = rng.uniform(-2, 2, 3)
    return camera.look_at(eye, eye + rng.normal(size=3))


def test_project_backproject_are_inverse():
    rng = np.random.default_rng(0)
    pose = random_pose(rng)
    depth = rng.uniform(0.5, 4.0, (480, 640)).astype(np.float32)
    depth[::7, ::5] = 0  # invalid pixels are skipped
    points, pix = camera.backproject_depth(depth, K_DEPTH, pose)
    assert len(points) == np.count_nonzero(depth)
    uv, z = camera.project(points, K_DEPTH, pose)
    np.testing.assert_allclose(uv[:, 0], pix[:, 1], atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], pix[:, 0], atol=1e-6)
    np.testing.assert_allclose(z, depth[pix[:, 0], pix[:, 1]], rtol=1e-6)


def test_points_behind_camera_have_negative_z():
    pose = camera.look_at([0, 0, 0], [0, 1, 0])
    _, z = camera.project(np.array([[0, -1.0, 0], [0, 2.0, 0]]), K_DEPTH, pose)
    assert z[0] < 0 < z[1]


def test_look_at_is_opencv_with_world_up():
    pose = camera.look_at([0, -3, 1], [0, 0, 1])
    assert camera.is_valid_pose(pose)
    np.testing.assert_allclose(pose[:3, 2], [0, 1, 0], atol=1e-12)  # forward
    assert pose[2, 1] < 0  # image y (down) points against world +z


def test_invalid_poses_are_rejected():
    assert not camera.is_valid_pose(np.full((4, 4), -np.inf))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    assert not camera.is_valid_pose(bad)
    assert not camera.is_valid_pose(np.diag([2.0, 1, 1, 1]))
    assert camera.is_valid_pose(np.eye(4))


def test_scaled_intrinsics_keep_pixel_centres():
    K = Intrinsics(100, 100, 49.5, 39.5, 100, 80)  # principal point at the image centre
    K2 = K.scaled(200, 160)
    assert (K2.cx, K2.cy) == (99.5, 79.5)
    assert K2.fx == 200


def test_colour_registers_onto_depth_camera_through_intrinsics():
    # Draw a 3D point in both cameras; after resampling, the colour image shows it where the
    # depth camera sees it (through the intrinsics, not by resizing).
    pose = np.eye(4)
    point = np.array([[0.4, -0.3, 2.0]])
    uc, _ = camera.project(point, K_COLOR, pose)
    ud, _ = camera.project(point, K_DEPTH, pose)
    img = np.zeros((968, 1296, 3), np.uint8)
    cu, cv = np.round(uc[0]).astype(int)
    img[cv - 6:cv + 7, cu - 6:cu + 7] = 255
    reg = camera.resample_to_camera(img, K_COLOR, K_DEPTH)
    vv, uu = np.nonzero(reg[..., 0] > 128)
    assert abs(uu.mean() - ud[0, 0]) < 1.0 and abs(vv.mean() - ud[0, 1]) < 1.0


def test_nearest_resampling_keeps_label_values():
    labels = np.random.default_rng(1).integers(0, 70000, (968, 1296)).astype(np.int32)
    out = camera.resample_to_camera(labels, K_COLOR, K_DEPTH, nearest=True)
    assert out.dtype == np.int32
    assert set(np.unique(out)) <= set(np.unique(labels)) | {0}


def test_ray_z_scale_turns_distance_into_depth():
    pose = camera.look_at([1, 2, 3], [0, 0, 0])
    u, v = np.array([0.0, 320.0, 639.0]), np.array([0.0, 240.0, 479.0])
    o, d = camera.camera_rays(K_DEPTH, pose, u, v)
    t = 2.5
    _, z = camera.project(o + t * d, K_DEPTH, pose)
    np.testing.assert_allclose(z, t * camera.ray_z_scale(d, pose), rtol=1e-9)


def test_level_range_is_constant_on_a_vertical_face_and_inverts():
    K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    pose = camera.look_at([0.0, -3.0, 1.5], [0.0, 0.0, 0.5])  # looks down at a wall in the plane y = 0
    u, v = camera.pixel_grid(K.width, K.height)
    o, d = camera.camera_rays(K, pose, u.ravel(), v.ravel())
    t = (0.0 - o[:, 1]) / d[:, 1]
    depth = (t * camera.ray_z_scale(d, pose)).reshape(K.height, K.width).astype(np.float32)
    assert depth[-1, 32] > depth[0, 32] + 0.5  # z-depth grows down the wall ...
    ranges = camera.level_range(depth, K, pose)
    np.testing.assert_allclose(ranges, 3.0, atol=1e-4)  # ... its level range does not
    np.testing.assert_allclose(camera.depth_from_level_range(ranges, K, pose), depth, rtol=1e-5)
    top = np.zeros(depth.shape, bool)
    top[:5] = True
    assert not camera.level_range(depth, K, pose, top)[5:].any()
    assert camera.level_forward(camera.look_at([0, 0, 3], [0, 0.0001, 0])) is None
    with pytest.raises(ValueError):
        camera.level_range(depth, K, camera.look_at([0, 0, 3], [0, 0.0001, 0]))


def test_blender_pose_round_trip():
    pose = random_pose(np.random.default_rng(3))
    np.testing.assert_allclose(camera.blender_to_opencv_pose(camera.opencv_to_blender_pose(pose)), pose)


@pytest.mark.parametrize("K", [K_DEPTH, K_COLOR])
def test_blender_params_centre_principal_point_gives_zero_shift(K):
    centred = Intrinsics(K.fx, K.fx, (K.width - 1) / 2, (K.height - 1) / 2, K.width, K.height)
    params = camera.blender_camera_params(centred)
    assert params["shift_x"] == pytest.approx(0) and params["shift_y"] == pytest.approx(0)
