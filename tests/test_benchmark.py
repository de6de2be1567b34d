"""Benchmark: fixed suites, resume, reports and figure, and `full` without a CLIP model.

The units here run in-process on hand-made prepared objects (a box seen from a few cameras)
with a fake method registered by the test: no scene generation and no training, so this file
stays within a few seconds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from o2recon_core.benchmark import methods as registry
from o2recon_core.benchmark.figures import write_figure
from o2recon_core.benchmark.methods import Method, RunSettings, UnitInputs
from o2recon_core.benchmark.report import collect, markdown
from o2recon_core.benchmark.runner import ObjectRecord, run_units, unit_path
from o2recon_core.benchmark.suites import SUITES, get_suite, pick_objects
from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.errors import ConfigError
from o2recon_core.fileio import save_npz
from o2recon_core.progress import QUIET
from o2recon_core.views import ObjectViews


@dataclass
class _Summary:
    id: int
    occlusion: float | None
    usable: bool = True


def test_suites_are_fixed_and_pick_deterministically() -> None:
    small, full = get_suite("small"), get_suite("full")
    assert [s.seed for s in small.scenes] == [0] and small.scenes[0].small and small.scenes[0].noise
    assert small.objects_per_scene == 2 and small.iterations == full.iterations == 800 and small.budget_s == 900
    assert len(full.scenes) >= 4 and len(full.scenes) * full.objects_per_scene >= full.min_objects >= 20
    assert all(s.noise for s in full.scenes) and len({s.name for s in full.scenes}) == len(full.scenes)
    candidates = [_Summary(1, 0.5), _Summary(2, 0.1), _Summary(3, 0.9, usable=False), _Summary(4, 0.5),
                  _Summary(5, None), _Summary(6, 0.7), _Summary(7, 0.95)]
    picks = [pick_objects(small, list(reversed(candidates)), {1, 2, 3, 4, 5, 6}) for _ in range(2)]
    assert picks[0] == picks[1] == [6, 1]  # 7 lacks ground truth, 3 is unusable, 1 before 4 on a tie
    with pytest.raises(ConfigError):
        get_suite("medium")
    assert set(SUITES) == {"small", "full"}


def _prepared_object(out: Path, object_id: int) -> ObjectRecord:
    """A 10 cm box seen by three cameras, laid out as `prepare_suite` leaves an object."""
    scene, folder = "fake", out / "objects" / "fake" / str(object_id)
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    (out / "gt").mkdir(parents=True, exist_ok=True)
    box.export(out / "gt" / f"{object_id}-complete.ply")
    top = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] > 0.5])
    top.export(out / "gt" / f"{object_id}-visible.ply")
    K = Intrinsics(40.0, 40.0, 15.5, 11.5, 32, 24)
    poses = np.stack([look_at(np.array([np.cos(a), np.sin(a), 0.5]), np.zeros(3)) for a in (0.0, 2.0, 4.0)])
    n = len(poses)
    masks = np.zeros((n, 24, 32), bool)
    masks[:, 8:16, 12:20] = True
    views = ObjectViews(object_id=object_id, label="box", scene_path=str(out), frame_ids=[0, 1, 2],
                        intrinsics=K, poses=poses, colors=np.full((n, 24, 32, 3), 128, np.uint8),
                        depths=np.where(masks, 1.0, 0.0).astype(np.float32), visible_masks=masks,
                        updated_masks=masks.copy(), center=np.zeros(3), scale=0.1)
    views.save(folder / "views")
    save_npz(folder / "sketches.npz", **{"1": masks[1]})
    save_npz(folder / "amodal.npz", amodal=masks)
    save_npz(folder / "visible_points.npz", points=top.vertices.astype(np.float32))
    return ObjectRecord(scene=scene, object_id=object_id, label="box", occlusion=0.4,
                        folder=str(folder.relative_to(out)), complete_gt=f"gt/{object_id}-complete.ply",
                        visible_gt=f"gt/{object_id}-visible.ply")


@pytest.fixture()
def fake_method(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, str]]:
    """Registers `fake` (points of a box 7 cm off the truth) and `v4` stand-ins that record their calls."""
    calls: list[tuple[int, str]] = []

    def make(name: str, offset: float):
        def run(inputs: UnitInputs) -> Path:
            assert 1 in inputs.sketches  # the object's shared sketches reach every method
            calls.append((inputs.views.object_id, name))
            path = inputs.work / "points.ply"  # a sparse cloud keeps the scoring fast
            box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
            trimesh.PointCloud(box.sample(2000, seed=0) + (offset, 0, 0)).export(path)
            return path
        return run

    monkeypatch.setitem(registry.METHODS, "fake", Method("fake", "test stand-in", make("fake", 0.07)))
    monkeypatch.setitem(registry.METHODS, "v4", Method("v4", "test stand-in", make("v4", 0.0)))
    return calls


def test_resume_skips_finished_units_and_full_is_not_run_without_clip(tmp_path: Path, fake_method) -> None:
    records = [_prepared_object(tmp_path, 3), _prepared_object(tmp_path, 5)]
    settings = RunSettings(iterations=10)
    first = run_units(records, ["fake", "full"], settings, tmp_path, QUIET, isolate=False)
    assert fake_method == [(3, "fake"), (5, "fake")]
    assert first.not_run == {"full": "not run (no CLIP model)"} and (first.ran, first.failed) == (2, 0)
    assert not unit_path(tmp_path, records[0], "full").exists()

    unit_path(tmp_path, records[1], "fake").unlink()  # as if interrupted during the second object
    listed = run_units(records, ["fake"], settings, tmp_path, QUIET, isolate=False, report_only=True)
    assert (listed.ran, listed.skipped, len(fake_method)) == (0, 1, 2)
    second = run_units(records, ["fake", "v4"], settings, tmp_path, QUIET, isolate=False)
    assert fake_method[2:] == [(3, "v4"), (5, "fake"), (5, "v4")]
    assert (second.ran, second.skipped) == (3, 1)
    run_units(records, ["fake"], settings, tmp_path, QUIET, force=True, isolate=False)
    assert fake_method[5:] == [(3, "fake"), (5, "fake")]
    run_units(records, ["fake"], RunSettings(iterations=20), tmp_path, QUIET, isolate=False)
    assert fake_method[7:] == [(3, "fake"), (5, "fake")]  # another budget: nothing to reuse
    unit = json.loads(unit_path(tmp_path, records[0], "fake").read_text())
    assert unit["status"] == "ok" and 0.5 < unit["complete"]["fscore"] < 1.0
    assert unit["visible"]["precision"] < unit["complete"]["precision"]  # the visible GT lacks sides


def test_reports_and_figure_from_a_results_set(tmp_path: Path, fake_method) -> None:
    records = [_prepared_object(tmp_path, 3)]
    settings = RunSettings(iterations=10)
    suite = get_suite("small")
    summary = run_units(records, ["fake", "v4", "full"], settings, tmp_path, QUIET, isolate=False,
                        eval_max_points=suite.eval_max_points)
    results = collect(tmp_path, suite, records, summary.methods, summary.not_run, settings)
    assert results["averages"]["full"] == {"status": "not run (no CLIP model)"}
    assert results["averages"]["v4"]["complete"]["fscore"] > results["averages"]["fake"]["complete"]["fscore"]
    assert {"cpu", "cores", "ram_gb"} <= set(results["machine"]) and "torch" in results["versions"]
    records.append(_prepared_object(tmp_path, 5))
    run_units(records, ["fake"], settings, tmp_path, QUIET, isolate=False, eval_max_points=suite.eval_max_points)
    partial = collect(tmp_path, suite, records, ["fake", "v4"], {}, settings)
    assert partial["averaged_over"] == ["fake/3"]  # v4 has not run on object 5 yet: rows compare
    assert (partial["averages"]["fake"]["n"], partial["averages"]["fake"]["finished"]) == (1, 2)
    other = collect(tmp_path, suite, records, ["v4"], {}, RunSettings(iterations=99))
    assert other["averages"]["v4"]["n"] == 0 and other["objects"][0]["units"] == {}  # no mixing of budgets
    text = markdown(results)
    assert "| full | not run (no CLIP model) |" in text
    assert "paper F@5cm" in text and "| v4 |" in text and "| fake/3 | box | 0.40 |" in text
    png = tmp_path / "results.png"
    write_figure(tmp_path, results, png)
    image = Image.open(png)
    assert image.width > 1000 and png.stat().st_size < 500_000
    row = np.asarray(image.convert("RGB"))[260:, :]
    assert (row < 200).any()  # rendered points, not a blank grid


def test_learned_variants_share_the_budget_and_differ_only_in_their_switches() -> None:
    from o2recon_core.benchmark.learned import train_config
    from o2recon_core.train.config import make_config

    base = make_config("fast")
    settings = RunSettings(iterations=100, train_overrides={"extract_resolution": 64}, clip_path=Path("/clip"))
    configs = {name: train_config(registry.Variant(*flags), settings) for name, flags in
               {"v3": (True, True, False, False), "v4": (True, True, True, False),
                "full": (True, True, True, True)}.items()}
    assert [c.field.sdf.cascade for c in configs.values()] == [False, True, True]
    assert [c.semantic.clip_path for c in configs.values()] == [None, None, "/clip"]
    assert {c.schedule.iters for c in configs.values()} == {100}
    assert {c.schedule.stage1_iters for c in configs.values()} == {round(base.schedule.stage1_iters * 100 / base.schedule.iters)}
    assert {c.extract_resolution for c in configs.values()} == {64}
    suite = get_suite("full")  # the suites' single MLP has the cascade's size, and resumes
    plain = train_config(registry.Variant(True, True, False, False),
                         RunSettings.from_json(json.loads(json.dumps(RunSettings(train_overrides=suite.train_overrides).to_json()))))
    assert (plain.field.sdf.plain_hidden, plain.field.sdf.plain_layers, plain.field.sdf.plain_skip) == (
        base.field.sdf.hidden, base.field.sdf.coarse_layers + base.field.sdf.fine_layers, (3,))


def test_parallel_isolated_units_each_report_their_own_process(tmp_path: Path) -> None:
    """`jobs=2`: two real `tsdf` units run as child processes at once; each result carries its
    own peak memory and the finished set resumes as usual."""
    records = [_prepared_object(tmp_path, 3), _prepared_object(tmp_path, 5)]
    summary = run_units(records, ["tsdf"], RunSettings(), tmp_path, QUIET, jobs=2)
    assert (summary.ran, summary.failed) == (2, 0)
    units = [json.loads(unit_path(tmp_path, r, "tsdf").read_text()) for r in records]
    assert [u["object"] for u in units] == ["fake/3", "fake/5"]
    assert all(u["status"] == "ok" and u["peak_rss_mb"] > 50 and 0 <= u["complete"]["fscore"] <= 1 for u in units)
    again = run_units(records, ["tsdf"], RunSettings(), tmp_path, QUIET, jobs=2)
    assert (again.ran, again.skipped) == (0, 2)
