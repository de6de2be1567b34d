"""run.py end to end on the generated small scene: with a stand-in core (fast), and with the real
core at a tiny iteration count (slow).

`python run.py` imports the scan, completes one object through the core's subprocess, places it,
saves a .blend and renders a preview; the .blend is reopened in a fresh process. The Blender
process must not have imported torch at the end (checked inside that process).
"""

from __future__ import annotations

import importlib.util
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

pytest.importorskip("bpy")

from o2recon_core.objects import list_objects  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[1]

RUN_AND_CHECK_TORCH = textwrap.dedent("""\
    import runpy, sys
    sys.argv = sys.argv[1:]
    code = 0
    try:
        runpy.run_path(sys.argv[0], run_name="__main__")
    except SystemExit as exc:
        code = exc.code
    print("TORCH_IN_BLENDER", "torch" in sys.modules)
    sys.exit(code)
""")

REOPEN = textwrap.dedent("""\
    import bpy, json, sys
    import numpy as np
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    out = []
    for obj in bpy.data.collections[sys.argv[2]].objects:
        co = np.zeros(len(obj.data.vertices) * 3, np.float32)
        obj.data.vertices.foreach_get("co", co)
        M = np.array(obj.matrix_world)
        world = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
        out.append({"name": obj.name, "id": obj.get("o2r_object_id"), "result": obj.get("o2r_result"),
                    "source": obj.get("o2r_source"), "observed": "observed" in obj.data.attributes,
                    "location": list(obj.location), "min": world.min(0).tolist(), "max": world.max(0).tolist(),
                    "faces": len(obj.data.polygons), "colors": "Col" in obj.data.color_attributes})
    images = {c.data.background_images[0].image for c in bpy.data.objects if c.type == "CAMERA" and "o2r_frame" in c}
    points = [o for o in bpy.data.objects if o.type == "MESH" and "instance" in o.data.attributes]
    print("OBJECTS", json.dumps({"objects": out, "backgrounds": [
        {"packed": i.packed_file is not None, "file": bpy.path.abspath(i.filepath)} for i in images],
        "points_hidden": [o.hide_render for o in points]}))
""")


def _reopen(blend: Path, collection: str = "O2-Recon objects") -> dict:
    proc = subprocess.run([sys.executable, "-c", REOPEN, str(blend), collection], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.split("OBJECTS", 1)[1])


def _fake_core(tmp_path: Path) -> Path:
    """A stand-in core interpreter (see test_blender_addon.py)."""
    from test_blender_addon import FAKE_CORE

    fake = tmp_path / "python"
    fake.write_text(f"#!{sys.executable}\n" + FAKE_CORE)
    fake.chmod(0o755)
    return fake


def _run_py(*args: str) -> subprocess.CompletedProcess:
    """run.py in a fresh interpreter that reports whether it imported torch."""
    return subprocess.run([sys.executable, "-c", RUN_AND_CHECK_TORCH, str(REPO / "run.py"), *args],
                          capture_output=True, text=True, timeout=300)


def test_run_py_with_a_fake_core_saves_every_object(small_scene: Path, tmp_path: Path):
    """The headless flow for two objects, fast; the camera backgrounds link the scan's frames."""
    fake = _fake_core(tmp_path)
    ids = [o.id for o in list_objects(open_scene(small_scene)) if o.usable][:2]
    out = tmp_path / "fake.blend"
    proc = _run_py(str(small_scene), "--objects", *map(str, ids), "--simulate-sketch", "--out", str(out),
                   "--python", str(fake), "--hide-points")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "TORCH_IN_BLENDER False" in proc.stdout
    saved = _reopen(out)
    placed = saved["objects"]
    assert sorted(p["id"] for p in placed) == ids
    assert all(np.allclose(p["location"], [1.0, 2.0, 0.5]) for p in placed)
    backgrounds = saved["backgrounds"]
    assert len(backgrounds) >= 2 and not any(b["packed"] for b in backgrounds)
    assert all(Path(b["file"]).resolve().parent == (small_scene / "color").resolve() for b in backgrounds)
    bad = subprocess.run([sys.executable, str(REPO / "run.py"), str(small_scene), "--objects", "12345",
                          "--simulate-sketch", "--out", str(tmp_path / "bad.blend"), "--python", str(fake)],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "no object(s) [12345]" in bad.stderr


@pytest.mark.slow  # ~15 s on a loaded 2-core machine, as the fake-core run above: bpy, the scan, the listing
def test_run_py_room_builds_the_room_and_imports_it_as_meshes(small_scene: Path, tmp_path: Path, monkeypatch):
    """`--objects all --room`: run-scene, then `o2recon room --run-scene WORK` (a stand-in core writes
    a contract-shaped room of run-scene's meshes), then the room imported in place of the points:
    the background and each completed object in "Room", origin at its centre."""
    monkeypatch.setenv("FAKE_CORE_TESTS", str(REPO / "tests"))
    ids = [o.id for o in list_objects(open_scene(small_scene)) if o.usable][:2]
    sketches = tmp_path / "sketches"
    for oid in ids:
        (sketches / str(oid)).mkdir(parents=True)
        (sketches / str(oid) / "0.png").write_bytes(b"png")  # the fake core only lists the folders
    out, work = tmp_path / "room.blend", tmp_path / "work"
    proc = _run_py(str(small_scene), "--objects", "all", "--sketch-dir", str(sketches), "--out", str(out),
                   "--work", str(work), "--python", str(_fake_core(tmp_path)), "--room")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "TORCH_IN_BLENDER False" in proc.stdout
    (room_json,) = work.glob("*/room/room.json")
    assert f"imported the room {room_json.parent}" in proc.stdout
    saved = _reopen(out, "Room")
    by_source = {}
    for obj in saved["objects"]:
        by_source.setdefault(obj["source"], []).append(obj)
    assert len(by_source["background"]) == 1 and sorted(o["id"] for o in by_source["completed"]) == ids
    assert all(o["observed"] and o["faces"] > 0 for o in saved["objects"])
    assert all(np.allclose(o["location"], [1.0, 2.0, 0.5]) for o in by_source["completed"])  # the fake mesh's centre
    assert saved["points_hidden"] == [True]


def test_run_py_room_options_need_room(capsys):
    spec = importlib.util.spec_from_file_location("run_py", REPO / "run.py")
    run_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_py)
    assert run_py.parse_args(["S", "--objects", "all", "--simulate-sketch", "--out", "o.blend", "--room",
                              "--faces", "100"]).faces == 100
    with pytest.raises(SystemExit) as info:
        run_py.parse_args(["S", "--objects", "all", "--simulate-sketch", "--out", "o.blend", "--faces", "100"])
    assert info.value.code == 2 and "add --room" in capsys.readouterr().err


def test_run_py_packs_images_when_asked(small_scene: Path, tmp_path: Path):
    oid = next(o.id for o in list_objects(open_scene(small_scene)) if o.usable)
    sizes = {}
    for pack in (False, True):
        out = tmp_path / f"pack-{pack}.blend"
        proc = _run_py(str(small_scene), "--objects", str(oid), "--simulate-sketch", "--out", str(out),
                       "--python", str(_fake_core(tmp_path)), *(["--pack-images"] if pack else []))
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        backgrounds = _reopen(out)["backgrounds"]
        assert len(backgrounds) >= 2 and all(b["packed"] == pack for b in backgrounds)
        sizes[pack] = out.stat().st_size
    frames = sum(p.stat().st_size for p in (small_scene / "color").iterdir())
    assert sizes[True] > sizes[False] + 0.1 * frames, sizes  # the packed frames are in the file


def test_ctrl_c_keeps_the_checkpoint_and_the_next_run_resumes(small_scene: Path, tmp_path: Path):
    oid = next(o.id for o in list_objects(open_scene(small_scene)) if o.usable)
    out, work = tmp_path / "stopped.blend", tmp_path / "work"
    argv = [sys.executable, str(REPO / "run.py"), str(small_scene), "--objects", str(oid), "--simulate-sketch",
            "--out", str(out), "--work", str(work), "--python", str(_fake_core(tmp_path)), "--iters", "200"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "FAKE_CORE_STEP_S": "0.05"})
    deadline = time.monotonic() + 240
    while not list(work.glob(f"*/{oid}")):  # made just before the core starts
        assert time.monotonic() < deadline and proc.poll() is None, "run.py never started the core"
        time.sleep(0.1)
    time.sleep(2.0)  # some steps into training
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "KeyboardInterrupt" in err
    (run,) = work.glob("*/*/.run-*")
    assert int((run / "train" / "checkpoint.pt").read_text()) > 0 and not out.exists()
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert f"resuming the stopped run in {run}" in again.stdout
    assert json.loads((run.parent / "result" / "views.json").read_text())["resumed_from"] > 0


@pytest.mark.slow  # ~95 s on a loaded 2-core machine: the core trains, meshes and evaluates
def test_run_py_completes_places_and_saves(small_scene: Path, tmp_path: Path):
    scene = open_scene(small_scene)
    target = max((o for o in list_objects(scene) if o.usable), key=lambda o: o.occlusion or 0.0)
    out, preview = tmp_path / "scene.blend", tmp_path / "preview.png"
    proc = subprocess.run(
        [sys.executable, "-c", RUN_AND_CHECK_TORCH, str(REPO / "run.py"), str(small_scene), "--objects",
         str(target.id), "--simulate-sketch", "--out", str(out), "--iters", "30", "--set", "extract.resolution=64",
         "--render", str(preview)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "TORCH_IN_BLENDER False" in proc.stdout
    assert preview.stat().st_size > 1000 and preview.with_name("preview-lifted.png").stat().st_size > 1000

    (placed,) = _reopen(out)["objects"]
    assert placed["id"] == target.id and placed["faces"] > 0 and placed["colors"]
    result = Path(placed["result"])
    from o2recon_blender.io.ply import read_ply

    mesh = read_ply(result / "mesh.ply")  # placed where the core put it, in world coordinates
    center = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    np.testing.assert_allclose(placed["location"], center, atol=1e-5)  # origin at the completed mesh's middle
    np.testing.assert_allclose(placed["min"], mesh.vertices.min(0), atol=1e-4)
    np.testing.assert_allclose(placed["max"], mesh.vertices.max(0), atol=1e-4)
    gt = read_ply(small_scene / "gt" / "complete" / f"{target.id}.ply").vertices
    assert np.all(center > gt.min(0) - 0.1) and np.all(center < gt.max(0) + 0.1)
    assert not list(result.parent.glob(".run-*"))


@pytest.mark.slow  # ~2-4 min on a loaded 2-core machine: run-scene trains and meshes every occluded object
def test_run_py_objects_all_places_every_occluded_object(small_scene: Path, tmp_path: Path):
    """`--objects all` is Complete All: one run-scene, every mesh it finishes placed; a re-run resumes
    (run-scene skips the finished objects) and places the same objects again."""
    out, work = tmp_path / "all.blend", tmp_path / "work"
    argv = [str(small_scene), "--objects", "all", "--simulate-sketch", "--out", str(out), "--work", str(work),
            "--iters", "3", "--set", "rays.rays_per_iter=32", "--set", "extract.resolution=32"]
    proc = _run_py(*argv)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "TORCH_IN_BLENDER False" in proc.stdout
    (scene_path,) = work.glob("*/all/scene.json")
    scene_json = json.loads(scene_path.read_text())
    chosen = [o["id"] for o in scene_json["objects"]]
    occluded = sorted(o.id for o in list_objects(open_scene(small_scene))
                      if o.usable and o.occlusion is not None and o.occlusion >= 0.2)
    assert sorted(chosen) == occluded and len(chosen) >= 2
    placed = _reopen(out)["objects"]
    assert sorted(p["id"] for p in placed) == sorted(chosen)
    for p in placed:
        assert p["faces"] > 0 and Path(p["result"]).name == f"object-{p['id']}"
        from o2recon_blender.io.ply import read_ply

        mesh = read_ply(Path(p["result"]) / "mesh.ply")
        np.testing.assert_allclose(p["location"], (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, atol=1e-5)
    again = _run_py(*argv)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    last = json.loads(scene_path.read_text())["runs"][-1]
    assert last["skipped"] == len(chosen) and last["ran"] == 0
    assert sorted(p["id"] for p in _reopen(out)["objects"]) == sorted(chosen)
