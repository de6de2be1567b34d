"""Per-object selection: thresholds, mask cleaning, pose k-means, normalisation, summaries, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from o2recon_core.cli import main
from o2recon_core.errors import ConfigError, ScanError
from o2recon_core.masks import clean_mask, occluded_outline
from o2recon_core.objects import (ObjectSelection, diverse_frames, list_objects, load_object_views, normalisation,
                                  select_views, suggest_sketch_frames)
from o2recon_core.scan import open_scene
from o2recon_core.scan.groundtruth import amodal_masks, complete_mesh_path, visible_mesh_path
from o2recon_core.views import ObjectViews
from scan_fixture import DEPTH_K, SPHERES, render, ring_poses, write_export_scene


@pytest.fixture(scope="module")
def gt_scene_dir(tmp_path_factory) -> Path:
    return write_export_scene(tmp_path_factory.mktemp("objects") / "s", n_frames=24, with_gt=True, tsv=True)


def test_thresholds_follow_the_release_and_scale():
    sel = ObjectSelection()
    assert sel.min_pixels(1296, 968) == 40_000
    assert sel.min_pixels(640, 480) == 9_795  # same fraction of the image
    assert sel.min_frames_for(2000) == 20 and sel.min_frames_for(24) == 5 and sel.min_frames_for(1) == 1
    assert [sel.num_views(n) for n in (8, 25, 100, 300, 1000)] == [8, 20, 20, 30, 40]
    with pytest.raises(ConfigError, match="1 <= min_views <= max_views"):
        ObjectSelection(min_views=30, max_views=20)


def test_clean_mask_removes_slivers_keeps_blobs():
    mask = np.zeros((20, 20), bool)
    mask[2:10, 2:10] = True
    mask[15, :] = True  # a one-pixel line, as instance masks leave at depth edges
    cleaned = clean_mask(mask)
    assert cleaned[2:10, 2:10].all() and not cleaned[15].any()


def test_select_views_is_deterministic_and_spread():
    poses = np.stack(ring_poses(120))
    picked = select_views(poses, 20, seed=0)
    assert picked == select_views(poses, 20, seed=0)
    assert len(picked) == 20
    angles = np.sort(np.arctan2(poses[picked, 1, 3], poses[picked, 0, 3]))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    assert gaps.max() < 2 * np.pi / 20 * 2.5  # no big hole in the ring
    assert select_views(poses[:5], 20) == [0, 1, 2, 3, 4]


def test_normalisation_ignores_flying_pixels():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (20000, 3)) * [0.5, 0.2, 0.1] + [2.0, 1.0, 0.5]
    noisy = np.concatenate([points, rng.uniform(-50, 50, (50, 3))])
    center, scale = normalisation(noisy, 1.0)
    np.testing.assert_allclose(center, [2.0, 1.0, 0.5], atol=0.02)
    assert scale == pytest.approx(np.linalg.norm([0.5, 0.2, 0.1]), rel=0.05)


def test_list_objects_labels_frames_and_occlusion(gt_scene_dir):
    scene = open_scene(gt_scene_dir)
    summaries = list_objects(scene)
    assert [(s.id, s.label) for s in summaries] == [(1, "office chair"), (2, "coffee table")]
    # occlusion computed independently on the depth grid from exact renders
    for s, sphere in zip(summaries, SPHERES):
        hidden = amodal = 0
        for pose in ring_poses(24):
            _, ids = render(DEPTH_K, pose)
            _, alone = render(DEPTH_K, pose, [sphere])
            a = alone > 0
            amodal += a.sum()
            hidden += (a & (ids != sphere.instance)).sum()
        assert s.occlusion == pytest.approx(hidden / amodal, abs=0.02)
    assert summaries[1].occlusion > 0.02  # object 2 is behind object 1 in part of the ring
    assert summaries[0].frames == 24 and summaries[0].usable
    assert 0 < summaries[1].frames < 24
    views = load_object_views(scene, 1, ObjectSelection(min_views=24))
    assert summaries[0].visible_px == int(views.visible_masks.sum())


def test_occlusion_is_none_without_ground_truth(tmp_path):
    scene = open_scene(write_export_scene(tmp_path / "s", n_frames=6))
    assert all(s.occlusion is None for s in list_objects(scene))
    assert amodal_masks(scene, 1, [0]) is None and complete_mesh_path(scene, 1) is None


def test_groundtruth_paths_and_amodal_masks(gt_scene_dir, tmp_path):
    scene = open_scene(gt_scene_dir)
    masks = amodal_masks(scene, 2, [0, 12])
    assert masks.shape == (2, DEPTH_K.height, DEPTH_K.width) and masks.dtype == bool
    _, alone = render(DEPTH_K, scene.poses[12], [SPHERES[1]])
    assert np.mean(masks[1] == (alone > 0)) > 0.97
    assert visible_mesh_path(scene, 1) is None
    (gt_scene_dir / "gt" / "complete").mkdir(exist_ok=True)
    (gt_scene_dir / "gt" / "complete" / "1.ply").write_text("ply\n")
    assert complete_mesh_path(scene, 1) == gt_scene_dir / "gt" / "complete" / "1.ply"


def test_load_object_views(gt_scene_dir):
    scene = open_scene(gt_scene_dir)
    views = load_object_views(scene, 1)
    n = len(views)
    assert n == 20 and views.label == "office chair" and views.info["stage"] == "objects"
    assert views.colors.shape == (n, DEPTH_K.height, DEPTH_K.width, 3) and views.colors.dtype == np.uint8
    assert views.depths.dtype == np.float32 and views.intrinsics == DEPTH_K
    assert views.updated_masks is not views.visible_masks
    np.testing.assert_array_equal(views.updated_masks, views.visible_masks)
    i = views.frame_ids.index(views.frame_ids[3])
    np.testing.assert_allclose(views.poses[i], scene.poses[views.frame_ids[3]])
    assert (views.depths[views.visible_masks] > 0).mean() > 0.85  # the rest: rims, occlusion edges
    # the sphere of radius 0.3 at the origin lands inside the unit sphere
    np.testing.assert_allclose(views.center, [0, 0, 0], atol=0.06)
    assert 0.3 < views.scale < 0.3 * np.sqrt(3) + 0.02
    assert views.frame_ids == load_object_views(scene, 1).frame_ids  # deterministic


def test_object_views_save_and_load(gt_scene_dir, tmp_path):
    views = load_object_views(open_scene(gt_scene_dir), 2)
    views.save(tmp_path / "2")
    back = ObjectViews.load(tmp_path / "2")
    assert back.frame_ids == views.frame_ids and back.info == views.info and back.label == "coffee table"
    np.testing.assert_array_equal(back.visible_masks, views.visible_masks)
    assert open_scene(back.scene_path).name == "s"
    # every usable frame of the scan rides along as free-space evidence, to the millimetre
    scene = open_scene(gt_scene_dir)
    assert back.seen_through.frame_ids == scene.frame_ids and back.seen_through.intrinsics == views.seen_through.intrinsics
    np.testing.assert_allclose(back.seen_through.depths, views.seen_through.depths, atol=5e-4)
    np.testing.assert_allclose(back.seen_through.poses, views.seen_through.poses)


def test_load_object_views_errors(gt_scene_dir):
    scene = open_scene(gt_scene_dir)
    with pytest.raises(ConfigError, match=r"no object 9: it does not exist .*objects: 1, 2"):
        load_object_views(scene, 9)
    strict = ObjectSelection(small_scan_fraction=1.0)  # all 24 frames asked for: the release's rule fails
    with pytest.raises(ConfigError, match="object 2 covers .* in only"):
        load_object_views(scene, 2, ObjectSelection(small_scan_fraction=1.0, relative=False))
    with pytest.raises(ConfigError, match="object 2 covers .* in only .* largest area"):
        load_object_views(scene, 2, ObjectSelection(small_scan_fraction=1.0, relative_min_frames=25))
    views = load_object_views(scene, 2, strict)  # the relative rule takes over
    rule = views.info["selection_rule"]
    assert rule["rule"] == "relative" and rule["candidate_frames"] == len(views) >= strict.relative_min_frames
    largest = max(int(m.sum()) for m in views.visible_masks)
    assert all(m.sum() >= strict.relative_fraction * largest for m in views.visible_masks)
    assert load_object_views(scene, 2).info["selection_rule"]["rule"] == "release"
    for key, value in (("relative_fraction", 0.0), ("relative_min_frames", 0), ("suggestions", -1)):
        with pytest.raises(ConfigError, match=key):
            ObjectSelection(**{key: value})


def test_sketched_frames_join_the_views(gt_scene_dir):
    scene = open_scene(gt_scene_dir)
    selection = ObjectSelection(min_views=6, max_views=6)
    chosen = load_object_views(scene, 1, selection).frame_ids
    left_out = [f for f in scene.frame_ids if f not in chosen][:2]
    views = load_object_views(scene, 1, selection, extra_frames=left_out + chosen[:1])
    assert views.frame_ids == sorted(chosen + left_out) and views.info["added_for_sketches"] == left_out
    i = views.frame_ids.index(left_out[0])
    np.testing.assert_array_equal(views.visible_masks[i], clean_mask(scene.rgbd(left_out[0]).instance == 1))
    with pytest.raises(ConfigError, match="frame 99 cannot be used: the scan has no such frame"):
        load_object_views(scene, 1, selection, extra_frames=[99])
    hidden = next(f for f in scene.frame_ids if not (scene.rgbd(f).instance == 2).any())  # object 1 covers 2
    with pytest.raises(ConfigError, match=f"frame {hidden} cannot be used: object 2 is not visible"):
        load_object_views(scene, 2, extra_frames=[hidden])


def test_occluded_outline_counts_nearer_surfaces_only():
    depth = np.full((20, 20), 3.0, np.float32)
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    depth[mask] = 2.0
    assert occluded_outline(mask, depth, 0.03) == 0.0  # a farther background all round
    depth[:, 15:] = 1.0  # something nearer along the right edge
    share = occluded_outline(mask, depth, 0.03)
    assert share == pytest.approx(10 / 36)  # the right column of the 36-pixel outline
    edge = np.zeros_like(mask)
    edge[5:15, :10] = True  # cut by the image border: no outline there
    assert occluded_outline(edge, np.where(edge, 2.0, 3.0).astype(np.float32), 0.03) == 0.0


def test_diverse_frames_spread_over_viewing_directions():
    angles = np.radians(np.arange(24) * 15.0)
    directions = {f: np.array([np.cos(a), np.sin(a), 0.0]) for f, a in enumerate(angles)}
    scores = {10: 1.0, 11: 0.95, 12: 0.9, 9: 0.85, 3: 0.6, 20: 0.1}
    assert diverse_frames(scores, directions, 3, 20.0) == [10, 3, 12]  # never two neighbours (15 degrees)
    assert diverse_frames(scores, directions, 1, 20.0) == [10]
    crowded = {10: 1.0, 11: 0.9}  # nothing else: the neighbour rather than nothing
    assert diverse_frames(crowded, directions, 3, 20.0) == [10, 11]
    assert diverse_frames({}, directions, 3, 20.0) == []


def test_sketch_suggestions_fall_where_the_object_is_hidden_and_need_no_gt(gt_scene_dir, tmp_path):
    scene = open_scene(gt_scene_dir)
    suggested = suggest_sketch_frames(scene, 1)
    amodal = amodal_masks(scene, 1, scene.frame_ids)
    hidden = {f: int((amodal[f] & ~clean_mask(scene.rgbd(f).instance == 1)).sum()) for f in scene.frame_ids}
    # object 2 passes in front of object 1 in three neighbouring frames only: those, the most hidden first
    assert sorted(suggested) == sorted(f for f, h in hidden.items() if h > 0) and len(suggested) == 3
    assert suggested[0] == max(hidden, key=hidden.get)
    assert suggest_sketch_frames(scene, 1, count=1) == suggested[:1]
    no_gt = open_scene(write_export_scene(tmp_path / "s", n_frames=24))
    assert suggest_sketch_frames(no_gt, 1) == suggested
    assert {s.id: s.suggested_sketch_frames for s in list_objects(no_gt)}[1] == suggested


def test_cli_objects_json_and_table(gt_scene_dir, capsys):
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir), "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    rows = listing["objects"]
    assert set(listing["up"]) == {"up", "floor", "method", "confidence"}
    assert [r["id"] for r in rows] == [1, 2] and set(rows[0]) >= {"id", "label", "frames", "visible_px", "occlusion",
                                                                  "rule", "suggested_sketch_frames"}
    assert [r["rule"] for r in rows] == ["release", "release"] and rows[0]["suggested_sketch_frames"]
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir), "--json", "--min-pixels", "200000",
                 "--set", "selection.relative=false"]) == 0
    assert [r["rule"] for r in json.loads(capsys.readouterr().out)["objects"]] == [None, None]
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir), "--json", "--min-frames", "24"]) == 0
    assert [r["rule"] for r in json.loads(capsys.readouterr().out)["objects"]] == ["release", "relative"]
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir), "--set", "inpaint.seed=1"]) == 2
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir)]) == 0
    table = capsys.readouterr().out
    assert "office chair" in table and "coffee table" in table
    assert main(["--progress", "quiet", "objects", str(gt_scene_dir / "missing")]) == 2


def test_readers_and_selection_import_without_torch():
    """Blender's Python imports these modules: they must not pull in torch (or tqdm)."""
    import subprocess
    import sys
    code = ("import sys, o2recon_core.scan, o2recon_core.objects, o2recon_core.scan.groundtruth; "
            "bad = {'torch', 'tqdm', 'scipy'} & set(sys.modules); assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_generated_scene_agrees_with_its_metadata(small_scene):
    """On the shared generated scene (noisy sensor, skipped poses) labels and occlusion match what
    the generator recorded, and usable objects' boxes sit on their true boxes."""
    scene = open_scene(small_scene)
    scene_meta = json.loads((small_scene / "scene_meta.json").read_text())
    meta = {o["id"]: o for o in scene_meta["objects"]}
    assert sorted(scene.skipped) == scene_meta["settings"]["invalid_pose_frames"]
    summaries = list_objects(scene)
    assert {s.id for s in summaries} == set(meta)
    for s in summaries:
        assert s.label == meta[s.id]["label"]
        assert s.occlusion == pytest.approx(meta[s.id]["occlusion"], abs=0.03)
    usable = [s for s in summaries if s.usable]
    assert usable
    best = max(usable, key=lambda s: s.visible_px)
    views = load_object_views(scene, best.id)
    lo, hi = np.asarray(meta[best.id]["world_box"])
    assert np.all(views.center > lo) and np.all(views.center < hi)
    assert views.scale <= np.linalg.norm(hi - lo) / 2 * 1.05


def test_a_bad_frame_stops_the_survey_with_its_name(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=20)
    scene = open_scene(root)
    (root / "instance-filt" / "3.png").write_bytes(b"broken")  # after open, which would skip it
    with pytest.raises(ScanError, match=r"instance-filt/3\.png: not a readable image"):
        list_objects(scene)


def test_flying_depth_becomes_invalid_inside_the_mask_and_beside_it(tmp_path):
    from PIL import Image
    root = write_export_scene(tmp_path / "s", n_frames=6, spheres=SPHERES[:1])
    selection = ObjectSelection(min_views=6)
    before = load_object_views(open_scene(root), 1, selection)
    depth = np.asarray(Image.open(root / "depth" / "0.png")).copy()
    v, u = DEPTH_K.height // 2, DEPTH_K.width // 2  # the sphere's centre pixel
    depth[v, u] = depth[v, u] + 900  # 0.9 m behind the surface around it
    rim = int(np.flatnonzero(depth[v])[-1])  # the sphere's last pixel on that row; nothing beyond it
    depth[v, rim + 1] = depth[v, rim] + 500  # a flying pixel outside the silhouette
    Image.fromarray(depth).save(root / "depth" / "0.png")
    views = load_object_views(open_scene(root), 1, selection)
    i = views.frame_ids.index(0)
    assert views.visible_masks[i, v, u] and before.depths[i, v, u] > 0 and views.depths[i, v, u] == 0
    assert not views.visible_masks[i, v, rim + 1] and views.depths[i, v, rim + 1] == 0
    # only that pixel is new inside the mask (its neighbours are in front of it); rims were already dropped
    assert views.info["flying_depth_px"] == before.info["flying_depth_px"] + 1
    np.testing.assert_allclose(views.center, before.center, atol=1e-3)
    unfiltered = load_object_views(open_scene(root), 1, ObjectSelection(min_views=6, edge_jump=0.0))
    assert unfiltered.depths[i, v, u] > 0 and unfiltered.depths[i, v, rim + 1] > 0
