"""`o2recon run-scene`: which objects, the scene summary, and completing a small generated scene
with resume after a partial run and after an interrupt (Ctrl-C), on the local pool and on Ray."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from o2recon_core.cli import main
from o2recon_core.contract import RESULT_JSON, object_work
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.fileio import write_json
from o2recon_core.objects import ObjectSummary, is_occluded, list_objects
from o2recon_core.run.overview import PALETTE
from o2recon_core.run.scene import SceneOptions, _entry_json, _Entry, choose_objects
from o2recon_core.scan import open_scene

TINY = ["rays.rays_per_iter=32", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
        "schedule.stage1_iters=2", "checkpoint_every=0", "extract.resolution=32"]
SETS = sum([["--set", s] for s in TINY], [])


def _summary(oid: int, occlusion: float | None, usable: bool = True) -> ObjectSummary:
    return ObjectSummary(id=oid, label=f"thing{oid}", frames=20 if usable else 2, visible_px=100,
                         occlusion=occlusion, usable=usable)


def test_occluded_usable_objects_are_chosen_unless_named_or_sketched(tmp_path: Path) -> None:
    scan = [_summary(1, 0.5), _summary(2, 0.1), _summary(3, 0.9, usable=False), _summary(4, 0.2), _summary(5, None)]
    assert [s.id for s in choose_objects(scan, SceneOptions(), tmp_path)] == [1, 4]
    assert [s.id for s in choose_objects(scan, SceneOptions(min_occlusion=0.05), tmp_path)] == [1, 2, 4]
    assert [s.id for s in choose_objects(scan, SceneOptions(objects=[5, 2, 5]), tmp_path)] == [2, 5]
    with pytest.raises(ConfigError, match="no object 9: it does not exist in the instance images; usable objects: 1 \\(thing1\\)"):
        choose_objects(scan, SceneOptions(objects=[9]), tmp_path)
    with pytest.raises(ConfigError, match="3 \\(thing3, 2 frames\\)"):
        choose_objects(scan, SceneOptions(objects=[3]), tmp_path)
    for oid in ("2", "3", "5"):  # a person sketched 2, 3 and 5; 3 cannot be reconstructed
        (tmp_path / "sketches" / oid).mkdir(parents=True)
    sketched = SceneOptions(sketch_root=tmp_path / "sketches")
    assert [s.id for s in choose_objects(scan, sketched, tmp_path)] == [2, 5]
    with pytest.raises(ConfigError, match="no such sketch folder"):
        choose_objects(scan, SceneOptions(sketch_root=tmp_path / "none"), tmp_path)
    real_scan = [_summary(1, None), _summary(2, None)]
    with pytest.raises(ConfigError, match="no amodal ground truth"):
        choose_objects(real_scan, SceneOptions(), tmp_path)
    with pytest.raises(O2ReconError, match="at least 95% hidden"):
        choose_objects(scan, SceneOptions(min_occlusion=0.95), tmp_path)


def test_scene_summary_lines_come_from_each_objects_result(tmp_path: Path) -> None:
    metrics = {"o2recon": {"complete": {"fscore": 0.5, "chamfer_cm": 4.0}}}
    write_json(object_work(tmp_path, 1) / RESULT_JSON, {
        "status": "ok", "peak_rss_mb": 300.0, "node": "n1",
        "summary": {"mesh": str(object_work(tmp_path, 1) / "mesh.ply"), "iterations": 7,
                    "timings": {"total_s": 12.5}, "metrics": metrics}})
    write_json(object_work(tmp_path, 2) / RESULT_JSON, {"status": "interrupted", "summary": {"iterations": 3}})
    write_json(object_work(tmp_path, 3) / RESULT_JSON, {"status": "failed", "error": "ConfigError: no sketch"})
    lines = [_entry_json(tmp_path, _Entry(_summary(i, 0.3), {}, runs=i)) for i in (1, 2, 3, 4)]
    assert lines[0] == {"id": 1, "label": "thing1", "occlusion": 0.3, "status": "ok", "runs": 1, "work": "object-1",
                        "time_s": 12.5, "iterations": 7, "peak_rss_mb": 300.0, "node": "n1",
                        "mesh": "object-1/mesh.ply", "metrics": metrics}
    assert (lines[1]["status"], lines[1]["iterations"]) == ("interrupted", 3)
    assert (lines[2]["status"], lines[2]["error"]) == ("failed", "ConfigError: no sketch")
    assert lines[3]["status"] == "not run"


def _occluded(scene: Path) -> list[int]:
    return [s.id for s in list_objects(open_scene(scene)) if is_occluded(s)]


def _overview_colours(png: Path) -> int:
    """How many completed-object palette colours scene.png shows (shaded: hue kept, so compare ratios)."""
    rgb = np.asarray(Image.open(png).convert("RGB")).reshape(-1, 3).astype(float)
    found = 0
    for colour in PALETTE[:3]:
        c = np.asarray(colour, float)
        scale = (rgb @ c) / (c @ c)
        close = np.linalg.norm(rgb - scale[:, None] * c, axis=1) < 12
        found += int(np.count_nonzero(close & (scale > 0.3)) > 200)
    return found


@pytest.mark.slow
def test_run_scene_completes_every_occluded_object_and_keeps_finished_ones(small_scene: Path, tmp_path: Path) -> None:
    work = tmp_path / "work"
    common = ["--progress", "quiet", "run-scene", str(small_scene), "--work", str(work), "--simulate-sketch",
              "--iters", "3", "--no-metrics", *SETS]
    occluded = _occluded(small_scene)
    assert len(occluded) >= 2
    first = occluded[0]
    assert main([*common, "--objects", str(first)]) == 0  # as if stopped after the first object
    mesh = object_work(work, first) / "mesh.ply"
    stamp = mesh.stat().st_mtime_ns
    assert main([*common, "--jobs", "2"]) == 0
    summary = json.loads((work / "scene.json").read_text())
    assert [o["id"] for o in summary["objects"]] == occluded and summary["selection"]["rule"] == "occluded"
    assert all(o["status"] == "ok" and o["runs"] == 1 and o["iterations"] == 3 for o in summary["objects"])
    assert mesh.stat().st_mtime_ns == stamp  # the finished object was not run again
    assert [(r["ran"], r["skipped"]) for r in summary["runs"]] == [(1, 0), (len(occluded) - 1, 1)]
    assert summary["runs"][-1]["execution"]["jobs"] == 2 and summary["runs"][-1]["executor"]["executor"] == "local"
    for o in summary["objects"]:
        assert (work / o["mesh"]).is_file() and (object_work(work, o["id"]) / "views.npz").is_file()
    assert summary["overview"] == "scene.png" and _overview_colours(work / "scene.png") == min(3, len(occluded))
    # other settings: nothing is reused
    assert main([*common, "--set", "extract.resolution=24", "--objects", str(first)]) == 0
    assert mesh.stat().st_mtime_ns != stamp


def _follow(proc: subprocess.Popen, until) -> list[dict]:
    events = []
    for line in proc.stdout:
        events.append(json.loads(line))
        if until(events[-1]):
            break
    return events


@pytest.mark.slow
def test_an_interrupted_run_scene_resumes_on_ray_without_redoing_finished_objects(small_scene: Path,
                                                                                 tmp_path: Path) -> None:
    pytest.importorskip("ray")
    work = tmp_path / "work"
    first, second = _occluded(small_scene)[:2]
    argv = [sys.executable, "-m", "o2recon_core", "--progress", "json", "run-scene", str(small_scene),
            "--work", str(work), "--objects", str(first), str(second), "--simulate-sketch", "--no-metrics",
            "--iters", "120", *SETS]
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    # SIGINT as a terminal's: a shell that starts the tests in the background (`pytest &`) makes
    # them ignore it, and an ignored signal stays ignored in every process they start
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=env, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = _follow(proc, lambda e: e.get("message", "").startswith(f"object {second} "))  # the second starts
    assert any(e.get("message", "").startswith(f"object {first} (") and " done in " in e["message"] for e in seen)
    _follow(proc, lambda e: e["event"] == "progress" and e["stage"] == "train" and e["step"] >= 20)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in the terminal: the whole process group
    proc.stdout.read()
    assert proc.wait(timeout=120) == 130
    stopped = {o["id"]: o for o in json.loads((work / "scene.json").read_text())["objects"]}
    assert stopped[first]["status"] == "ok" and stopped[second]["status"] == "interrupted"
    assert 20 <= stopped[second]["iterations"] < 120
    mesh, views = object_work(work, first) / "mesh.ply", object_work(work, second) / "views.npz"
    stamps = mesh.stat().st_mtime_ns, views.stat().st_mtime_ns

    again = subprocess.run([*argv, "--executor", "ray"], capture_output=True, text=True, env=env, timeout=900)
    assert again.returncode == 0, again.stderr[-2000:]
    events = [json.loads(line) for line in again.stdout.splitlines()]  # Ray leaves stdout to the JSON lines
    assert any(e.get("message") == f"object {second} ({stopped[second]['label']}, "
               f"{stopped[second]['occlusion']:.0%} hidden): resuming from its checkpoint" for e in events)
    summary = json.loads((work / "scene.json").read_text())
    done = {o["id"]: o for o in summary["objects"]}
    assert done[first]["runs"] == 1 and done[second]["runs"] == 2
    assert done[second]["status"] == "ok" and done[second]["iterations"] == 120
    assert (mesh.stat().st_mtime_ns, views.stat().st_mtime_ns) == stamps  # kept; its views reused, not re-made
    run = summary["runs"][-1]
    assert (run["ran"], run["skipped"]) == (1, 1) and run["executor"]["executor"] == "ray"
    assert summary["runs"][0]["interrupted_by_user"] and (work / "scene.png").is_file()
