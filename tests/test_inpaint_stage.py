"""The in-painting stage end to end on an analytic scene of boxes (ray-cast through camera.py).

A box object stands behind a low wall; cameras circle in front, so the wall hides the object's
lower part in most frames. The scene is small (80x60 px, 14 frames) to keep the test fast.
"""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.inpaint import InpaintConfig, load_sketches, run_inpaint_stage, simulate_sketches
from o2recon_core.inpaint.trim import trim_sketches
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.scan.seen_through import gather_seen_through
from o2recon_core.views import ObjectViews
from sketch_helpers import most_hidden_frames

K = Intrinsics(70.0, 70.0, 39.5, 29.5, 80, 60)
# (min corner, max corner, colour): object first
BOXES = [
    (np.array([-0.3, -0.3, 0.0]), np.array([0.3, 0.3, 0.8]), (180, 60, 40)),  # the object
    (np.array([-0.9, -1.0, 0.0]), np.array([0.9, -0.8, 0.45]), (60, 120, 200)),  # low wall in front
    (np.array([-4.0, -4.0, -0.1]), np.array([4.0, 4.0, 0.0]), (120, 120, 110)),  # floor
    (np.array([-4.0, 1.6, 0.0]), np.array([4.0, 1.8, 3.0]), (200, 200, 190)),  # back wall
]


def _ray_box(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((tf >= tn) & (tf > 0), np.maximum(tn, 0), np.inf)


def render(pose: np.ndarray, k: Intrinsics = K):
    u, v = camera.pixel_grid(k.width, k.height)
    o, d = camera.camera_rays(k, pose, u.ravel(), v.ravel())
    t = np.stack([_ray_box(o, d, lo, hi) for lo, hi, _ in BOXES])
    nearest = np.argmin(t, axis=0)
    tmin = t[nearest, np.arange(t.shape[1])]
    depth = np.where(np.isfinite(tmin), tmin * camera.ray_z_scale(d, pose), 0).reshape(k.height, k.width)
    hit = np.isfinite(tmin)  # rays that miss everything: black, no depth, like a real sensor
    color = np.where(hit[:, None], np.array([c for _, _, c in BOXES], np.uint8)[nearest], 0)
    color = color.astype(np.uint8).reshape(k.height, k.width, 3)
    visible = (hit & (nearest == 0)).reshape(k.height, k.width)
    amodal = np.isfinite(t[0]).reshape(k.height, k.width)
    return color, depth.astype(np.float32), visible, amodal


def make_views(n: int = 14, k: Intrinsics = K):
    poses, colors, depths, visible, amodal = [], [], [], [], []
    for a in np.linspace(-75, 75, n):
        r = np.radians(a)
        eye = np.array([3.2 * np.sin(r), -3.2 * np.cos(r), 1.0])
        pose = camera.look_at(eye, [0.0, 0.0, 0.45])
        c, d, vm, am = render(pose, k)
        poses.append(pose), colors.append(c), depths.append(d), visible.append(vm), amodal.append(am)
    vis = np.array(visible)
    views = ObjectViews(object_id=1, label="armchair", scene_path="analytic", frame_ids=list(range(0, 10 * n, 10)),
                        intrinsics=k, poses=np.array(poses), colors=np.array(colors), depths=np.array(depths),
                        visible_masks=vis, updated_masks=vis.copy(), center=np.array([0, 0, 0.4]), scale=0.6)
    return views, np.array(amodal)


@pytest.fixture(scope="module")
def scene():
    return make_views()


def simulate(views: ObjectViews, amodal: np.ndarray, seed: int) -> dict[int, np.ndarray]:
    return simulate_sketches(views, amodal, most_hidden_frames(views, amodal), seed)


def test_simulated_sketches_cover_the_hidden_part_of_their_frames(scene):
    views, amodal = scene
    frames = most_hidden_frames(views, amodal)
    sketches = simulate(views, amodal, 0)
    assert list(sketches) == frames and len(frames) == 2
    for frame, sketch in sketches.items():
        i = views.frame_ids.index(frame)
        h = amodal[i] & ~views.visible_masks[i]
        assert (sketch & h).sum() >= 0.8 * h.sum()  # loose but mostly covering
        assert (sketch & ~amodal[i]).any()  # and imprecise: it spills over the edges
    assert simulate(views, amodal, 0).keys() == sketches.keys()
    for a, b in zip(simulate(views, amodal, 0).values(), sketches.values()):
        np.testing.assert_array_equal(a, b)  # seeded
    unhidden = amodal & views.visible_masks  # nothing hidden: nothing to sketch
    assert simulate_sketches(views, unhidden, frames, 0) == {}


def test_full_stage_improves_unsketched_masks_and_writes_the_work_folder(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 0)
    out = run_inpaint_stage(views, sketches, tmp_path, InpaintConfig(), amodal=amodal)
    report = json.loads((tmp_path / "inpaint" / "report.json").read_text())
    mean = report["iou"]["mean_unsketched"]
    assert mean["updated"] > mean["visible"] + 0.02, mean
    occluded = [v for v in report["iou"]["frames"].values() if not v["sketched"] and v["visible"] < 0.9]
    assert len(occluded) >= 4
    gain = np.mean([v["updated"] - v["visible"] for v in occluded])
    assert gain > 0.1, occluded  # where the wall hides the object, projection recovers most of it
    assert report["backend"] == "classical" and report["variant"] == "v3"
    assert set(report["timings_s"]) >= {"depth_inpainting", "mask_projection", "color_inpainting"}
    assert (out.updated_masks >= views.visible_masks).all()
    assert out.info["stage"] == "inpaint" and out.info["inpaint"]["backend"] == "classical"
    changed = (out.colors != views.colors).any(axis=3)
    assert not changed[views.visible_masks].any()  # observed colours are never overwritten
    assert changed.any() and (changed <= out.updated_masks).all()
    loaded = ObjectViews.load(tmp_path)
    np.testing.assert_array_equal(loaded.updated_masks, out.updated_masks)
    # a z-depth fill's depth is untrusted and not kept; the level range's feeds the normal prior
    assert (report["depth_fill"]["chosen"] == "upright") == (loaded.inpainted_depths is not None), report["depth_fill"]
    for sub in ("sketches", "depth"):
        assert sorted(int(p.stem) for p in (tmp_path / "inpaint" / sub).glob("*.png")) == sorted(sketches)
    assert len(list((tmp_path / "inpaint" / "updated").glob("*.png"))) == len(views)
    depth_mm = np.asarray(Image.open(tmp_path / "inpaint" / "depth" / f"{min(sketches)}.png"))
    assert depth_mm.dtype == np.uint16 and depth_mm.max() > 2000
    sheet = Image.open(tmp_path / "inpaint" / "contact_sheet.png")
    assert sheet.width >= 4 * 160


def test_ablation_variants(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 0)
    v1 = run_inpaint_stage(views, sketches, tmp_path / "v1", InpaintConfig(project_masks=False), amodal=amodal)
    np.testing.assert_array_equal(v1.updated_masks, views.visible_masks)
    np.testing.assert_array_equal(v1.colors, views.colors)
    assert v1.info["inpaint"]["variant"] == "v1"
    v2 = run_inpaint_stage(views, sketches, tmp_path / "v2", InpaintConfig(inpaint_color=False), amodal=amodal)
    np.testing.assert_array_equal(v2.colors, views.colors)
    i = next(i for i, f in enumerate(views.frame_ids) if f not in sketches and v2.updated_masks[i].sum()
             > views.visible_masks[i].sum())
    projected = np.asarray(Image.open(tmp_path / "v2" / "inpaint" / "masks" / f"{views.frame_ids[i]}.png")) > 0
    np.testing.assert_array_equal(v2.updated_masks[i], views.visible_masks[i] | projected)


def test_free_space_check_helps(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 1)
    means = {}
    for check in (True, False):
        run_inpaint_stage(views, sketches, tmp_path / str(check), InpaintConfig(free_space_check=check), amodal=amodal)
        report = json.loads((tmp_path / str(check) / "inpaint" / "report.json").read_text())
        means[check] = report["iou"]["mean_unsketched"]["updated"]
    assert means[True] > means[False], means


def test_sketch_consensus_trims_spill_and_helps(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 1)
    ious, spill, dropped = {}, {}, {}
    for consensus in (True, False):
        work = tmp_path / str(consensus)
        # the sketch as painted (no trim): what consensus judges is its spill
        out = run_inpaint_stage(views, sketches, work, InpaintConfig(sketch_consensus=consensus, sketch_trim=0.0),
                                amodal=amodal)
        report = json.loads((work / "inpaint" / "report.json").read_text())
        ious[consensus] = report["iou"]["mean_unsketched"]["updated"]
        dropped[consensus] = [d.get("consensus_dropped") for d in report["depth_inpainting"].values()]
        spill[consensus] = sum(int((out.updated_masks[views.frame_ids.index(f)] & ~amodal[views.frame_ids.index(f)]).sum())
                               for f in sketches)
    assert spill[True] < spill[False], spill  # the sketched frames lose spill ...
    assert ious[True] > ious[False], ious  # ... and so do the masks projected from them
    assert sum(dropped[True]) > 0 and dropped[False] == [None, None], dropped  # reported when it ran


def test_sketch_trim_takes_the_brush_spill_off_and_writes_the_sketch_as_painted(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 1)
    spill, kept = {}, {}
    for trim in (0.0, 0.025):  # the fixed rule: on this 80 px scene all the spill lies within the edge allowance
        work = tmp_path / str(trim)
        out = run_inpaint_stage(views, sketches, work, InpaintConfig(sketch_trim=trim, sketch_trim_rule="fixed"),
                                amodal=amodal)
        idx = [views.frame_ids.index(f) for f in sketches]
        spill[trim] = sum(int((out.updated_masks[i] & ~amodal[i]).sum()) for i in idx)
        kept[trim] = sum(int((out.updated_masks[i] & amodal[i]).sum()) for i in idx)
        for f in sketches:  # the user's sketch is written back untouched, so a re-run reads the same
            written = np.asarray(Image.open(work / "inpaint" / "sketches" / f"{f}.png")) > 0
            assert (written == sketches[f]).all()
        report = json.loads((work / "inpaint" / "report.json").read_text())
        assert report["sketch_trim"]["rule"] == "fixed" and report["sketch_trim"]["radius_px"] == round(trim * K.width)
    assert spill[0.025] < spill[0.0], spill
    assert kept[0.025] > 0.8 * kept[0.0], kept  # the object itself stays
    with pytest.raises(ConfigError, match="sketch_trim"):
        InpaintConfig(sketch_trim=0.7).validate()
    with pytest.raises(ConfigError, match="sketch_trim_rule"):
        InpaintConfig(sketch_trim_rule="erode").validate()
    InpaintConfig(sketch_trim_rule="fixed").validate()


@pytest.fixture(scope="module")
def scene_320():
    """The scene at 320x240: a tidy sketch's spill reaches past the silhouette's edge pixels."""
    return make_views(k=Intrinsics(280.0, 280.0, 159.5, 119.5, 320, 240))


def test_spill_trim_keeps_an_exact_sketch_and_takes_a_tidy_ones_spill(scene_320):
    """The default trim takes only what the frame shows is background behind the object, and as much
    again off the outline: an exact sketch keeps every pixel (the fixed trim eats a good part of the
    box's hidden part here), a tidy one loses most of its spill past the amodal outline."""
    views, amodal = scene_320
    width = views.intrinsics.width
    frames = most_hidden_frames(views, amodal)
    index = {f: views.frame_ids.index(f) for f in frames}
    hidden = {f: amodal[i] & ~views.visible_masks[i] for f, i in index.items()}
    exact = simulate_sketches(views, amodal, frames, 0, "exact")
    spill_rule = trim_sketches(views, exact, "spill", 0.03, 0.05)
    fixed = trim_sketches(views, exact, "fixed", 0.03, 0.05)
    assert spill_rule.radius_px == 0 and spill_rule.background_px == {f: 0 for f in frames}
    for f in frames:
        assert (spill_rule.sketches[f] & hidden[f]).sum() >= 0.98 * hidden[f].sum()
        assert (fixed.sketches[f] & hidden[f]).sum() < 0.7 * hidden[f].sum()
    outside = {"painted": 0, "trimmed": 0}
    kept = []
    for seed in range(4):
        tidy = simulate(views, amodal, seed)
        trimmed = trim_sketches(views, tidy, "spill", 0.03, 0.05)
        assert 0 < trimmed.radius_px <= round(0.03 * width) and sum(trimmed.background_px.values()) > 0
        for f, i in index.items():
            outside["painted"] += int((tidy[f] & ~amodal[i]).sum())
            outside["trimmed"] += int((trimmed.sketches[f] & ~amodal[i]).sum())
            kept.append((trimmed.sketches[f] & hidden[f]).sum() / hidden[f].sum())
            assert not (trimmed.sketches[f] & ~tidy[f]).any()  # a trim only takes away
    assert outside["trimmed"] < 0.3 * outside["painted"], outside
    assert np.mean(kept) > 0.75, kept


def _object_depth(pose: np.ndarray) -> np.ndarray:
    """z-depth of the object box alone (what in-painting should recover behind the wall)."""
    u, v = camera.pixel_grid(K.width, K.height)
    o, d = camera.camera_rays(K, pose, u.ravel(), v.ravel())
    t = _ray_box(o, d, *BOXES[0][:2])
    return np.where(np.isfinite(t), t * camera.ray_z_scale(d, pose), 0).reshape(K.height, K.width)


def test_upright_depth_fill_keeps_the_hidden_front_vertical(scene, tmp_path):
    views, amodal = scene
    sketches = simulate(views, amodal, 0)
    errors = {}
    for fill in ("depth", "upright"):
        run_inpaint_stage(views, sketches, tmp_path / fill, InpaintConfig(depth_fill=fill), amodal=amodal)
        errs = []
        for frame in sketches:
            i = views.frame_ids.index(frame)
            mm = np.asarray(Image.open(tmp_path / fill / "inpaint" / "depth" / f"{frame}.png")) / 1000.0
            truth = _object_depth(views.poses[i])
            hidden = sketches[frame] & ~views.visible_masks[i] & (truth > 0) & (mm > 0)
            errs.append(np.abs(mm - truth)[hidden])
        errors[fill] = float(np.median(np.concatenate(errs)))
    # the wall hides the box's lower front: a z-depth fill continues the visible top's depth,
    # which is too near for a camera that looks down on it; the level-range fill is not
    assert errors["upright"] < 0.8 * errors["depth"], errors
    out = ObjectViews.load(tmp_path / "upright")  # its estimate behind the added pixels feeds the normal prior
    added = out.updated_masks & ~views.visible_masks
    hidden_depth = out.inpainted_depths
    assert (hidden_depth[~added] == 0).all() and (hidden_depth[added] > 0).mean() > 0.5
    assert 0.3 < np.median(hidden_depth[hidden_depth > 0]) < 10.0  # metres, a room's distances
    with pytest.raises(ConfigError):
        InpaintConfig(depth_fill="flat").validate()


def test_load_sketches_reads_pngs_and_names_bad_files(scene, tmp_path):
    views, _ = scene
    grid = views.intrinsics
    painted = np.zeros((grid.height, grid.width, 4), np.uint8)
    painted[10:20, 30:40] = (255, 255, 255, 255)
    Image.fromarray(painted).save(tmp_path / "10.png")
    colour_k = grid.scaled(160, 120)
    big = np.zeros((120, 160), np.uint8)
    big[40:60, 60:80] = 255
    Image.fromarray(big).save(tmp_path / "20.png")
    sketches = load_sketches(tmp_path, views.frame_ids, grid, colour_k)
    assert sorted(sketches) == [10, 20]
    assert sketches[10].sum() == 100 and sketches[10][15, 35]
    assert sketches[20][25, 35] and sketches[20].sum() == 100
    with pytest.raises(O2ReconError, match="20.png.*expected 80x60"):
        load_sketches(tmp_path, views.frame_ids, grid)
    # an interrupted save's leftovers (fileio's and the add-on's temporary names) are no sketches
    (tmp_path / ".30.png.k2j1x.tmp.png").write_bytes(b"half a PNG")
    (tmp_path / ".40.812.tmp.png").write_bytes(b"")
    assert sorted(load_sketches(tmp_path, views.frame_ids, grid, colour_k)) == [10, 20]
    Image.fromarray(big).save(tmp_path / "7.png")
    with pytest.raises(O2ReconError, match="7.png: frame 7 is not one of"):
        load_sketches(tmp_path, views.frame_ids, grid, colour_k)
    (tmp_path / "seven.png").write_bytes(b"")
    with pytest.raises(O2ReconError, match="seven.png: sketch files are named by frame id"):
        load_sketches(tmp_path, views.frame_ids, grid, colour_k)


def test_floor_is_found_and_stops_sketch_spill_below_the_object(scene, tmp_path):
    from o2recon_core.inpaint.floor import estimate_floor
    views, amodal = scene
    assert abs(estimate_floor(views)) < 0.02  # the floor box's top is z = 0
    level = camera.look_at([0.0, -3.0, 1.5], [0.0, 0.0, 1.5])  # facing a wall: heights spread evenly
    roll = np.radians(30)  # rolled, so that no image row sits at one height
    level[:3, :3] = level[:3, :3] @ np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0],
                                              [0, 0, 1]])
    wall_only = dataclasses.replace(views, poses=np.array([level] * len(views)),
                                    depths=np.full_like(views.depths, 3.0))
    assert estimate_floor(wall_only) is None
    sketches = simulate(views, amodal, 0)
    means = {}
    for check in (True, False):  # on the sketch as painted (no trim): its spill below the base is the test
        run_inpaint_stage(views, sketches, tmp_path / str(check), InpaintConfig(floor_check=check, sketch_trim=0.0),
                          amodal=amodal)
        report = json.loads((tmp_path / str(check) / "inpaint" / "report.json").read_text())
        means[check] = report["iou"]["mean_unsketched"]["updated"]
        assert (report["floor"] is not None) == check
    assert means[True] > means[False], means


def test_a_turned_world_in_paints_the_same_masks_when_the_views_know_its_up(scene, tmp_path):
    """Floor check, surface check and level-range fill measure heights along the views' up: the
    scene turned y-up (poses only; the images are the same) gives the same masks; told nothing
    (z-up assumed), the floor test is lost."""
    from o2recon_core.synth.rotate import y_up_with_yaw

    views, amodal = scene
    T = y_up_with_yaw(30.0)
    sketches = simulate_sketches(views, amodal, most_hidden_frames(views, amodal), seed=0)
    config = InpaintConfig(depth_fill="upright")
    plain = run_inpaint_stage(views, sketches, tmp_path / "z", config, amodal=amodal)
    turned_poses = np.einsum("ij,njk->nik", T, views.poses)
    for info, same in (({"up": list(T[:3, 2])}, True), ({}, False)):
        turned = dataclasses.replace(views, poses=turned_poses, center=T[:3, :3] @ views.center, info=info)
        out = run_inpaint_stage(turned, sketches, tmp_path / str(same), config, amodal=amodal)
        report = json.loads((tmp_path / str(same) / "inpaint" / "report.json").read_text())
        if same:
            np.testing.assert_array_equal(out.updated_masks, plain.updated_masks)
            assert report["floor"] == pytest.approx(0.0, abs=0.02) and report["up"] == pytest.approx([0, 1, 0])
        else:
            assert report["floor"] is None  # along z, the turned floor is a wall


def test_no_sketch_keeps_the_visible_masks_and_still_reports(scene, tmp_path):
    views, amodal = scene
    out = run_inpaint_stage(views, {}, tmp_path, InpaintConfig(), amodal=amodal)
    np.testing.assert_array_equal(out.updated_masks, views.visible_masks)
    report = json.loads((tmp_path / "inpaint" / "report.json").read_text())
    assert report["backend"] == "none" and report["sketched_frames"] == []


def test_sketched_points_the_scan_saw_through_are_not_projected(scene, tmp_path):
    """A rough sketch spills past the box; frames from behind the box (in front of the back wall, not among its views) see
    through where that spill lands. Their evidence keeps the spill out of the other frames'
    masks, and the sketch itself stays in its own frame."""
    views, amodal = scene
    sketches = simulate_sketches(views, amodal, most_hidden_frames(views, amodal), 0, level="rough")
    behind = [camera.look_at([1.4 * np.sin(np.radians(a)), 1.4 * np.cos(np.radians(a)), 1.6], [0.0, 0.0, 0.3])
              for a in np.linspace(-70, 70, 8)]
    depths = {f: render(pose)[1] for f, pose in enumerate(behind)}
    seen = gather_seen_through(sorted(depths), depths.__getitem__, dict(enumerate(behind)), K)
    with_scan = dataclasses.replace(views, seen_through=seen)
    # the sketch as painted (no trim), so that its spill reaches where the scan saw through
    on = run_inpaint_stage(with_scan, sketches, tmp_path / "on", InpaintConfig(sketch_trim=0.0))
    off = run_inpaint_stage(with_scan, sketches, tmp_path / "off", InpaintConfig(scan_free_space=False, sketch_trim=0.0))
    report = json.loads((tmp_path / "on" / "inpaint" / "report.json").read_text())
    assert sum(d["seen_through_px"] for d in report["depth_inpainting"].values()) > 0
    targets = [i for i, f in enumerate(views.frame_ids) if f not in sketches]
    spill_on = sum(int((on.updated_masks[i] & ~amodal[i]).sum()) for i in targets)
    spill_off = sum(int((off.updated_masks[i] & ~amodal[i]).sum()) for i in targets)
    hit_on = sum(int((on.updated_masks[i] & amodal[i]).sum()) for i in targets)
    hit_off = sum(int((off.updated_masks[i] & amodal[i]).sum()) for i in targets)
    assert spill_on < 0.9 * spill_off, (spill_on, spill_off, hit_on, hit_off)
    assert hit_on > 0.97 * hit_off, (hit_on, hit_off)  # the box's own hidden part still projects
    for f in sketches:
        i = views.frame_ids.index(f)
        np.testing.assert_array_equal(on.updated_masks[i], off.updated_masks[i])
