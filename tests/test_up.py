"""The scan's up and floor (`scan/up.py`), the canonical object frame, and the code that used to
assume a z-up world, checked on turned copies of the same data (`synth/rotate.py`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from o2recon_core import camera
from o2recon_core.cli import main
from o2recon_core.errors import ConfigError
from o2recon_core.objects import canonical_rotation, load_object_views
from o2recon_core.scan import open_scene
from o2recon_core.scan.up import estimate_up, floor_plane, parse_up
from o2recon_core.synth.rotate import rotate_scene, y_up_with_yaw
from o2recon_core.train.novel_views import sample_novel_pose
from o2recon_core.views import ObjectViews

T = y_up_with_yaw(30.0)
R = T[:3, :3]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.fixture(scope="module")
def turned_scene(small_scene, tmp_path_factory):
    return rotate_scene(small_scene, tmp_path_factory.mktemp("turned") / "scene", T)


def test_parse_up_axes_vectors_and_errors():
    np.testing.assert_allclose(parse_up("z"), [0, 0, 1])
    np.testing.assert_allclose(parse_up("-Y"), [0, -1, 0])
    np.testing.assert_allclose(parse_up("0, 2, 0"), [0, 1, 0])
    for bad in ("up", "0,0,0", "1,2", "w"):
        with pytest.raises(ConfigError, match="--up"):
            parse_up(bad)


def test_y_up_with_yaw_is_a_proper_rotation_taking_z_to_y():
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_cameras_up_is_perpendicular_to_the_image_right_axes_whatever_the_pitch():
    from o2recon_core.scan.up import cameras_up

    eyes = [[2 * np.cos(a), 2 * np.sin(a), 1.5] for a in np.linspace(0.0, 1.2, 8)]  # a short arc
    poses = np.stack([camera.look_at(e, [0.0, 0.0, 0.3]) for e in eyes])  # looking ~25 degrees down
    assert _angle_deg(-poses[:, :3, 1].mean(axis=0), [0, 0, 1]) > 15  # the mean image-up is tilted
    up, sure = cameras_up(np.einsum("ij,njk->nik", T, poses))
    assert _angle_deg(up, R @ [0, 0, 1]) < 0.01 and sure > 0.9
    one_way = np.stack([camera.look_at([0, -2, 1.5], [0, 0, 0.3])] * 5)  # x axes all parallel
    up, _ = cameras_up(one_way)
    np.testing.assert_allclose(up, -one_way[0, :3, 1])  # no perpendicular to find: the mean image-up


def test_floor_plane_is_the_lowest_large_plane_in_a_tilted_world():
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), rng.normal(0, 0.003, 3000)]
    table = np.c_[rng.uniform(0, 1, (2000, 2)), 0.75 + rng.normal(0, 0.003, 2000)]
    wall = np.c_[rng.uniform(-2, 2, 2000), np.full(2000, 2.0), rng.uniform(0, 2.5, 2000)]
    tilt = camera.look_at([0, 0, 0], [0.3, 1, 0.2])[:3, :3]  # any rotation
    points = np.concatenate([floor, table, wall]) @ tilt.T + [1.0, -2.0, 0.5]
    true_up = tilt @ [0, 0, 1]
    prior = true_up + [0.15, -0.1, 0.05]  # a camera estimate some 10 degrees off
    plane = floor_plane(points, prior / np.linalg.norm(prior))
    assert plane is not None and _angle_deg(plane.normal, true_up) < 0.5
    assert plane.height == pytest.approx(true_up @ [1.0, -2.0, 0.5], abs=0.01)  # the floor, not the table
    assert floor_plane(wall @ tilt.T, true_up) is None  # a wall is no floor


def test_estimate_up_finds_the_floor_and_turns_with_the_world(small_scene, turned_scene):
    z_up = estimate_up(open_scene(small_scene))
    assert z_up.method == "floor plane" and _angle_deg(z_up.up, [0, 0, 1]) < 1.0
    assert z_up.floor == pytest.approx(0.0, abs=0.02) and z_up.confidence > 0.5  # the generator's floor is z = 0
    turned = estimate_up(open_scene(turned_scene))
    assert turned.method == "floor plane" and _angle_deg(turned.up, [0, 1, 0]) < 2.0
    assert turned.floor == pytest.approx(z_up.floor, abs=0.02)  # T keeps the origin
    given = estimate_up(open_scene(turned_scene), np.array([0.0, 1.0, 0.0]))
    assert given.method == "given" and given.floor == pytest.approx(0.0, abs=0.02)
    assert json.loads(json.dumps(turned.to_json()))["up"] == pytest.approx(list(turned.up))


def test_a_floor_the_first_search_misses_is_looked_for_again_with_more_trials(small_scene, monkeypatch):
    """400 RANSAC trials can miss a floor and settle on a table's top (seed 35's desk); then the
    search runs once more, with `RETRY_TRIALS`, before the up falls back to the cameras'."""
    from o2recon_core.scan import up as up_module

    real, calls = up_module.floor_plane, []

    def first_misses(points, prior, **kw):
        calls.append(kw.get("trials", 400))
        return None if len(calls) == 1 else real(points, prior, **kw)

    monkeypatch.setattr(up_module, "floor_plane", first_misses)
    found = estimate_up(open_scene(small_scene))
    assert calls == [400, up_module.RETRY_TRIALS] and found.method == "floor plane"
    assert found.floor == pytest.approx(0.0, abs=0.02)
    monkeypatch.setattr(up_module, "floor_plane", lambda points, prior, **kw: None)
    assert estimate_up(open_scene(small_scene)).method == "cameras"


def test_canonical_rotation_turns_with_the_world():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(500, 3)) * [0.6, 0.2, 0.4] + [1, 2, 0.4]
    cams = rng.normal(size=(10, 3)) + [3, 2, 1.5]
    frame = canonical_rotation(points, np.array([0.0, 0, 1]), cams)
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) == pytest.approx(1.0) and abs(frame[0] @ [1, 0, 0]) > 0.99  # the long axis
    turned = canonical_rotation(points @ R.T, R @ [0, 0, 1], cams @ R.T)
    np.testing.assert_allclose(turned, frame @ R.T, atol=1e-9)  # same object frame, in the turned world


def test_object_views_see_the_object_the_same_way_in_a_turned_scan(small_scene, turned_scene):
    """Same frames, same normalised points, the scan's up and floor recorded; rotation survives a save."""
    a = load_object_views(open_scene(small_scene), 1)
    b = load_object_views(open_scene(turned_scene), 1)
    assert a.frame_ids == b.frame_ids
    assert _angle_deg(a.up, [0, 0, 1]) < 1 and _angle_deg(b.up, [0, 1, 0]) < 2
    assert a.info["up_estimate"]["method"] == "floor plane" and a.floor == pytest.approx(0, abs=0.02)
    pts = camera.backproject_depth(a.depths[0], a.intrinsics, a.poses[0], a.visible_masks[0])[0]
    np.testing.assert_allclose(b.to_normalized(camera.transform_points(T, pts)), a.to_normalized(pts), atol=1e-6)  # estimates are equivariant
    np.testing.assert_allclose(b.poses_normalized(), a.poses_normalized(), atol=1e-6)
    np.testing.assert_allclose(b.to_world(b.to_normalized(pts)), pts, atol=1e-9)


def test_views_save_and_load_keep_rotation_up_and_floor(small_scene, tmp_path):
    views = load_object_views(open_scene(small_scene), 1, up=np.array([0.0, 0.0, 1.0]))
    assert views.info["up"] == [0.0, 0.0, 1.0] and views.info["up_estimate"]["method"] == "given"
    views.save(tmp_path)
    back = ObjectViews.load(tmp_path)
    np.testing.assert_allclose(back.rotation, views.rotation)
    assert back.info["up"] == views.info["up"] and back.floor == views.floor
    meta = json.loads((tmp_path / "views.json").read_text())
    del meta["rotation"], meta["info"]["up"]  # a views file written before up was estimated
    (tmp_path / "views.json").write_text(json.dumps(meta))
    old = ObjectViews.load(tmp_path)
    np.testing.assert_allclose(old.rotation, np.eye(3))
    np.testing.assert_allclose(old.up, [0, 0, 1])


def test_level_range_is_measured_perpendicular_to_the_given_up():
    K = camera.Intrinsics(20.0, 20.0, 9.5, 7.5, 20, 16)
    pose = camera.look_at([0.0, -2.0, 1.5], [0.0, 0.0, 0.5])
    depth = np.full((16, 20), 2.0, np.float32)
    ranges = camera.level_range(depth, K, pose)
    turned = camera.level_range(depth, K, T @ pose, up=R @ [0, 0, 1])
    np.testing.assert_allclose(turned, ranges, atol=1e-9)
    back = camera.depth_from_level_range(turned, K, T @ pose, up=R @ [0, 0, 1])
    np.testing.assert_allclose(back, depth, rtol=1e-5)
    assert camera.level_forward(T @ pose) is not None  # with the wrong up the answer differs
    assert not np.allclose(camera.level_range(depth, K, T @ pose), ranges, atol=1e-3)


def test_novel_poses_turn_with_the_up():
    train = np.stack([camera.look_at([2 * np.cos(a), 2 * np.sin(a), 0.8], [0, 0, 0]) for a in (0.0, 1.0, 2.0)])
    a = sample_novel_pose(np.random.default_rng(3), train, 1.0)
    b = sample_novel_pose(np.random.default_rng(3), np.einsum("ij,njk->nik", T, train), 1.0, up=R @ [0, 0, 1])
    np.testing.assert_allclose(b, T @ a, atol=1e-9)
    assert _angle_deg(-b[:3, 1], R @ [0, 0, 1]) < 90  # image-up towards the scan's up


def test_floor_check_reads_heights_along_up():
    from o2recon_core.inpaint.floor import below_floor

    K = camera.Intrinsics(20.0, 20.0, 9.5, 7.5, 20, 16)
    pose = camera.look_at([0.0, -2.0, 1.5], [0.0, 0.0, 0.0])
    depth = np.full((16, 20), 2.5, np.float32)  # reaches below z = 0 at the bottom of the image
    region = np.ones_like(depth, bool)
    plain = below_floor(depth, region, K, pose, 0.0, 0.03)
    turned = below_floor(depth, region, K, T @ pose, 0.0, 0.03, up=R @ [0, 0, 1])
    assert plain.any() and not plain.all()
    np.testing.assert_array_equal(turned, plain)


def test_cli_objects_json_reports_the_scans_up(turned_scene, capsys):
    assert main(["--progress", "quiet", "objects", str(turned_scene), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert _angle_deg(out["up"]["up"], [0, 1, 0]) < 2 and out["up"]["method"] == "floor plane"
    assert [o["id"] for o in out["objects"]] and {"id", "label", "frames"} <= set(out["objects"][0])
    assert main(["--progress", "quiet", "objects", str(turned_scene), "--json", "--up", "y"]) == 0
    assert json.loads(capsys.readouterr().out)["up"]["method"] == "given"
    assert main(["--progress", "quiet", "objects", str(turned_scene), "--up", "sideways"]) == 2


def test_rotate_scene_turns_poses_and_gt_meshes_together(small_scene, turned_scene):
    a, b = open_scene(small_scene), open_scene(turned_scene)
    assert a.frame_ids == b.frame_ids and sorted(a.skipped) == sorted(b.skipped)
    f = a.frame_ids[0]
    np.testing.assert_allclose(b.poses[f], T @ a.poses[f], atol=1e-6)
    gt = next((small_scene / "gt" / "complete").glob("*.ply"))
    va = trimesh.load(gt, process=False).vertices
    vb = trimesh.load(turned_scene / "gt" / "complete" / gt.name, process=False).vertices
    np.testing.assert_allclose(vb, camera.transform_points(T, va), atol=1e-5)
    meta = json.loads((turned_scene / "scene_meta.json").read_text())
    np.testing.assert_allclose(meta["world_transform"], T)
    with pytest.raises(ConfigError, match="already exists"):
        rotate_scene(small_scene, turned_scene, T)
    with pytest.raises(ConfigError, match="rigid"):
        rotate_scene(small_scene, turned_scene.parent / "x", np.diag([1.0, 1, -1, 1]))


def test_up_override_reaches_the_settings_tree_and_is_checked():
    from o2recon_core.cli import _inpaint_config, build_parser
    from o2recon_core.inpaint.config import InpaintConfig
    from o2recon_core.run.object import given_up

    args = build_parser().parse_args(["inpaint", "S", "--object", "1", "--work", "W", "--simulate-sketch", "--up=-y"])  # a leading minus needs the = form
    config = _inpaint_config(args).inpaint
    assert config.up == "-y"
    np.testing.assert_allclose(given_up(config), [0, -1, 0])
    assert given_up(InpaintConfig()) is None  # estimated
    with pytest.raises(ConfigError, match="--up"):
        InpaintConfig(up="sideways").validate()


def test_training_rays_are_the_same_in_a_turned_world():
    """What the field sees (rays, prior normals, depth, novel-view poses) does not change when
    the world and the object frame turn together."""
    import dataclasses

    from recon_helpers import sphere_views

    from o2recon_core.train.config import RayConfig
    from o2recon_core.train.rays import RaySampler

    a = sphere_views(n_views=3, width=16, height=12)
    b = dataclasses.replace(a, poses=np.einsum("ij,njk->nik", T, a.poses), center=R @ a.center, rotation=R.T)
    normals = np.random.default_rng(0).normal(size=a.depths.shape + (3,)).astype(np.float32)
    valid = a.visible_masks.copy()
    flat = np.arange(0, 16 * 12, 5)
    ra = RaySampler(a, RayConfig(), normals, valid).batch(1, flat)
    rb = RaySampler(b, RayConfig(), (normals @ R.T).astype(np.float32), valid).batch(1, flat)
    for name in ("origins", "dirs", "z_scale", "depth", "normal"):
        np.testing.assert_allclose(getattr(rb, name).numpy(), getattr(ra, name).numpy(), atol=1e-5, err_msg=name)
    np.testing.assert_allclose(b.poses_normalized(), a.poses_normalized(), atol=1e-9)
    np.testing.assert_allclose(b.directions_to_normalized(R @ [0, 0, 1]), [0, 0, 1], atol=1e-12)
