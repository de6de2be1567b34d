"""The Blender add-on, enabled for real through a user extension repository (bpy module, headless).

One module-scoped add-on and one imported scan are shared by the tests (bpy startup and the
import are the slow parts). Completion runs against a fake core interpreter the test writes
(progress lines, a result, an error, a slow run to cancel); the real core's completion is in
test_blender_run.py.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

bpy = pytest.importorskip("bpy")
import mathutils  # noqa: E402  (after bpy)
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402

from o2recon_core.camera import project, unproject  # noqa: E402
from o2recon_core.contract import checkpoint_path  # noqa: E402
from o2recon_core.errors import O2ReconError  # noqa: E402
from o2recon_core.inpaint.sketch import load_sketches  # noqa: E402
from o2recon_core.objects import list_objects, load_object_views, suggest_sketch_frames  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402
from o2recon_blender.io import staging  # noqa: E402
from o2recon_blender.io.ply import read_ply  # noqa: E402
from o2recon_blender.io.survey import context_cloud, spread  # noqa: E402
from room_fixture import floor_grid, standing_box, write_mesh_ply, write_room  # noqa: E402

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[1]
REPO_MODULE = "o2r_test"
ADDON = f"bl_ext.{REPO_MODULE}.o2recon"

FAKE_CORE = textwrap.dedent('''\
    """Stands in for `python -m o2recon_core --progress json run ...`, `run-scene --sketch DIR` and
    `room --run-scene WORK` (any other use, such as the import's `objects` listing: the real Python). Like the core's trainer, SIGTERM makes it save a checkpoint (after FAKE_CORE_STOP_S) and exit,
    and `--resume` continues from that checkpoint."""
    import json, os, signal, sys, time
    from o2recon_core.contract import FINISHED, STARTED, ObjectEvent

    def write_mesh(work):
        os.makedirs(work, exist_ok=True)
        center = [1.0, 2.0, 0.5]
        verts = [(center[0] + dx, center[1] + dy, center[2] + dz) for dx, dy, dz in
                 [(0.2, 0, 0), (-0.2, 0, 0), (0, 0.2, 0), (0, -0.2, 0), (0, 0, 0.2), (0, 0, -0.2)]]
        faces = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
        with open(os.path.join(work, "mesh.ply"), "w") as fh:
            fh.write("ply\\nformat ascii 1.0\\nelement vertex 6\\nproperty float x\\nproperty float y\\n"
                     "property float z\\nproperty uchar red\\nproperty uchar green\\nproperty uchar blue\\n"
                     "element face 8\\nproperty list uchar int vertex_indices\\nend_header\\n")
            fh.writelines(f"{x} {y} {z} 200 100 50\\n" for x, y, z in verts)
            fh.writelines(f"3 {a} {b} {c}\\n" for a, b, c in faces)
        return os.path.join(work, "mesh.ply")

    emit = lambda **e: print(json.dumps(e), flush=True)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    if "run-scene" in sys.argv[1:]:  # the sketched objects, one after another; finished ones skipped
        args = sys.argv[sys.argv.index("run-scene") + 1:]
        opt = lambda name, default=None: args[args.index(name) + 1] if name in args else default
        work, root, steps = opt("--work"), opt("--sketch"), int(opt("--iters", "5"))
        ids = sorted(int(n) for n in os.listdir(root) if n.isdigit())
        lines = []
        for i, oid in enumerate(ids):
            owork = os.path.join(work, f"object-{oid}")
            result = os.path.join(owork, "result.json")
            if not (os.path.exists(result) and json.load(open(result))["status"] == "ok"):
                emit(**ObjectEvent(STARTED, oid, "fake", 0.5).to_json(), message=f"object {oid}: starting")
                for step in range(1, steps + 1):
                    if stop:
                        break
                    emit(event="progress", stage="train", step=step, total=steps, losses={"total": 1.0 / step})
                    time.sleep(float(os.environ.get("FAKE_CORE_STEP_S", "0.01")))
                os.makedirs(owork, exist_ok=True)
                done = {"status": "interrupted"} if stop else {"status": "ok", "summary": {"mesh": write_mesh(owork)}}
                with open(result, "w") as fh:
                    json.dump(done, fh)
                emit(**ObjectEvent(FINISHED, oid, "fake", 0.5, done["status"]).to_json(), message=f"object {oid} ended")
                emit(event="progress", stage="scene", step=i + 1, total=len(ids))
            if stop:
                emit(event="error", message="interrupted")
                sys.exit(130)
            lines.append({"id": oid, "status": "ok"})
        emit(event="result", objects=lines)
        sys.exit(0)
    if "room" in sys.argv[1:]:  # the room of run-scene's meshes on a floor grid (tests/room_fixture.py)
        args = sys.argv[sys.argv.index("room") + 1:]
        opt = lambda name, default=None: args[args.index(name) + 1] if name in args else default
        sys.path.insert(0, os.environ["FAKE_CORE_TESTS"])
        import pathlib, trimesh
        from room_fixture import floor_grid, write_room
        work, objects = opt("--run-scene"), []
        for name in sorted(os.listdir(work)):
            if name.startswith("object-") and os.path.exists(os.path.join(work, name, "mesh.ply")):
                mesh = trimesh.load(os.path.join(work, name, "mesh.ply"), process=False)
                objects.append({"id": int(name[7:]), "label": "fake", "source": "completed", "mesh": mesh})
        write_room(pathlib.Path(opt("--out")), floor_grid(), objects, scene=args[0])
        emit(event="log", message=f"{len(objects)} object(s) and the background")
        emit(event="result", room=opt("--out"))
        sys.exit(0)
    if "run" not in sys.argv[1:]:
        os.execv(sys.executable, [sys.executable] + sys.argv[1:])
    args = sys.argv[sys.argv.index("run") + 1:]
    opt = lambda name, default=None: args[args.index(name) + 1] if name in args else default
    work, oid, steps = opt("--work"), int(opt("--object")), int(opt("--iters", "5"))
    if oid == 999:
        emit(event="error", message="object 999: not in this scan (fake core)")
        sys.exit(2)
    checkpoint = os.path.join(work, "train", "checkpoint.pt")
    start = int(open(checkpoint).read()) if "--resume" in args and os.path.exists(checkpoint) else 0
    for step in range(start + 1, steps + 1):
        if stop:
            time.sleep(float(os.environ.get("FAKE_CORE_STOP_S", "0")))
            os.makedirs(os.path.dirname(checkpoint), exist_ok=True)
            with open(checkpoint, "w") as fh:
                fh.write(str(step - 1))
            emit(event="log", message=f"stopped at iteration {step - 1}")
            sys.exit(130)
        emit(event="progress", stage="train", step=step, total=steps, losses={"total": 1.0 / step}, eta_s=0.1)
        time.sleep(float(os.environ.get("FAKE_CORE_STEP_S", "0.01")))
    write_mesh(work)
    with open(os.path.join(work, "views.json"), "w") as fh:  # the visible part's centre, not the mesh's
        json.dump({"object_id": oid, "center": [1.0, 2.0, 0.35], "scale": 0.3, "resumed_from": start}, fh)
    emit(event="result", mesh=os.path.join(work, "mesh.ply"))
''')


@pytest.fixture(scope="module")
def addon(tmp_path_factory: pytest.TempPathFactory):
    """The extension enabled from a user repository whose package folder is this checkout."""
    import addon_utils

    repo_dir = tmp_path_factory.mktemp("extensions")
    (repo_dir / "o2recon").symlink_to(REPO, target_is_directory=True)
    prefs = bpy.context.preferences
    repo = prefs.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(repo_dir),
                                      source="USER")
    addon_utils.enable(ADDON, default_set=True)
    fake = tmp_path_factory.mktemp("fakecore") / "python"
    fake.write_text(f"#!{sys.executable}\n" + FAKE_CORE)
    fake.chmod(0o755)
    work = tmp_path_factory.mktemp("work")
    addon_prefs = prefs.addons[ADDON].preferences
    addon_prefs.work_dir = str(work)
    addon_prefs.python_path = str(fake)
    mod = lambda name: importlib.import_module(f"{ADDON}.o2recon_blender.blender.{name}")  # noqa: E731
    yield SimpleNamespace(work=work, fake=fake, import_scan=mod("import_scan"), paint=mod("paint"),
                          complete=mod("complete"), place=mod("place"), preferences=mod("preferences"))
    if addon_utils.check(ADDON)[1]:
        addon_utils.disable(ADDON, default_set=True)
    prefs.extensions.repos.remove(repo)


@pytest.fixture(scope="module")
def scan(addon, small_scene: Path):
    bpy.ops.wm.read_homefile(use_empty=True)  # keeps the add-on enabled
    coll = addon.import_scan.import_scan(bpy.context, small_scene, frame_step=4)
    return SimpleNamespace(coll=coll, scene=open_scene(small_scene), state=bpy.context.scene.o2recon)


def _usable(scan) -> int:
    return next(o.object_id for o in scan.state.objects if o.usable and o.frames >= 10)


def test_extension_registers_operators_preferences_and_menu(addon):
    assert hasattr(bpy.types.Scene, "o2recon")
    for op in ("complete", "cancel", "sketch_open", "sketch_save", "list_frames", "toggle_points"):
        assert hasattr(bpy.ops.o2recon, op)
    assert bpy.ops.import_scene.o2recon_scan.get_rna_type().name == "Import ScanNet Scan"
    assert bpy.ops.import_scene.o2recon_room.get_rna_type().name == "Import Room Meshes"
    prefs = bpy.context.preferences.addons[ADDON].preferences
    assert prefs.device == "cpu"
    assert addon.preferences.settings(bpy.context).work_dir == addon.work


def test_cameras_reproduce_the_scan_projection(scan):
    K = scan.scene.color_intrinsics
    render = bpy.context.scene.render
    assert (render.resolution_x, render.resolution_y) == (K.width, K.height)
    cams = [o for o in scan.coll.all_objects if o.type == "CAMERA"]
    assert [c["o2r_frame"] for c in cams] == scan.scene.frame_ids[::4]
    rng = np.random.default_rng(1)
    worst = 0.0
    for cam in cams:
        fid = cam["o2r_frame"]
        pose = scan.scene.poses[fid]
        assert cam.data.background_images[0].image is not None
        uv = rng.uniform([0, 0], [K.width, K.height], (50, 2))
        pts = unproject(uv[:, 0], uv[:, 1], rng.uniform(0.5, 5.0, 50), K, pose)
        expected, z = project(pts, K, pose)
        got = np.array([tuple(world_to_camera_view(bpy.context.scene, cam, mathutils.Vector(p))) for p in pts])
        pixels = np.stack([got[:, 0] * K.width - 0.5, (1.0 - got[:, 1]) * K.height - 0.5], axis=1)
        worst = max(worst, float(np.abs(pixels - expected).max()))
        np.testing.assert_allclose(got[:, 2], z, rtol=1e-4)
    assert worst < 0.5, f"Blender camera is {worst:.3f} px off camera.project"


def test_sens_import_packs_the_colour_frames(addon, small_scene: Path, tmp_path: Path):
    """A .sens has no colour files to point at: the camera backgrounds are packed images."""
    import zipfile

    from o2recon_core.scan import write_sens
    from o2recon_core.scan.sens import label_zip_paths

    src = open_scene(small_scene)
    fids = src.frame_ids[:3]
    sens = tmp_path / "scan.sens"
    write_sens(sens, src.color_intrinsics, src.depth_intrinsics,
               [(src.color(f), src.source.read_depth(f), src.poses[f]) for f in fids])
    for zip_path, kind in zip(label_zip_paths(sens), ("instance-filt", "label-filt")):
        with zipfile.ZipFile(zip_path, "w") as z:  # .sens frames are numbered from 0
            for i, f in enumerate(fids):
                z.write(small_scene / kind / f"{f}.png", f"{kind}/{i}.png")
    scene = bpy.data.scenes.new("sens")
    with bpy.context.temp_override(scene=scene):
        coll = addon.import_scan.import_scan(bpy.context, sens, frame_step=1, cloud_frames=2)
    cams = [o for o in coll.all_objects if o.type == "CAMERA"]
    assert len(cams) == 3 and len(scene.o2recon.points.data.vertices) > 100 and len(scene.o2recon.objects) > 0
    image = cams[0].data.background_images[0].image
    assert image.packed_file is not None and tuple(image.size) == (src.color_intrinsics.width,
                                                                     src.color_intrinsics.height)
    bpy.data.scenes.remove(scene)


@pytest.mark.parametrize("fx, fy", [(500.0, 540.0), (560.0, 500.0)])
def test_camera_conversion_with_unequal_focal_lengths(addon, fx: float, fy: float):
    from o2recon_core.camera import Intrinsics, look_at

    convert = importlib.import_module(f"{ADDON}.o2recon_blender.blender.convert")
    scene = bpy.data.scenes.new("fx-fy")
    K = Intrinsics(fx, fy, 300.2, 250.7, 640, 480)
    pose = look_at(np.array([1.0, -2.0, 1.5]), np.array([0.2, 0.1, 0.6]))
    cam = bpy.data.objects.new("fx-fy", bpy.data.cameras.new("fx-fy"))
    scene.collection.objects.link(cam)
    convert.apply_intrinsics(cam.data, scene.render, K)
    convert.apply_pose(cam, pose)
    np.testing.assert_allclose(convert.opencv_pose(cam), pose, atol=1e-6)
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [640, 480], (100, 2))
    pts = unproject(uv[:, 0], uv[:, 1], rng.uniform(0.5, 5.0, 100), K, pose)
    got = np.array([tuple(world_to_camera_view(scene, cam, mathutils.Vector(p))) for p in pts])
    pixels = np.stack([got[:, 0] * K.width - 0.5, (1.0 - got[:, 1]) * K.height - 0.5], axis=1)
    assert np.abs(pixels - project(pts, K, pose)[0]).max() < 0.01
    bpy.data.scenes.remove(scene)


def test_objects_listed_and_frames_suggested_then_most_hidden_first(addon, scan):
    state = scan.state
    assert len(state.objects) >= 3 and any(o.usable for o in state.objects)
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == _usable(scan))
    assert bpy.ops.o2recon.list_frames() == {"FINISHED"}
    suggested = suggest_sketch_frames(scan.scene, _usable(scan))  # the core's, no ground truth used
    assert suggested and state.active_item().suggested_ids() == suggested
    assert [f.frame_id for f in state.frames][:len(suggested)] == suggested
    assert [f.suggested for f in state.frames] == [i < len(suggested) for i in range(len(state.frames))]
    hidden = [f.hidden for f in state.frames][len(suggested):]
    assert len(hidden) >= 5 and hidden == sorted(hidden, reverse=True)
    views = load_object_views(scan.scene, _usable(scan))  # what the core trains on
    assert {f.frame_id for f in state.frames} == set(views.frame_ids) | set(suggested)
    assert all(f.exact for f in state.frames)  # the generated scene has amodal ground truth


def test_frames_offered_are_the_cores_selection_and_add_on_has_no_kmeans(addon, scan):
    """Every usable object's views come from the core's listing, equal to what `run` selects."""
    for item in scan.state.objects:
        assert bool(item.view_ids()) == item.usable
        if item.usable:
            assert item.view_ids() == load_object_views(scan.scene, item.object_id).frame_ids
    for source in (REPO / "o2recon_blender").rglob("*.py"):
        text = source.read_text()
        assert "kmeans" not in text and "select_views" not in text and "load_object_views" not in text, source


def test_listing_runs_in_a_subprocess_and_a_timer_fills_the_list(addon, scan):
    """The UI path: start returns while the core surveys the frames; polling fills the objects."""
    mod = addon.import_scan
    state = bpy.context.scene.o2recon
    state.last_error = ""
    t0 = time.monotonic()
    listing = mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=False)
    returned_s = time.monotonic() - t0
    assert listing.job.running and state.listing and len(state.objects) == 0 and returned_s < 0.5
    assert bpy.app.timers.is_registered(listing.timer)
    bpy.app.timers.unregister(listing.timer)  # timers never fire in background mode: poll by hand
    deadline = time.monotonic() + 120
    while mod._poll(listing) is not None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert not state.listing and state.listing_percent == 100.0 and state.last_error == ""
    assert [o.object_id for o in state.objects] == [o.id for o in list_objects(scan.scene)]


def test_a_new_import_cancels_the_listing_it_replaces(addon, scan):
    mod = addon.import_scan
    state = bpy.context.scene.o2recon
    first = mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=False)
    bpy.app.timers.unregister(first.timer)
    second = mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=True)
    first.job.wait(on_event=first.handle, timeout=60)
    assert first.job.cancelled and second.job.returncode == 0
    assert not state.listing and any(o.usable for o in state.objects)


def test_a_failed_listing_says_why_headless_and_in_the_panel(addon, scan, tmp_path):
    mod, state = addon.import_scan, bpy.context.scene.o2recon
    prefs = bpy.context.preferences.addons[ADDON].preferences
    prefs.python_path = str(tmp_path / "no-python")
    try:
        with pytest.raises(O2ReconError, match="listing objects failed: cannot start"):
            mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=True)
        listing = mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=False)
        bpy.app.timers.unregister(listing.timer)
        assert mod._poll(listing) is None
        assert not state.listing and "cannot start" in state.last_error and len(state.objects) == 0
    finally:
        prefs.python_path = str(addon.fake)
        state.last_error = ""
        mod.ObjectListing.start(bpy.context, Path(state.scan_path), block=True)  # the list back for later tests
    assert any(o.usable for o in state.objects)


def _many_frames(src: Path, dst: Path, count: int) -> Path:
    """An export folder of `count` frames made of `src`'s, linked in turn under new numbers, each
    pose shifted a millimetre per lap (so poses differ) and without ground truth (as a real scan)."""
    kinds = ("color", "depth", "instance-filt", "label-filt")
    frames = {kind: sorted((src / kind).iterdir(), key=lambda f: int(f.stem)) for kind in kinds}
    shutil.copytree(src / "intrinsic", dst / "intrinsic")
    shutil.copy(src / "scannetv2-labels.combined.tsv", dst)
    for kind in (*kinds, "pose"):
        (dst / kind).mkdir()
    n = len(frames["color"])
    for i in range(count):
        for kind in kinds:
            f = frames[kind][i % n]
            (dst / kind / f"{i}{f.suffix}").symlink_to(f)
        pose = np.loadtxt(src / "pose" / f"{frames['color'][i % n].stem}.txt")
        pose[0, 3] += 0.001 * (i // n)
        np.savetxt(dst / "pose" / f"{i}.txt", pose)
    return dst


def test_a_2000_frame_import_returns_at_once_and_the_core_lists_it(addon, small_scene, tmp_path):
    """The UI path on a long scan: the import returns while the core surveys every frame in a
    subprocess, and no timer tick blocks the UI for long. Prints the numbers in docs/blender.md."""
    root = _many_frames(small_scene, tmp_path / "long", 2000)
    scene = bpy.data.scenes.new("long scan")  # leaves the shared scan's scene as it is
    mod, state = addon.import_scan, scene.o2recon
    t0 = time.monotonic()
    with bpy.context.temp_override(scene=scene):
        coll = mod.import_scan(bpy.context, root, frame_step=10, block=False)
    call_s = time.monotonic() - t0
    listing = mod.ObjectListing.running[scene.name]
    assert state.listing and listing.job.running
    bpy.app.timers.unregister(listing.timer)  # timers never fire in background mode: tick by hand
    ticks, percents = [], []
    while True:
        t = time.monotonic()
        more = mod._poll(listing)
        ticks.append(time.monotonic() - t)
        percents.append(state.listing_percent)
        if more is None:
            break
        assert time.monotonic() - t0 < 600
        time.sleep(mod.POLL_S)
    list_s = time.monotonic() - t0
    print(f"\n2000 frames: import call {call_s:.2f} s, object list after {list_s:.1f} s, "
          f"{len(ticks)} ticks, longest {1000 * max(ticks):.1f} ms")
    assert state.last_error == "" and any(o.usable for o in state.objects)
    long_scan = open_scene(root)
    assert sum(1 for c in coll.all_objects if c.type == "CAMERA") == len(long_scan.frame_ids[::10])
    assert max(ticks) < 0.2 and any(0 < p < 100 for p in percents)
    usable = next(o for o in state.objects if o.usable)
    assert usable.view_ids() == load_object_views(long_scan, usable.object_id).frame_ids
    bpy.data.scenes.remove(scene)


def test_point_cloud_hides_one_objects_points(addon, scan):
    points = scan.state.points
    oid = _usable(scan)
    ids = np.zeros(len(points.data.vertices), np.int32)
    points.data.attributes["instance"].data.foreach_get("value", ids)
    assert "Col" in points.data.color_attributes and (ids == oid).sum() > 20

    def rendered_points() -> int:
        dg = bpy.context.evaluated_depsgraph_get()
        dg.update()
        geometry = points.evaluated_get(dg).evaluated_geometry()
        return len(geometry.pointcloud.points)

    before = rendered_points()
    assert bpy.ops.o2recon.toggle_points(object_id=oid) == {"FINISHED"}
    assert rendered_points() == before - (ids == oid).sum()
    assert bpy.ops.o2recon.toggle_points(object_id=oid) == {"FINISHED"}
    assert rendered_points() == before


def test_scan_points_keep_the_photos_colours(addon, scan):
    """The cloud's colours read back as the frames' sRGB bytes, also on the rendered points."""
    _, expected, _ = context_cloud(scan.scene, spread(scan.scene.frame_ids, 6), 4)
    points = scan.state.points
    got = _srgb_colors(points.data)[:, :3]
    assert got.shape == expected.shape and np.abs(got - expected).mean() < 0.01
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = points.evaluated_get(dg).evaluated_geometry()
    assert geometry.pointcloud.attributes["Col"].data_type == "BYTE_COLOR"


def _disk(h: int, w: int, cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return np.hypot(xx - cx, yy - cy)


def test_sketch_round_trips_to_the_core(addon, scan):
    paint, state = addon.paint, scan.state
    oid = _usable(scan)
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == oid)
    assert bpy.ops.o2recon.list_frames() == {"FINISHED"}
    views = load_object_views(scan.scene, oid)
    fid = views.frame_ids[0]
    base_img, sketch_img = paint.sketch_images(bpy.context, oid, fid)
    rgba = paint.image_rgba(sketch_img).copy()
    h, w = rgba.shape[:2]
    dist = _disk(h, w, w * 0.4, h * 0.5, h * 0.15)
    weight = np.clip(1.0 - (dist - h * 0.15), 0.0, 1.0)[..., None]  # a brush with a soft 1 px edge
    rgba[..., :3] = (1 - weight) * rgba[..., :3] + weight * paint.STROKE
    paint.set_image_rgba(sketch_img, rgba)
    assert paint.save_sketch(bpy.context, oid, fid) > 0
    folder = addon.preferences.settings(bpy.context).sketch_dir(state.scan_name, oid)
    core = load_sketches(folder, views.frame_ids, views.intrinsics)
    expected = weight[..., 0] >= 0.5
    assert set(core) == {fid} and (core[fid] != expected).sum() <= 0.002 * expected.sum()
    assert paint.sketch_count(bpy.context, oid) == 1

    bpy.data.images.remove(sketch_img)  # reopening shows the saved strokes
    _, sketch_img = paint.sketch_images(bpy.context, oid, fid)
    reopened = paint.sketched_pixels(paint.image_rgba(sketch_img), paint.image_rgba(base_img))
    assert (reopened == core[fid]).all()

    rgba = paint.image_rgba(sketch_img).copy()  # erase the left half with the eraser (alpha)
    rgba[:, : int(w * 0.4), 3] = 0.0
    paint.set_image_rgba(sketch_img, rgba)
    paint.save_sketch(bpy.context, oid, fid)
    core = load_sketches(folder, views.frame_ids, views.intrinsics)
    assert core[fid].sum() < 0.6 * expected.sum() and not core[fid][:, : int(w * 0.4)].any()

    rgba[..., 3] = 0.0  # everything erased: no sketch file (the core rejects empty sketches)
    paint.set_image_rgba(sketch_img, rgba)
    assert paint.save_sketch(bpy.context, oid, fid) == 0
    assert paint.sketch_count(bpy.context, oid) == 0

    rgba[..., :3], rgba[..., 3] = paint.image_rgba(base_img)[..., :3], 1.0  # painting again, elsewhere
    rgba[: h // 4, : w // 4, :3] = paint.STROKE
    paint.set_image_rgba(sketch_img, rgba)
    state.active_frame = next(i for i, f in enumerate(state.frames) if f.frame_id == fid)
    assert bpy.ops.o2recon.sketch_save() == {"FINISHED"}  # the panel's choice of object and frame
    core = load_sketches(folder, views.frame_ids, views.intrinsics)
    assert core[fid].sum() == (h // 4) * (w // 4) and state.frames[state.active_frame].sketched
    assert bpy.ops.o2recon.sketch_open() == {"FINISHED"}  # headless: prepares the images, no editor
    assert bpy.ops.o2recon.sketch_clear() == {"FINISHED"}
    assert paint.sketch_count(bpy.context, oid) == 0


def _result_world_vertices(obj) -> np.ndarray:
    co = np.zeros(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world)
    return co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]


def _srgb_colors(mesh) -> np.ndarray:
    colors = np.zeros(len(mesh.vertices) * 4, np.float32)
    mesh.color_attributes["Col"].data.foreach_get("color_srgb", colors)
    return colors.reshape(-1, 4)


def test_completion_places_the_result_at_its_centre(addon, scan):
    state, place = scan.state, addon.place
    oid = _usable(scan)
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == oid)
    state.simulate_sketch, state.iters = True, 5
    assert bpy.ops.o2recon.complete() == {"FINISHED"}  # background: blocks until placed
    obj = place.placed_object(oid)
    assert obj is not None and obj.users_collection[0].name == "O2-Recon objects"
    obj_dir = addon.preferences.settings(bpy.context).object_dir(state.scan_name, oid)
    ply = read_ply(obj_dir / "result" / "mesh.ply")
    centre = (ply.vertices.min(0) + ply.vertices.max(0)) / 2  # the completed mesh's middle, not views.json's
    np.testing.assert_allclose(obj.location, centre, atol=1e-6)
    np.testing.assert_allclose(_result_world_vertices(obj), ply.vertices, atol=1e-5)  # where the scan saw it
    assert len(obj.data.polygons) == 8
    nodes = obj.active_material.node_tree.nodes
    assert any(n.type == "VERTEX_COLOR" and n.layer_name == "Col" for n in nodes)
    assert np.abs(_srgb_colors(obj.data) - ply.colors).mean() < 0.01  # the PLY's sRGB bytes, not washed out
    item = state.item(oid)
    assert item.status == "done" and state.job_percent == 100.0
    assert (obj_dir / "result" / "mesh.ply").is_file() and not list(obj_dir.glob(".run-*"))


def test_a_new_result_keeps_the_artists_transform(addon, scan, tmp_path: Path):
    """Refreshing a moved and turned object: every new vertex goes where the old transform puts
    the scan's position, and the origin is the new mesh's middle."""
    place, oid = addon.place, 777
    first, second = tmp_path / "first", tmp_path / "second"
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], np.float64) + [1.0, -1.0, 0.5]
    faces = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]
    for folder, verts in ((first, vertices), (second, vertices * 1.5 + [0.3, 0.0, -0.2])):
        folder.mkdir()
        trimesh.Trimesh(verts, faces, process=False).export(folder / "mesh.ply")
    obj = place.place_result(bpy.context.scene, oid, "test", first)
    np.testing.assert_allclose(obj.location, [1.5, 0.0, 2.0], atol=1e-6)
    obj.rotation_euler = (0.3, -0.5, 1.1)
    obj.location = (4.0, 5.0, 6.0)
    bpy.context.view_layer.update()
    artist = np.array(obj.matrix_world) @ np.linalg.inv(np.array(mathutils.Matrix.Translation((1.5, 0.0, 2.0))))
    new = read_ply(second / "mesh.ply").vertices
    place.place_result(bpy.context.scene, oid, "test", second)
    bpy.context.view_layer.update()
    expected = new @ artist[:3, :3].T + artist[:3, 3]
    np.testing.assert_allclose(_result_world_vertices(obj), expected, atol=1e-4)
    np.testing.assert_allclose(obj["o2r_origin"], (new.min(0) + new.max(0)) / 2, atol=1e-6)
    bpy.data.objects.remove(obj)


def test_preview_lifts_completed_objects_above_their_old_place_and_frames_them(addon, scan):
    preview = importlib.import_module(f"{ADDON}.o2recon_blender.blender.preview")
    obj = addon.place.placed_object(_usable(scan))
    scene = bpy.context.scene
    cam = preview.preview_camera(scene, [obj])
    before = np.array(obj.matrix_world)
    top = max(c.z for c in preview.world_corners(obj))
    cameras = len(bpy.data.cameras)
    with preview.lifted([obj]):
        corners = preview.world_corners(obj)
        assert min(c.z for c in corners) > top  # above where it stood, so above what hid it
        with preview.widened(scene, cam, corners) as wide:
            assert preview.in_frame(scene, wide, corners) and wide.data.lens <= cam.data.lens
    np.testing.assert_array_equal(np.array(obj.matrix_world), before)
    assert len(bpy.data.cameras) == cameras


def test_core_errors_reach_the_user_as_one_sentence(addon, scan):
    state = scan.state
    item = state.objects.add()
    item.object_id, item.label, item.usable = 999, "ghost", True
    state.active_object, state.simulate_sketch = len(state.objects) - 1, True
    with pytest.raises(RuntimeError, match="object 999: not in this scan"):
        bpy.ops.o2recon.complete()
    assert state.item(999).status == "failed" and "Traceback" not in state.last_error
    assert addon.place.placed_object(999) is None
    state.objects.remove(len(state.objects) - 1)


def _first_progress(job, step: int = 1, timeout: float = 240.0) -> None:
    """Read the job's events (outside the queue) until a training step >= `step` is reported."""
    deadline = time.monotonic() + timeout
    while job.running and time.monotonic() < deadline:
        if any(e.kind == "progress" and e.data.get("stage") == "train" and e.data.get("step", 0) >= step
               for e in job.events()):
            return
        time.sleep(0.02)
    raise AssertionError(f"no training step {step} before the job ended: {job.error}")


def _tick_until_idle(complete, timeout: float = 60.0) -> None:
    """What the UI's timer does, ticked by hand (timers never fire headless)."""
    deadline = time.monotonic() + timeout
    while complete._tick() is not None:
        assert time.monotonic() < deadline, "the queue did not finish"
        time.sleep(0.02)


def test_cancel_returns_at_once_keeps_the_checkpoint_and_complete_resumes(addon, scan, monkeypatch):
    state, complete, place = scan.state, addon.complete, addon.place
    oid = _usable(scan)
    s = addon.preferences.settings(bpy.context)
    state.simulate_sketch, state.iters = True, 5
    if place.placed_object(oid) is None:  # an earlier result, completed by the fake core
        complete.QUEUE.submit(complete.requests_for(bpy.context, [oid], s), s)
        complete.QUEUE.run_blocking()
    obj = place.placed_object(oid)
    obj.location = (3.0, 3.0, 3.0)  # the artist moved it
    mesh_before = obj.data.name
    obj_dir = s.object_dir(state.scan_name, oid)
    before = (obj_dir / "result" / "mesh.ply").read_bytes()
    monkeypatch.setenv("FAKE_CORE_STEP_S", "0.1")
    monkeypatch.setenv("FAKE_CORE_STOP_S", "1.5")  # a slow training step to finish before it stops
    state.iters = 40
    complete.QUEUE.submit(complete.requests_for(bpy.context, [oid], s)[:1] * 2, s)  # one running, one queued
    job = complete.QUEUE.job
    _first_progress(job, step=3)
    started = time.monotonic()
    complete.QUEUE.cancel()
    assert time.monotonic() - started < 0.5 and job.running  # the UI thread did not wait for the core
    _tick_until_idle(complete)
    assert job.cancelled and job.returncode == 130 and state.item(oid).status == "stopped"
    run = complete.stopped_run(bpy.context, oid)
    assert run is not None and int((run / "train" / "checkpoint.pt").read_text()) >= 3
    assert (obj_dir / "result" / "mesh.ply").read_bytes() == before  # nothing placed, nothing replaced
    assert obj.data.name == mesh_before and tuple(obj.location) == (3.0, 3.0, 3.0)

    monkeypatch.setenv("FAKE_CORE_STEP_S", "0.01")
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == oid)
    for o in state.objects:
        o.selected = False
    assert bpy.ops.o2recon.complete() == {"FINISHED"}  # resumes by default
    resumed = json.loads((obj_dir / "result" / "views.json").read_text())["resumed_from"]
    assert resumed >= 3 and state.item(oid).status == "done" and staging.runs(obj_dir) == []
    assert obj.data.name != mesh_before and np.allclose(obj.location, (3.0, 3.0, 3.0))


def test_complete_resumes_a_crashed_run_and_removes_other_leftovers(addon, scan):
    """Run folders left by a crash: the one with a checkpoint is resumed (or discarded when starting
    over), the others removed."""
    state = scan.state
    oid = _usable(scan)
    obj_dir = addon.preferences.settings(bpy.context).object_dir(state.scan_name, oid)
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == oid)
    state.simulate_sketch, state.iters = True, 5
    for resume in (True, False):
        (obj_dir / ".run-1" / "inpaint").mkdir(parents=True)  # died before training: nothing to resume
        (obj_dir / ".run-2" / "train").mkdir(parents=True)
        (obj_dir / ".run-2" / "train" / "checkpoint.pt").write_text("4")
        assert addon.complete.stopped_run(bpy.context, oid) == obj_dir / ".run-2"
        assert bpy.ops.o2recon.complete(resume=resume) == {"FINISHED"}
        assert staging.runs(obj_dir) == []
        assert json.loads((obj_dir / "result" / "views.json").read_text())["resumed_from"] == (4 if resume else 0)
    (obj_dir / ".run-3" / "train").mkdir(parents=True)
    (obj_dir / ".run-3" / "train" / "checkpoint.pt").write_text("1")
    assert bpy.ops.o2recon.discard_run() == {"FINISHED"} and staging.runs(obj_dir) == []


def test_cancelling_the_real_core_leaves_no_result(addon, scan):
    """The real core, stopped at its first progress line (before training): nothing placed, nothing
    left behind."""
    state, complete, place = scan.state, addon.complete, addon.place
    s = addon.preferences.Settings(python=sys.executable, work_dir=addon.work / "real")
    oid = next(o.object_id for o in state.objects if o.usable and place.placed_object(o.object_id) is None)
    state.simulate_sketch, state.iters = True, 200
    complete.QUEUE.submit(complete.requests_for(bpy.context, [oid], s), s)
    job, deadline = complete.QUEUE.job, time.monotonic() + 240
    while job.running and time.monotonic() < deadline:
        if any(e.kind == "progress" for e in job.events()):
            break
        time.sleep(0.1)
    assert job.running, f"the core ended before its first progress line: {job.error}"
    complete.QUEUE.cancel()
    complete.QUEUE.run_blocking()
    obj_dir = s.object_dir(state.scan_name, oid)
    assert job.cancelled and not complete.QUEUE.busy and state.item(oid).status == "cancelled"
    assert list(obj_dir.iterdir()) == [] and place.placed_object(oid) is None


@pytest.mark.slow  # about two minutes on a loaded 2-core machine: the real core, stopped and resumed
def test_the_real_core_stopped_in_training_resumes_from_its_checkpoint(addon, scan, monkeypatch):
    state, complete, place = scan.state, addon.complete, addon.place
    s = addon.preferences.Settings(python=sys.executable, work_dir=addon.work / "real-resume")
    oid = next(o.object_id for o in state.objects if o.usable and place.placed_object(o.object_id) is None)
    state.simulate_sketch, state.iters = True, 40
    overrides = ("extract.resolution=32",)
    complete.QUEUE.submit(complete.requests_for(bpy.context, [oid], s, overrides=overrides), s)
    job = complete.QUEUE.job
    _first_progress(job, step=10)
    complete.QUEUE.cancel()
    complete.QUEUE.run_blocking()
    assert job.returncode == 130 and state.item(oid).status == "stopped", job.error
    run = staging.resumable_run(s.object_dir(state.scan_name, oid))
    assert run is not None
    logs: list[str] = []
    handle = complete.QUEUE.handle
    monkeypatch.setattr(complete.QUEUE, "handle", lambda e: (logs.append(str(e.data.get("message", ""))), handle(e)))
    complete.QUEUE.submit(complete.requests_for(bpy.context, [oid], s, overrides=overrides), s)
    complete.QUEUE.run_blocking()
    assert state.item(oid).status == "done", state.last_error
    assert any("resumed from" in line for line in logs) and place.placed_object(oid) is not None


def test_timer_path_queues_several_objects_and_shows_progress(addon, scan, monkeypatch):
    """What the UI's bpy.app.timers callback does, ticked by hand (timers never fire headless)."""
    state, complete = scan.state, addon.complete
    usable = [o.object_id for o in state.objects if o.usable][:2]
    ghost = state.objects.add()
    ghost.object_id, ghost.label, ghost.usable = 999, "ghost", True
    monkeypatch.setenv("FAKE_CORE_STEP_S", "0.05")
    s = addon.preferences.settings(bpy.context)
    state.simulate_sketch, state.iters, state.last_error = True, 5, ""
    complete.QUEUE.submit(complete.requests_for(bpy.context, [999, *usable], s), s)
    assert [state.item(i).status for i in usable] == ["queued"] * len(usable)
    seen = []
    deadline = time.monotonic() + 60
    while complete._tick() is not None and time.monotonic() < deadline:
        seen.append((state.job_object_id, state.job_stage, round(state.job_percent), state.job_loss, state.job_eta))
        time.sleep(0.05)
    assert not complete.QUEUE.busy
    assert state.item(999).status == "failed" and "not in this scan" in state.last_error
    assert all(state.item(i).status == "done" for i in usable)
    assert any(stage == "train" and 0 < pct < 100 and loss and eta for _, stage, pct, loss, eta in seen)
    assert {oid for oid, *_ in seen} >= set(usable)
    state.objects.remove(len(state.objects) - 1)


class _CheckingLayout:
    """Stands in for UILayout headless: checks that drawn properties and operators exist."""

    def __init__(self, calls: list) -> None:
        self.calls = calls
        self.alert = False

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append(name)
            if name == "prop":
                assert hasattr(args[0], args[1]), f"no property {args[1]}"
            elif name == "operator":
                category, op = args[0].split(".")
                assert hasattr(getattr(bpy.ops, category), op), f"no operator {args[0]}"
            elif name == "template_list":
                assert hasattr(bpy.types, args[0]) and hasattr(args[2], args[3]) and hasattr(args[4], args[5])
            return self
        return call


def test_complete_all_places_the_sketched_objects_and_cancel_keeps_the_finished(addon, scan, monkeypatch):
    """Complete All stages each sketched object's sketches as all/sketches/<id>/, places every mesh
    as run-scene reports it, and a cancel keeps the finished ones; the next Complete All finishes
    the rest without redoing them."""
    state, place = scan.state, addon.place
    complete_all = importlib.import_module(f"{ADDON}.o2recon_blender.blender.complete_all")
    s = addon.preferences.settings(bpy.context)
    ids = [o.object_id for o in state.objects if o.usable][:3]
    assert len(ids) == 3
    written = []
    for oid in ids:
        png = s.sketch_dir(state.scan_name, oid) / "9001.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        png.write_bytes(b"stroke %d" % oid)
        written.append(png)
    sketched = sorted(o.object_id for o in state.objects if o.usable and any(s.sketch_dir(state.scan_name, o.object_id).glob("*.png")))
    work = s.work_dir / state.scan_name / "all"
    shutil.rmtree(work, ignore_errors=True)
    state.simulate_sketch, state.iters = False, 10
    try:
        monkeypatch.setenv("FAKE_CORE_STEP_S", "0.1")
        request, problem = complete_all.scene_request(bpy.context, s)
        assert problem is None and request.sketch_root == work / "sketches"
        assert (work / "sketches" / str(ids[0]) / "9001.png").read_bytes() == b"stroke %d" % ids[0]
        assert sorted(int(p.name) for p in request.sketch_root.iterdir()) == sketched
        complete_all.SCENE_RUN.start(request, s)
        job, deadline = complete_all.SCENE_RUN.job, time.monotonic() + 120
        assert all(state.item(oid).status == "queued" for oid in sketched)
        while state.item(sketched[1]).status != "running":  # the first done, the second started
            assert time.monotonic() < deadline and complete_all.SCENE_RUN.drain(), state.last_error
            time.sleep(0.02)
        assert state.item(sketched[0]).status == "done" and state.job_object_id == sketched[1]
        assert all(state.item(oid).status == "queued" for oid in sketched[2:])
        first = place.placed_object(sketched[0])
        assert first["o2r_result"] == str(work / f"object-{sketched[0]}")  # placed before the run ended
        np.testing.assert_allclose(first["o2r_origin"], [1.0, 2.0, 0.5], atol=1e-6)  # the fake mesh's middle
        assert bpy.ops.o2recon.complete_all.poll() is False and bpy.ops.o2recon.cancel.poll()
        started = time.monotonic()
        bpy.ops.o2recon.cancel()
        assert time.monotonic() - started < 0.5 and job.running  # the UI thread did not wait
        while complete_all.SCENE_RUN.drain():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert job.cancelled and state.item(sketched[0]).status == "done"
        assert state.item(sketched[1]).status == "stopped" and "resumes" in state.job_message
        assert all(state.item(oid).status == "stopped" for oid in sketched[2:])  # never started
        assert place.placed_object(sketched[0]) == first
        kept = (work / f"object-{sketched[0]}" / "result.json").stat().st_mtime_ns

        monkeypatch.setenv("FAKE_CORE_STEP_S", "0.01")
        assert bpy.ops.o2recon.complete_all() == {"FINISHED"}  # background: blocks until the end
        assert all(state.item(oid).status == "done" for oid in sketched), state.last_error
        assert all(place.placed_object(oid)["o2r_result"] == str(work / f"object-{oid}") for oid in sketched)
        assert (work / f"object-{sketched[0]}" / "result.json").stat().st_mtime_ns == kept  # not redone
        assert complete_all.SCENE_RUN.chosen == sketched
    finally:
        for png in written:
            png.unlink()
    scan_name, state.scan_name = state.scan_name, "nothing-sketched"  # a work folder without sketches
    try:
        assert complete_all.scene_request(bpy.context, s)[1].startswith("Sketch at least one object")
        state.simulate_sketch = True  # unless sketches are simulated (the core picks the occluded objects)
        request, problem = complete_all.scene_request(bpy.context, s)
        assert problem is None and request.sketch_root is None
        argv = complete_all.scene_argv("python", request, s)
        assert "--simulate-sketch" in argv and _set_values(argv) == ["inpaint.sketch_trim_rule=spill"]
        state.sketch_trim = "off"  # the panel's Sketch Trim reaches both core commands as a --set setting
        assert _set_values(complete_all.scene_argv("python", complete_all.scene_request(bpy.context, s)[0], s)) \
            == ["inpaint.sketch_trim=0"]
        state.sketch_trim = "fixed"
        [one] = addon.complete.requests_for(bpy.context, [_usable(scan)], s, overrides=("extract.resolution=32",))
        assert _set_values(addon.complete.core_argv("python", one, Path("w"), s)) == [
            "inpaint.sketch_trim_rule=fixed", "extract.resolution=32"]  # the caller's settings come last, and win
    finally:
        state.scan_name, state.simulate_sketch, state.sketch_trim = scan_name, False, "spill"


def _set_values(argv: list[str]) -> list[str]:
    """The values of a core command line's `--set` flags, in order."""
    return [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]


def test_panels_draw_with_existing_properties_and_operators(addon, scan):
    ui = importlib.import_module(f"{ADDON}.o2recon_blender.blender.ui")
    state = scan.state
    state.active_object = next(i for i, o in enumerate(state.objects) if o.object_id == _usable(scan))
    assert bpy.ops.o2recon.list_frames() == {"FINISHED"}
    state.job_running, state.job_stage, state.job_percent, state.job_eta = True, "train", 40.0, "12 s"
    state.last_error = "x" * 100
    stopped = addon.preferences.settings(bpy.context).object_dir(state.scan_name, _usable(scan)) / ".run-9"
    checkpoint_path(stopped).parent.mkdir(parents=True)
    checkpoint_path(stopped).write_text("1")  # a stopped run: the panel offers to discard it
    calls: list = []
    for panel in (ui.O2RECON_PT_scan, ui.O2RECON_PT_sketch, ui.O2RECON_PT_complete, ui.O2RECON_PT_place):
        panel.draw(SimpleNamespace(layout=_CheckingLayout(calls)), bpy.context)
    for ul, items in ((ui.O2RECON_UL_objects, state.objects), (ui.O2RECON_UL_frames, state.frames)):
        for item in items:
            ul.draw_item(None, bpy.context, _CheckingLayout(calls), state, item, 0, state, "")
    prefs = bpy.context.preferences.addons[ADDON].preferences

    class DrawnPrefs:  # the preferences, with a checking layout (a bpy struct's layout is read-only)
        layout = _CheckingLayout(calls)

        def __getattr__(self, name):
            return getattr(prefs, name)

    type(prefs).draw(DrawnPrefs(), bpy.context)
    assert calls.count("operator") == 13 and "progress" in calls  # 11 in the panels; Set Up and Check in preferences
    state.job_running, state.last_error = False, ""
    staging.clean_runs(stopped.parent)


def test_interpreter_check_runs_outside_blender(addon):
    ok, message = addon.preferences.interpreter_status(sys.executable, refresh=True)
    assert ok, message
    ok, message = addon.preferences.interpreter_status(str(REPO / "no-such-python"), refresh=True)
    assert not ok and "no-such-python" in message


def test_setup_button_runs_its_steps_off_the_ui_thread_and_uses_the_result(addon, tmp_path: Path, monkeypatch):
    """Set Up the Core with its pip steps replaced by quick ones: the timer's poll drives it, the
    preferences then point at the environment's python; a failed set-up leaves them alone."""
    prefs_mod = addon.preferences
    core_env = importlib.import_module(f"{ADDON}.o2recon_blender.io.core_env")
    prefs = bpy.context.preferences.addons[ADDON].preferences
    old_python = prefs.python_path
    monkeypatch.setattr(prefs_mod, "core_env_dir", lambda create=False: tmp_path / "core-env")
    steps = [core_env.Step("Pretending to install", [sys.executable, "-c", "print('Progress 1 of 2')"]),
             core_env.probe_step(sys.executable)]
    monkeypatch.setattr(prefs_mod, "setup_steps", lambda *args, **kwargs: steps)
    prefs_mod._task = core_env.EnvTask(steps).start()  # what the operator does with Blender's UI running
    deadline = time.monotonic() + 120
    while prefs_mod._poll() is not None and time.monotonic() < deadline:  # the timer, until it stops
        time.sleep(0.05)
    assert prefs_mod._setup_outcome[0], prefs_mod._setup_outcome
    assert prefs.python_path == sys.executable and prefs_mod._checked[sys.executable][0]
    prefs.python_path = old_python
    failing = [core_env.Step("Installing", [sys.executable, "-c", "import sys; sys.exit('ERROR: offline')"]),
               core_env.probe_step(str(tmp_path / "never"))]
    monkeypatch.setattr(prefs_mod, "setup_steps", lambda *args, **kwargs: failing)
    with pytest.raises(RuntimeError, match="Installing: ERROR: offline"):  # headless: the operator waits
        bpy.ops.o2recon.setup_core()
    assert prefs_mod._setup_outcome == (False, "Installing: ERROR: offline") and prefs.python_path == old_python
    assert bpy.ops.o2recon.check_interpreter() == {"FINISHED"}  # the fake core hands a check to Python
    assert prefs_mod._checked[prefs.python_path][0]


def test_extension_validates_and_builds(tmp_path: Path):
    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    env = {**os.environ, "PYTHONPATH": ""}
    proc = subprocess.run([sys.executable, str(tool), "validate", str(REPO)], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(REPO), "--output-dir", str(tmp_path)],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import zipfile

    (archive,) = tmp_path.glob("o2recon-*.zip")
    names = zipfile.ZipFile(archive).namelist()
    assert "blender_manifest.toml" in names and "o2recon_blender/blender/complete.py" in names
    assert "o2recon_blender/io/jobs.py" in names
    assert "o2recon_core/scan/export.py" in names  # the core ships with the add-on for its subprocess
    assert not [n for n in names if n.startswith(("tests/", ".venv/", "docs/", "benchmarks/")) or "__pycache__" in n]


def test_a_y_up_scan_is_shown_upright(addon, small_scene, tmp_path: Path):
    """The core's up reaches Blender through the listing: a y-up copy of the scan (30 degree yaw)
    hangs from one frame that turns its floor horizontal, at z = 0; cameras and placed results
    hang from the same frame, so they keep their places relative to the points. (Imports into a
    fresh file: runs last but one.)"""
    from o2recon_core.synth.rotate import rotate_scene, y_up_with_yaw

    T = y_up_with_yaw(30.0)
    turned = rotate_scene(small_scene, tmp_path / "turned", T)
    bpy.ops.wm.read_homefile(use_empty=True)
    addon.import_scan.import_scan(bpy.context, turned, frame_step=4)
    state = bpy.context.scene.o2recon
    frame = addon.import_scan.scan_frame(state)
    assert frame is not None and frame.get("o2r_up") is not None
    bpy.context.view_layer.update()
    original = open_scene(small_scene)
    floor = np.abs(context_cloud(original, spread(original.frame_ids, 6), 4)[0][:, 2]) < 0.01  # same points, same order
    heights = _result_world_vertices(state.points)[:, 2]
    assert floor.sum() > 100 and np.ptp(heights[floor]) < 0.05 and abs(np.median(heights[floor])) < 0.02
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert cams and all(c.parent == frame for c in cams)
    for cam in cams:  # each camera looks down as steeply as in the z-up scan
        forward = -np.array(cam.matrix_world)[:3, 2]
        assert forward[2] == pytest.approx(original.poses[cam["o2r_frame"]][2, 2], abs=0.03)
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.5))
    box.apply_translation([1.0, 1.0, 0.25])  # standing on the original floor
    box.apply_transform(T)  # the core writes meshes in the scan's (turned) coordinates
    (tmp_path / "result").mkdir()
    box.export(tmp_path / "result" / "mesh.ply")
    placed = addon.place.place_result(bpy.context.scene, 555, "box", tmp_path / "result")
    bpy.context.view_layer.update()
    z = _result_world_vertices(placed)[:, 2]
    assert placed.parent == frame and z.min() == pytest.approx(0.0, abs=0.03) and z.max() == pytest.approx(0.5, abs=0.03)


CHAIR, TABLE = 907, 903  # ids no test above places


@pytest.fixture(scope="module")
def room(addon, tmp_path_factory: pytest.TempPathFactory):
    """A contract-shaped room (floor grid, a completed chair whose top was made up, a TSDF
    table) imported into a fresh file, without its scan. (Runs after every test of the scan.)"""
    room_mod = importlib.import_module(f"{ADDON}.o2recon_blender.blender.room")
    chair = standing_box((0.6, 0.6, 0.8), (1.0, 1.0))
    observed = (chair.vertices[:, 2] < 0.5).astype(np.uint8)
    confidence = np.where(observed == 1, 1.0, 0.25)
    folder = write_room(tmp_path_factory.mktemp("room") / "room", floor_grid(), [
        {"id": CHAIR, "label": "chair", "source": "completed", "mesh": chair, "observed": observed,
         "confidence": confidence},
        {"id": TABLE, "label": "table", "source": "tsdf", "mesh": standing_box((1.0, 0.5, 0.7), (-0.2, 2.2))}])
    bpy.ops.wm.read_homefile(use_empty=True)
    coll = room_mod.import_room(bpy.context, folder)
    return SimpleNamespace(folder=folder, coll=coll, module=room_mod, observed=observed, confidence=confidence,
                           chair_box=chair)


def _room_object(coll, source: str, object_id: int | None = None):
    (obj,) = [o for o in coll.objects if o.get("o2r_source") == source and o.get("o2r_object_id") == object_id]
    return obj


def test_the_room_comes_in_as_a_background_and_one_movable_mesh_per_object(addon, room):
    place = addon.place
    assert room.coll.name == "Room" and room.coll.name in bpy.context.scene.collection.children
    background = _room_object(room.coll, "background")
    chair, table = place.instance_object(CHAIR), place.instance_object(TABLE)
    assert (chair.name, table.name, background.name) == (f"{CHAIR}-chair", f"{TABLE}-table", "background")
    assert place.placed_object(CHAIR) == chair and place.placed_object(TABLE) is None  # a TSDF mesh is no result
    bpy.context.view_layer.update()
    for obj, ply in ((chair, f"objects/{CHAIR}-chair.ply"), (background, "background.ply")):
        mesh = read_ply(room.folder / ply)
        np.testing.assert_allclose(obj.location, (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, atol=1e-6)
        np.testing.assert_allclose(_result_world_vertices(obj), mesh.vertices, atol=1e-5)  # where the scan saw it
        assert len(obj.data.polygons) == len(mesh.faces) and obj.users_collection == (room.coll,)
        assert np.abs(_srgb_colors(obj.data) - mesh.colors).mean() < 0.01
    assert chair.parent == background.parent == bpy.context.scene.o2recon.room_frame  # upright already: identity
    assert bpy.context.scene.o2recon.room_path == str(room.folder)


def test_made_up_vertices_are_attributes_and_the_tint_shows_them_at_a_switch(addon, room):
    chair = addon.place.instance_object(CHAIR)
    values = {}
    for name in ("observed", "confidence"):
        attribute = chair.data.attributes[name]
        assert (attribute.domain, attribute.data_type) == ("POINT", "FLOAT")
        values[name] = np.zeros(len(chair.data.vertices), np.float32)
        attribute.data.foreach_get("value", values[name])
    np.testing.assert_array_equal(values["observed"], room.observed)
    np.testing.assert_allclose(values["confidence"], room.confidence, atol=1e-6)
    assert chair.data["o2r_made_up"] == pytest.approx(1.0 - room.observed.mean())  # the panel's share
    ui = importlib.import_module(f"{ADDON}.o2recon_blender.blender.ui")
    state = bpy.context.scene.o2recon
    item = state.objects.add()
    item.object_id, item.label = CHAIR, "chair"
    labels: list = []

    class Layout(_CheckingLayout):
        def label(self, text="", **kwargs):
            labels.append(text)

    ui.O2RECON_PT_place.draw(SimpleNamespace(layout=Layout([])), bpy.context)
    assert f"Made up: {1.0 - room.observed.mean():.0%} of its vertices (tint shows where)" in labels
    state.objects.clear()
    table = np.zeros(len(addon.place.instance_object(TABLE).data.vertices), np.float32)
    addon.place.instance_object(TABLE).data.attributes["observed"].data.foreach_get("value", table)
    assert table.min() == 1.0  # a TSDF mesh is all seen
    tree = chair.active_material.node_tree
    switch = tree.nodes["O2R completed tint"]
    bsdf = next(n for n in tree.nodes if n.type == "BSDF_PRINCIPLED")
    mix = bsdf.inputs["Base Color"].links[0].from_node
    assert mix.type == "MIX" and mix.inputs[6].links[0].from_node.type == "VERTEX_COLOR"
    factor = mix.inputs["Factor"].links[0].from_node  # (1 - observed) * switch
    assert factor.operation == "MULTIPLY" and factor.inputs[1].links[0].from_node == switch
    made_up = factor.inputs[0].links[0].from_node
    assert made_up.operation == "SUBTRACT" and made_up.inputs[1].links[0].from_node.attribute_name == "observed"
    state = bpy.context.scene.o2recon
    assert not state.tint_completed and switch.outputs[0].default_value == 0.0
    state.tint_completed = True
    assert switch.outputs[0].default_value == pytest.approx(0.7)
    state.tint_completed = False
    assert switch.outputs[0].default_value == 0.0


def _pixel_rays(scene, cam) -> tuple[np.ndarray, np.ndarray]:
    """The camera's centre and the unit directions through its pixel centres, (H, W, 3)."""
    w, h = scene.render.resolution_x, scene.render.resolution_y
    tr, br, bl, tl = (np.array(cam.matrix_world @ v) for v in cam.data.view_frame(scene=scene))
    u = ((np.arange(w) + 0.5) / w)[None, :, None]
    v = ((np.arange(h) + 0.5) / h)[:, None, None]
    points = (tl + u * (tr - tl)) * (1 - v) + (bl + u * (br - bl)) * v
    origin = np.array(cam.matrix_world.translation)
    dirs = points - origin
    return origin, dirs / np.linalg.norm(dirs, axis=2, keepdims=True)


def _footprint_seen(scene, cam, lo: np.ndarray, hi: np.ndarray) -> dict[str, int]:
    """What the pixels that look at the floor (z = 0) inside [lo, hi] (xy) see, by object name."""
    origin, dirs = _pixel_rays(scene, cam)
    t = -origin[2] / np.minimum(dirs[..., 2], -1e-9)
    floor = origin + t[..., None] * dirs
    footprint = np.all((floor[..., :2] > lo) & (floor[..., :2] < hi), axis=2)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    seen: dict[str, int] = {}
    for d in dirs[footprint]:
        hit, _, _, _, obj, _ = scene.ray_cast(depsgraph, mathutils.Vector(origin), mathutils.Vector(d))
        name = obj.name if hit else "world"
        seen[name] = seen.get(name, 0) + 1
    return seen


def test_moving_an_object_leaves_the_floor_under_it_not_a_hole(addon, room):
    """The done-when check of issue 24 on a fixture room: move the completed chair 1 m and look at
    its old footprint from a camera placed as a scan camera looks (1.8 m up, 45 degrees down): at
    least 90% of the footprint's pixels see the floor mesh, not the world. Coverage comes from
    ray casts through the pixel centres (scene.ray_cast: exact and a fraction of a render's
    cost); a background with a hole there fails it."""
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 64, 48, 100
    cam = bpy.data.objects.new("scan camera", bpy.data.cameras.new("scan camera"))
    scene.collection.objects.link(cam)
    cam.location = (1.0, -0.8, 1.8)
    cam.rotation_euler = (np.radians(45.0), 0.0, 0.0)  # looking along +y, 45 degrees down
    chair, background = addon.place.instance_object(CHAIR), _room_object(room.coll, "background")
    bpy.context.view_layer.update()
    lo, hi = room.chair_box.vertices.min(0)[:2], room.chair_box.vertices.max(0)[:2]
    before = _footprint_seen(scene, cam, lo, hi)
    assert sum(before.values()) > 30 and before == {chair.name: sum(before.values())}  # the chair hid it all
    chair.location.x += 1.0
    bpy.context.view_layer.update()
    after = _footprint_seen(scene, cam, lo, hi)
    coverage = after.get(background.name, 0) / sum(after.values())
    assert coverage >= 0.9, after
    filled = background.data
    holed = floor_grid(hole=(lo, hi))
    origin = np.array(background["o2r_origin"])
    background.data = addon.place.mesh_from_arrays("holed", holed.vertices - origin, holed.faces, None)
    bpy.context.view_layer.update()
    holed_seen = _footprint_seen(scene, cam, lo, hi)
    assert holed_seen.get(background.name, 0) / sum(holed_seen.values()) < 0.1, holed_seen
    background.data = filled
    chair.location.x -= 1.0
    bpy.data.objects.remove(cam)


def test_complete_puts_its_result_into_the_rooms_object_and_a_new_import_keeps_it(addon, room, tmp_path: Path):
    place = addon.place
    table = place.instance_object(TABLE)
    table.location.x += 0.5  # the artist moved it
    bpy.context.view_layer.update()
    old_mesh = table.data.name
    completed = standing_box((1.0, 0.5, 0.75), (-0.2, 2.2))
    write_mesh_ply(tmp_path / "result" / "mesh.ply", completed, (90, 60, 30),
                   (completed.vertices[:, 2] < 0.6).astype(np.uint8))
    obj = place.place_result(bpy.context.scene, TABLE, "table", tmp_path / "result")
    assert obj == table and obj.name == f"{TABLE}-table" and obj.users_collection == (room.coll,)
    assert place.placed_object(TABLE) == obj and old_mesh not in bpy.data.meshes
    assert [o for o in bpy.data.objects if o.get("o2r_object_id") == TABLE] == [obj]
    bpy.context.view_layer.update()
    expected = completed.vertices + [0.5, 0.0, 0.0]  # the new mesh where the artist's move puts it
    np.testing.assert_allclose(_result_world_vertices(obj), expected, atol=1e-5)
    observed = np.zeros(len(obj.data.vertices), np.float32)
    obj.data.attributes["observed"].data.foreach_get("value", observed)
    assert 0 < observed.sum() < len(observed)
    # the room still has the TSDF table: the result stays (the panel's operator, without the room's scan)
    assert bpy.ops.import_scene.o2recon_room(filepath=str(room.folder / "room.json"), with_scan=False) == {"FINISHED"}
    assert place.placed_object(TABLE) == obj and len(obj.data.vertices) == len(completed.vertices)
    assert len([o for o in room.coll.objects if o.get("o2r_source") == "background"]) == 1
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "room.json").write_text('{"version": 9}')
    with pytest.raises(ValueError, match="room.json: version"):
        room.module.import_room(bpy.context, tmp_path / "bad")
    objects = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="bad/room.json: version 9"):  # the operator's one-line error, headless
        bpy.ops.import_scene.o2recon_room(filepath=str(tmp_path / "bad" / "room.json"))
    assert len(bpy.data.objects) == objects


def test_disable_unregisters_everything(addon):
    import addon_utils

    addon_utils.disable(ADDON, default_set=True)
    assert not hasattr(bpy.types.Scene, "o2recon")
    assert not hasattr(bpy.types, "O2RECON_PT_scan")
    addon_utils.enable(ADDON, default_set=True)
    assert hasattr(bpy.types.Scene, "o2recon")
