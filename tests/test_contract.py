"""The run contract (`o2recon_core.contract`): one module both processes import, torch-free, and the
Blender side's reader following the events of a real `o2recon run-scene`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from o2recon_core import contract
from o2recon_core.contract import FINISHED, OK, RESULT_JSON, STARTED, ObjectEvent
from o2recon_core.objects import list_objects
from o2recon_core.scan import open_scene

REPO = Path(__file__).resolve().parents[1]

NO_TORCH = textwrap.dedent("""\
    import sys
    import o2recon_core, o2recon_core.contract
    import o2recon_blender.io.scene_run, o2recon_blender.io.staging
    print(sorted(m for m in ("torch", "bpy") if m in sys.modules))
""")


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def test_the_contract_and_the_blender_side_that_reads_it_import_without_torch() -> None:
    proc = subprocess.run([sys.executable, "-c", NO_TORCH], capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_both_sides_use_the_one_contract_module() -> None:
    from o2recon_blender.io import scene_run, staging
    from o2recon_core.run import scene
    from o2recon_core.train import checkpoint
    from o2recon_core import views, workfolder

    assert scene_run.object_work is contract.object_work is scene.object_work
    assert scene_run.RESULT_JSON is contract.RESULT_JSON is scene.RESULT_JSON
    assert scene_run.ObjectEvent is contract.ObjectEvent is scene.ObjectEvent
    assert staging.checkpoint_path is contract.checkpoint_path is checkpoint.checkpoint_path
    assert (views.VIEWS_NPZ, views.VIEWS_JSON, workfolder.LOCK_FILE) == (contract.VIEWS_NPZ, contract.VIEWS_JSON,
                                                                         contract.LOCK_FILE)
    assert contract.object_work("/w", 7) == Path("/w/object-7")
    assert contract.checkpoint_path("/w") == Path("/w/train/checkpoint.pt")


def test_an_object_event_round_trips_and_a_malformed_one_is_refused() -> None:
    from o2recon_blender.io.jobs import parse_line
    from o2recon_blender.io.scene_run import object_event

    done = ObjectEvent(FINISHED, 4, "table", 0.25, contract.INTERRUPTED)
    assert ObjectEvent.from_json(done.to_json()) == done
    assert object_event(parse_line(json.dumps({**done.to_json(), "message": "m"}))) == done
    with pytest.raises(ValueError, match="a finished object has one of ok, interrupted, failed"):
        ObjectEvent(FINISHED, 4, "table")
    with pytest.raises(ValueError, match="phase 'begun'"):
        ObjectEvent("begun", 4, "table")
    with pytest.raises(ValueError, match="not an object event"):
        ObjectEvent.from_json({"phase": STARTED})
    assert object_event(parse_line('{"event": "object", "phase": "started"}')) is None  # malformed: text only
    assert object_event(parse_line('{"event": "log", "message": "object 4 (table): starting"}')) is None


@pytest.mark.slow  # ~15 s: one object trained for 2 iterations, in the core's own processes
def test_the_blender_reader_follows_a_real_run_scene(small_scene: Path, tmp_path: Path) -> None:
    """The add-on's job runner starts the real `run-scene`; its reader finds the object's start and
    end in the events, and its result file where the contract says."""
    from o2recon_blender.io import scene_run
    from o2recon_blender.io.jobs import CoreJob, core_env

    summary = next(s for s in list_objects(open_scene(small_scene)) if s.usable)
    work = tmp_path / "work"
    tiny = ["rays.rays_per_iter=32", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
            "schedule.stage1_iters=2", "checkpoint_every=0", "extract.resolution=16"]
    argv = [sys.executable, "-m", "o2recon_core", "--progress", "json", "run-scene", str(small_scene),
            "--work", str(work), "--objects", str(summary.id), "--no-inpaint", "--no-baseline", "--no-metrics",
            "--iters", "2", *sum([["--set", s] for s in tiny], [])]
    job = CoreJob(argv, env=core_env({"PYTHONPATH": str(REPO)})).start()
    seen: list[ObjectEvent] = []
    job.wait(on_event=lambda e: seen.append(scene_run.object_event(e)), timeout=300)
    assert job.returncode == 0, job.error
    assert [e for e in seen if e is not None] == [
        ObjectEvent(STARTED, summary.id, summary.label, summary.occlusion),
        ObjectEvent(FINISHED, summary.id, summary.label, summary.occlusion, OK)]
    results = scene_run.object_results(work, [summary.id])
    assert results[summary.id]["status"] == OK
    assert (contract.object_work(work, summary.id) / RESULT_JSON).is_file()
    assert Path(results[summary.id]["summary"]["mesh"]) == contract.object_work(work, summary.id) / contract.MESH_PLY
