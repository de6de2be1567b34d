"""The add-on's `io` package, without Blender: PLY reading, the job runner, run folders, the
occlusion estimate, the room folder, and that nothing in it imports bpy."""

from __future__ import annotations

import ast
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from room_fixture import floor_grid, standing_box, write_mesh_ply, write_room

from o2recon_blender.io import scene_run, staging
from o2recon_blender.io.jobs import CoreJob, parse_line
from o2recon_blender.io.ply import PlyError, read_ply
from o2recon_blender.io.room import RoomError, read_room, room_argv
from o2recon_blender.io.survey import object_frames
from o2recon_core.contract import checkpoint_path
from o2recon_core.masks import clean_mask, occluded_outline
from o2recon_core.scan import open_scene
from scan_fixture import write_export_scene

REPO = Path(__file__).resolve().parents[1]

NO_BPY = textwrap.dedent("""\
    import importlib, pkgutil, sys
    import o2recon_blender.io as io
    names = [m.name for m in pkgutil.walk_packages(io.__path__, io.__name__ + ".")]
    for name in names:
        importlib.import_module(name)
    print(sorted(names), "bpy" in sys.modules)
""")


def test_io_package_never_imports_bpy(tmp_path: Path):
    """Every io module imports with a `bpy` on the path that fails when imported."""
    (tmp_path / "bpy.py").write_text("raise ImportError('o2recon_blender.io imported bpy')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    proc = subprocess.run([sys.executable, "-c", NO_BPY], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "o2recon_blender.io.jobs" in proc.stdout and proc.stdout.strip().endswith("False")


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_reader_matches_trimesh(tmp_path: Path, encoding: str):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    colors = np.random.default_rng(0).integers(0, 256, (len(mesh.vertices), 4)).astype(np.uint8)
    mesh.visual.vertex_colors = colors
    path = tmp_path / "m.ply"
    mesh.export(path, encoding=encoding)
    got = read_ply(path)
    np.testing.assert_allclose(got.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(got.faces, mesh.faces)
    np.testing.assert_allclose(got.colors * 255.0, colors, atol=1e-3)


def test_ply_reader_fans_polygons_and_names_bad_files(tmp_path: Path):
    path = tmp_path / "quad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    got = read_ply(path)
    assert got.colors is None and got.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "bad.ply").write_bytes(b"not a mesh")
    with pytest.raises(PlyError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_reader_keeps_the_observed_and_confidence_vertex_values(tmp_path: Path, encoding: str):
    box = standing_box((0.4, 0.4, 0.6), (0.0, 0.0))
    observed = (box.vertices[:, 2] < 0.3).astype(np.uint8)
    confidence = np.where(observed == 1, 1.0, box.vertices[:, 0] + 0.5).astype(np.float32)
    write_mesh_ply(tmp_path / "m.ply", box, (10, 20, 30), observed, confidence)
    if encoding == "ascii":  # the same properties, written as text
        header = ("ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar observed\n"
                  "property float confidence\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n")
        rows = [f"{x} {y} {z} 10 20 30 {o} {float(c)}" for (x, y, z), o, c in zip(box.vertices, observed, confidence)]
        (tmp_path / "m.ply").write_text(header.format(len(box.vertices), len(box.faces)) + "\n".join(
            rows + [f"3 {a} {b} {c}" for a, b, c in box.faces]) + "\n")
    got = read_ply(tmp_path / "m.ply")
    assert set(got.vertex_properties) == {"observed", "confidence"}
    np.testing.assert_array_equal(got.vertex_properties["observed"], observed)
    np.testing.assert_allclose(got.vertex_properties["confidence"], confidence, atol=1e-6)
    np.testing.assert_allclose(got.colors[:, :3] * 255.0, np.tile([10, 20, 30], (len(box.vertices), 1)), atol=1e-3)


def _room(tmp_path: Path) -> Path:
    box = standing_box((0.6, 0.6, 0.8), (1.0, 1.0))
    return write_room(tmp_path / "room", floor_grid(), [
        {"id": 7, "label": "chair", "source": "completed", "mesh": box,
         "observed": (box.vertices[:, 2] < 0.5).astype(np.uint8)},
        {"id": 3, "label": "table", "source": "tsdf", "mesh": standing_box((1.0, 0.5, 0.7), (2.0, 0.0))}])


def test_room_json_is_read_into_the_rooms_meshes(tmp_path: Path):
    folder = _room(tmp_path)
    room = read_room(folder / "room.json")  # the file or its folder
    assert room == read_room(folder) and room.folder == folder
    assert room.background.ply == folder / "background.ply" and room.background.faces == 2 * 40 * 40
    chair, table = room.objects
    assert (chair.object_id, chair.label, chair.source, table.source) == (7, "chair", "completed", "tsdf")
    assert chair.ply == folder / "objects" / "7-chair.ply" and chair.center == pytest.approx((1.0, 1.0, 0.4))
    assert 0.0 < chair.completed_share < 1.0 and table.completed_share == 0.0
    assert room.up == (0.0, 0.0, 1.0) and room.floor_height() == 0.0


def _broken(folder: Path, change) -> Path:
    data = json.loads((folder / "room.json").read_text())
    change(data)
    (folder / "room.json").write_text(json.dumps(data))
    return folder


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(version=2), "version 2"),
    (lambda d: d.pop("floor"), "floor"),
    (lambda d: d["meshes"][1].update(ply="objects/gone.ply"), "gone.ply does not exist"),
    (lambda d: d["meshes"][1].pop("center"), "missing center"),
    (lambda d: d["meshes"][2].update(center=[1, 2]), "'3-table': center: expected three numbers"),
    (lambda d: d["meshes"][2].update(id=7), "instance 7 is listed twice"),
    (lambda d: d["meshes"][1].update(source="guess"), "'7-chair': an object needs"),
    (lambda d: d["meshes"].pop(0), "exactly one background"),
    (lambda d: d["meshes"][0].update(kind="wall"), "kind 'wall'"),
])
def test_a_broken_room_json_names_the_file_and_what_is_wrong(tmp_path: Path, change, message: str):
    folder = _broken(_room(tmp_path), change)
    with pytest.raises(RoomError, match="room.json") as info:
        read_room(folder)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_missing_or_unreadable_room_says_how_to_make_one(tmp_path: Path):
    with pytest.raises(RoomError, match="no room here .*o2recon room SCAN --out"):
        read_room(tmp_path)
    (tmp_path / "room.json").write_text("{not json")
    with pytest.raises(RoomError, match="room.json: unreadable"):
        read_room(tmp_path)


def test_room_command_takes_the_completed_runs(tmp_path: Path):
    base = ["py", "-m", "o2recon_core", "--progress", "json", "room", "SCAN", "--out", str(tmp_path / "room")]
    assert room_argv("py", "SCAN", tmp_path / "room", run_scene=tmp_path / "all") == \
        base + ["--run-scene", str(tmp_path / "all")]
    assert room_argv("py", "SCAN", tmp_path / "room", completed=[tmp_path / "4" / "result"], faces=20000,
                     glb=True) == base + ["--completed", str(tmp_path / "4" / "result"), "--faces", "20000", "--glb"]


def test_parse_line_keeps_stray_output_as_log():
    assert parse_line('{"event": "progress", "step": 3, "total": 9}').data == {"step": 3, "total": 9}
    stray = parse_line("Warning: something printed by a library\n")
    assert stray.kind == "log" and "library" in stray.data["message"]
    assert parse_line("   \n") is None


def test_job_reports_a_crash_by_its_last_stderr_line(tmp_path: Path):
    script = tmp_path / "crash.py"
    script.write_text(textwrap.dedent("""\
        import json, sys
        print(json.dumps({"event": "log", "message": "starting"}), flush=True)
        raise RuntimeError("out of memory in the fake core")
    """))
    job = CoreJob([sys.executable, str(script)]).start()
    events = []
    assert job.wait(on_event=events.append, timeout=60) != 0
    assert [e.kind for e in events] == ["log", "exit"]
    assert job.error == "RuntimeError: out of memory in the fake core" and job.result is None


def test_job_that_cannot_start_is_an_error_not_an_exception(tmp_path: Path):
    job = CoreJob([str(tmp_path / "missing-python"), "-m", "o2recon_core"]).start()
    seen: list[str] = []
    assert job.wait(on_event=lambda e: seen.append(e.kind), timeout=10) == -1 and "cannot start" in job.error
    assert seen == ["error", "exit"]  # a blocking caller (run_blocking, the import) hears the failure


def _events_until(job: CoreJob, kind: str, timeout: float = 30.0) -> list:
    deadline, seen = time.monotonic() + timeout, []
    while not any(e.kind == kind for e in seen):
        assert time.monotonic() < deadline, f"no {kind} event: {seen}"
        seen += job.events()
        time.sleep(0.01)
    return seen


def test_cancel_returns_at_once_and_kills_a_child_that_ignores_it(tmp_path: Path):
    script = tmp_path / "stubborn.py"
    script.write_text(textwrap.dedent("""\
        import json, signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print(json.dumps({"event": "log", "message": "ready"}), flush=True)
        time.sleep(60)
    """))
    job = CoreJob([sys.executable, str(script)]).start()
    _events_until(job, "log")
    started = time.monotonic()
    job.cancel(grace_s=1.0)
    assert time.monotonic() - started < 0.2 and job.running
    assert job.wait(timeout=10) == -signal.SIGKILL and time.monotonic() - started >= 1.0
    assert job.cancelled and job.error is None


UTF8_PARENT = textwrap.dedent("""\
    import locale, sys
    from o2recon_blender.io.jobs import CoreJob
    job = CoreJob([sys.executable, sys.argv[1]]).start()
    events = []
    job.wait(on_event=events.append, timeout=20)
    print(ascii([locale.getpreferredencoding(False), [e.data["message"] for e in events if e.kind == "log"], job.error]))
""")


def test_pipes_are_utf8_under_the_c_locale(tmp_path: Path):
    """A parent and a child in the plain C locale (no UTF-8 mode): accents pass both pipes intact."""
    child = tmp_path / "child.py"
    child.write_text(textwrap.dedent("""\
        import json, sys
        print(json.dumps({"event": "log", "message": "K\u00fcche \u2713"}, ensure_ascii=False), flush=True)
        print("Fehler: \u00bbK\u00fcche.ply\u00ab fehlt", file=sys.stderr)
        sys.exit(1)
    """))
    env = {**os.environ, "LANG": "C", "LC_ALL": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0",
           "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", UTF8_PARENT, str(child)], capture_output=True, env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")
    encoding, logs, error = ast.literal_eval(proc.stdout.decode().strip())
    assert encoding.lower() not in ("utf-8", "utf8")  # the test means something: the locale is not UTF-8
    assert logs == ["K\u00fcche \u2713"] and error == "Fehler: \u00bbK\u00fcche.ply\u00ab fehlt"


def test_run_folders_resume_the_newest_checkpoint(tmp_path: Path):
    older, newer, bare = (tmp_path / f"{staging.PREFIX}{n}" for n in (3, 1, 2))
    for run, mtime in ((older, 1000), (newer, 2000)):
        checkpoint_path(run).parent.mkdir(parents=True)
        checkpoint_path(run).write_bytes(b"")
        os.utime(checkpoint_path(run), (mtime, mtime))
    bare.mkdir()
    assert staging.resumable_run(tmp_path) == newer
    assert not staging.keep_if_resumable(bare) and not bare.exists() and staging.keep_if_resumable(older)
    staging.clean_runs(tmp_path, keep=newer)
    assert staging.runs(tmp_path) == [newer]
    result = tmp_path / "result"
    staging.promote(newer, result)
    assert staging.runs(tmp_path) == [] and checkpoint_path(result).is_file()
    assert staging.resumable_run(tmp_path / "missing") is None


def test_the_panels_hidden_estimate_is_the_cores_occlusion_rule(tmp_path: Path):
    """Without amodal ground truth the panel estimates how hidden each frame is with the rule the
    core suggests sketch frames by (`masks.occluded_outline`: a nearer surface on the outline
    counts, the image border not; test_objects pins the rule itself)."""
    scene = open_scene(write_export_scene(tmp_path / "ring"))  # object 2 passes in front of object 1
    infos = object_frames(scene, 1, scene.frame_ids)
    for info in infos:
        frame = scene.rgbd(info.frame_id)
        assert not info.exact
        assert info.hidden == occluded_outline(clean_mask(frame.instance == 1), frame.depth)
    assert infos[0].hidden > 0.05 and infos[-1].hidden == 0.0  # most hidden first


def test_complete_all_stages_sketches_per_object_and_reads_results(tmp_path: Path):
    """Complete All's files: sketches staged as sketches/<id>/<frame>.png (a second staging replaces
    the first, dropping objects no longer sketched), results read per object."""
    for oid, frames in ((3, (10, 20)), (7, (5,))):
        for f in frames:
            (tmp_path / "panel" / str(oid) / "sketches").mkdir(parents=True, exist_ok=True)
            (tmp_path / "panel" / str(oid) / "sketches" / f"{f}.png").write_bytes(b"png%d" % f)
    sources = {oid: tmp_path / "panel" / str(oid) / "sketches" for oid in (3, 7)}
    root = scene_run.stage_sketches(sources, tmp_path / "all")
    assert root == tmp_path / "all" / "sketches"
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*.png")) == ["3/10.png", "3/20.png", "7/5.png"]
    assert (root / "3" / "20.png").read_bytes() == b"png20"
    scene_run.stage_sketches({7: sources[7]}, tmp_path / "all")
    assert sorted(p.name for p in root.iterdir()) == ["7"]
    assert [p.name for p in (tmp_path / "all").iterdir()] == ["sketches"]  # no leftovers of the swap
    (tmp_path / "all" / "object-7").mkdir()
    (tmp_path / "all" / "object-7" / "result.json").write_text('{"status": "ok"}')
    (tmp_path / "all" / "object-3").mkdir()
    (tmp_path / "all" / "object-3" / "result.json").write_text('{"stat')  # being written: not yet
    assert scene_run.object_results(tmp_path / "all", [3, 7, 9]) == {7: {"status": "ok"}}
