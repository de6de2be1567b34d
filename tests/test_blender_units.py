"""The add-on's `io` package, without Blender: PLY reading, the job runner, run folders, the
occlusion estimate, and that nothing in it imports bpy."""

from __future__ import annotations

import ast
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

from o2recon_blender.io import scene_run, staging
from o2recon_blender.io.jobs import CoreJob, parse_line
from o2recon_blender.io.ply import PlyError, read_ply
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
