"""Benchmark: fixed suites, resume, reports and figure, `full` without a CLIP model, and the
fidelity suite: its picks, its `o2recon` method (the default `o2recon run`) and its checks.

The units here run in-process on hand-made prepared objects (a box seen from a few cameras)
with a fake method registered by the test, and the checks run on made-up results: no scene
generation and no training, so this file stays within a few seconds. One end-to-end run on a
small scene with a few iterations is marked slow.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from o2recon_core.benchmark import methods as registry
from o2recon_core.benchmark import run_benchmark
from o2recon_core.benchmark.acceptance import Rules, check_lines, compare, summary_lines
from o2recon_core.benchmark.figures import write_figure
from o2recon_core.benchmark.inputs import RunSettings, UnitInputs
from o2recon_core.benchmark.methods import Method
from o2recon_core.benchmark.report import collect, markdown
from o2recon_core.benchmark.runner import ObjectRecord, run_units, unit_path
from o2recon_core.benchmark.suites import HELDOUT_SEEDS, MIN_OCCLUSION, SUITES, SceneSpec, get_suite, pick_objects
from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.errors import ConfigError
from o2recon_core.fileio import save_npz
from o2recon_core.progress import QUIET
from o2recon_core.run.executors import Execution
from o2recon_core.synth.layout import FIRST_CURVED_SEED
from o2recon_core.views import ObjectViews


@dataclass
class _Summary:
    id: int
    occlusion: float | None
    usable: bool = True


def test_suites_are_fixed_and_pick_deterministically() -> None:
    small, ladder = get_suite("small"), get_suite("ablation")
    assert [s.seed for s in small.scenes] == [0] and small.scenes[0].small and small.scenes[0].noise
    assert small.objects_per_scene == 2 and small.iterations == ladder.iterations == 800 and small.budget_s == 900
    assert len(ladder.scenes) >= 4 and len(ladder.scenes) * ladder.objects_per_scene >= ladder.min_objects >= 20
    assert all(s.noise and s.small for s in ladder.scenes) and len({s.name for s in ladder.scenes}) == len(ladder.scenes)
    candidates = [_Summary(1, 0.5), _Summary(2, 0.1), _Summary(3, 0.9, usable=False), _Summary(4, 0.5),
                  _Summary(5, None), _Summary(6, 0.7), _Summary(7, 0.95)]
    picks = [pick_objects(small, list(reversed(candidates)), {1, 2, 3, 4, 5, 6}) for _ in range(2)]
    assert picks[0] == picks[1] == [6, 1]  # 7 lacks ground truth, 3 is unusable, 1 before 4 on a tie
    with pytest.raises(ConfigError):
        get_suite("medium")
    assert set(SUITES) == {"small", "ablation", "fidelity", "full", "heldout"}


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
            inputs.stage_times["sample_s"] = 0.5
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
    assert unit["stages_s"] == {"sample_s": 0.5}  # what the method timed reaches the unit file
    assert unit["finished"].endswith("+00:00")  # when: a killed invocation's span can be read from its units
    assert unit["visible"]["precision"] < unit["complete"]["precision"]  # the visible GT lacks sides
    # shape (issue 23): the cloud's estimated normals against the boxes' faces, and the seen/hidden split
    assert unit["complete"]["normals"] == {"pred": "estimated (PCA)", "gt": "mesh faces"}
    assert 0.5 < unit["complete"]["normal_consistency"] <= 1.0 and unit["visible"]["normal_consistency"] is not None
    split = unit["split"]
    assert {"made_up_share", "made_up_precision", "made_up_nc", "hidden_share", "hidden_recall", "hidden_nc",
            "n_made_up", "n_hidden", "unavailable"} <= set(split)
    assert 0.5 < split["made_up_share"] < 1.0 and split["hidden_share"] > 0.5  # only the top is visible
    assert 0.3 < split["made_up_precision"] < 0.9  # 7 cm off: part of what it makes up misses the box
    older = {k: v for k, v in unit.items() if k != "split"}  # a unit scored before the shape figures
    older["complete"] = {k: v for k, v in unit["complete"].items() if k != "normal_consistency"}
    unit_path(tmp_path, records[0], "fake").write_text(json.dumps(older))
    again = run_units(records, ["fake"], RunSettings(iterations=20), tmp_path, QUIET, isolate=False)
    assert (again.ran, again.skipped, len(fake_method)) == (0, 2, 9)  # rescored from its mesh, not run again
    rescored = json.loads(unit_path(tmp_path, records[0], "fake").read_text())
    assert rescored["split"] == split and rescored["rescored"] and rescored["time_s"] == unit["time_s"]
    assert rescored["complete"]["normal_consistency"] == unit["complete"]["normal_consistency"]


def test_reports_and_figure_from_a_results_set(tmp_path: Path, fake_method) -> None:
    records = [_prepared_object(tmp_path, 3)]
    settings = RunSettings(iterations=10)
    suite = get_suite("small")
    summary = run_units(records, ["fake", "v4", "full"], settings, tmp_path, QUIET, isolate=False,
                        eval_max_points=suite.eval_max_points)
    results = collect(tmp_path, suite, records, summary.methods, summary.not_run, settings)
    assert results["averages"]["full"] == {"status": "not run (no CLIP model)"}
    assert results["averages"]["v4"]["complete"]["fscore"] > results["averages"]["fake"]["complete"]["fscore"]
    v4 = results["objects"][0]["units"]["v4"]  # one object: the mean is its figure (the figure's fidelity bar)
    assert results["averages"]["v4"]["visible"]["recall_2cm"] == pytest.approx(v4["visible"]["at"]["2"]["recall"])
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
    row = np.asarray(image.convert("RGB"))[520:, :]  # below the two rows of bars
    assert (row < 200).any()  # rendered points, not a blank grid
    shape = results["shape"]  # every method that ran, with the shape figures
    assert set(shape["means"]) == {"fake", "v4"} and shape["categories"]["box"]["n"] == 1
    assert shape["objects"][0]["v4"]["complete_nc"] == pytest.approx(v4["complete"]["normal_consistency"])
    assert shape["objects"][0]["v4"]["seen_nc"] == pytest.approx(v4["visible"]["normal_consistency_directions"]["gt_to_pred"])
    assert shape["means"]["v4"]["hidden_recall"]["mean"] == pytest.approx(v4["split"]["hidden_recall"])
    assert results["averages"]["v4"]["split"]["made_up_precision"] == pytest.approx(v4["split"]["made_up_precision"])
    assert v4["split"]["made_up_precision"] == 1.0  # the v4 stand-in is the box itself
    assert "## Shape: normal consistency and the seen/hidden split" in text and "| box | 1 | v4 | " in text
    assert f"| fake/3 | box | v4 | {v4['complete']['at']['2']['fscore']:.3f} | " in text


def test_sketch_reading_methods_run_on_both_sketch_levels(tmp_path: Path, fake_method,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from o2recon_core.benchmark.runner import _ensure_sketches
    from o2recon_core.inpaint.morphology import dilate

    for name in ("v2", "v3", "full", "o2recon"):  # (the fixture stands in for v4)
        assert registry.METHODS[name].sketch_level == "tidy"
        assert registry.METHODS[registry.rough_name(name)].sketch_level == "rough"
    assert {registry.METHODS[n].sketch_level for n in ("tsdf", "v1")} == {None}
    assert "tsdf@rough" not in registry.METHODS and "v1@rough" not in registry.METHODS
    assert set(map(registry.rough_name, ("v2", "v3", "v4", "full"))) <= set(get_suite("small").methods)

    record = _prepared_object(tmp_path, 3)
    folder = tmp_path / record.folder
    views = ObjectViews.load(folder / "views")
    amodal = np.stack([dilate(m, (5,)) for m in views.visible_masks])  # a hidden band around each mask
    save_npz(folder / "amodal.npz", amodal=amodal)
    _ensure_sketches(get_suite("small"), folder)  # a folder prepared before the rough level existed
    with np.load(folder / "sketches-rough.npz") as rough, np.load(folder / "sketches.npz") as tidy:
        assert rough.files and set(rough.files) <= {"0", "1", "2"} and tidy.files == ["1"]  # tidy kept as it was
    inputs = UnitInputs(folder=folder, scene=tmp_path, object_id=3, work=tmp_path, settings=RunSettings(),
                        reporter=QUIET, sketch_level="rough")
    assert set(inputs.sketches) == {int(k) for k in np.load(folder / "sketches-rough.npz").files}

    save_npz(folder / "sketches-rough.npz", **{"1": views.visible_masks[1]})
    seen: list[str] = []

    def rough_v4(inputs: UnitInputs) -> Path:
        seen.append(inputs.sketch_level)
        return registry.METHODS["v4"].run(inputs)

    monkeypatch.setitem(registry.METHODS, "v4@rough", Method("v4@rough", "stand-in", rough_v4, sketch_level="rough"))
    settings = RunSettings(iterations=10)
    run_units([record], ["v4", "v4@rough"], settings, tmp_path, QUIET, isolate=False,
              eval_max_points=get_suite("small").eval_max_points)
    assert seen == ["rough"]
    assert json.loads(unit_path(tmp_path, record, "v4@rough").read_text())["sketch_level"] == "rough"
    results = collect(tmp_path, get_suite("small"), [record], ["v4", "v4@rough"], {}, settings)
    text = markdown(results)
    assert "## Simulated sketches: tidy / rough" in text
    f5 = [results["averages"][m]["complete"]["fscore"] for m in ("v4", "v4@rough")]
    assert f"| v4 | {f5[0]:.3f} / {f5[1]:.3f} |" in text
    r2 = [results["averages"][m]["visible"]["recall_2cm"] for m in ("v4", "v4@rough")]
    assert "| visible recall@2cm ↑ |" in text and f" {r2[0]:.3f} / {r2[1]:.3f} |" in text  # fidelity, not visible F


def test_learned_variants_share_the_budget_and_differ_only_in_their_switches() -> None:
    from o2recon_core.benchmark.learned import train_config
    from o2recon_core.config import make_config

    base = make_config("fast")
    settings = RunSettings(iterations=100, train_overrides={"extract.resolution": 64}, clip_path=Path("/clip"))
    configs = {name: train_config(registry.Variant(*flags), settings) for name, flags in
               {"v3": (True, True, False, False), "v4": (True, True, True, False),
                "full": (True, True, True, True)}.items()}
    assert [c.field.sdf.cascade for c in configs.values()] == [False, True, True]
    assert [c.semantic.clip_path for c in configs.values()] == [None, None, "/clip"]
    assert {c.schedule.iters for c in configs.values()} == {100}
    assert {c.schedule.stage1_iters for c in configs.values()} == {round(base.schedule.stage1_iters * 100 / base.schedule.iters)}
    assert {c.extract.resolution for c in configs.values()} == {64}
    suite = get_suite("ablation")  # the ladder suites' single MLP has the cascade's size, and resumes
    plain = train_config(registry.Variant(True, True, False, False),
                         RunSettings.from_json(json.loads(json.dumps(RunSettings(train_overrides=suite.train_overrides).to_json()))))
    assert (plain.field.sdf.plain_hidden, plain.field.sdf.plain_layers, plain.field.sdf.plain_skip) == (
        base.field.sdf.hidden, base.field.sdf.coarse_layers + base.field.sdf.fine_layers, (3,))


def test_parallel_isolated_units_each_report_their_own_process(tmp_path: Path) -> None:
    """`jobs=2`: two real `tsdf` units run as child processes at once; each result carries its
    own peak memory and the finished set resumes as usual."""
    records = [_prepared_object(tmp_path, 3), _prepared_object(tmp_path, 5)]
    summary = run_units(records, ["tsdf"], RunSettings(), tmp_path, QUIET, execution=Execution(jobs=2))
    assert (summary.ran, summary.failed) == (2, 0)
    units = [json.loads(unit_path(tmp_path, r, "tsdf").read_text()) for r in records]
    assert [u["object"] for u in units] == ["fake/3", "fake/5"]
    assert all(u["status"] == "ok" and u["peak_rss_mb"] > 50 and 0 <= u["complete"]["fscore"] <= 1 for u in units)
    again = run_units(records, ["tsdf"], RunSettings(), tmp_path, QUIET, execution=Execution(jobs=2))
    assert (again.ran, again.skipped) == (0, 2)


# --- fidelity suite ------------------------------------------------------------------------------

def test_fidelity_suite_is_full_size_and_picks_the_two_most_occluded_per_scene() -> None:
    from o2recon_core.inpaint.config import InpaintConfig

    suite = get_suite("fidelity")
    assert [s.seed for s in suite.scenes] == [0, 1, 2, 3, 4] and suite.scenes[0].name == "synth-000"
    assert all(not s.small and s.noise for s in suite.scenes)
    assert (suite.objects_per_scene, suite.min_objects, suite.min_occlusion) == (2, 10, MIN_OCCLUSION)
    assert len(suite.scenes) * suite.objects_per_scene >= suite.min_objects
    assert suite.methods == ("tsdf", "o2recon", "o2recon@rough")
    assert (suite.rules.baseline, suite.rules.candidate) == suite.methods[:2]
    # the default pipeline untouched: the preset's own budget, no suite settings, evaluate's sampling,
    # and the shared sketches are the ones `o2recon run --simulate-sketch` simulates for itself
    assert suite.iterations is None and suite.train_overrides == {} and suite.eval_max_points is None
    assert (suite.sketch_views, suite.sketch_seed) == (InpaintConfig().sketch_views, InpaintConfig().seed)
    assert get_suite("small").methods == registry.DEFAULT_METHODS and "o2recon" not in registry.DEFAULT_METHODS
    candidates = [_Summary(1, 0.49), _Summary(2, 0.19), _Summary(3, 0.9, usable=False), _Summary(4, 0.52),
                  _Summary(5, 0.24), _Summary(6, None)]
    assert pick_objects(suite, candidates, {1, 2, 3, 4, 5, 6}) == [4, 1]
    assert pick_objects(suite, candidates, {2, 5}) == [5]  # 2 is under the occlusion threshold


def test_full_suite_is_the_fidelity_suite_grown_with_curved_rooms() -> None:
    """Issue 14: `full` measures the product at ScanNet's resolution, and its first ten objects are
    the fidelity suite's (same scenes, same settings, same checks); issue 23: it grows past 24
    objects with curved rooms, whose most occluded curved object it also takes."""
    full, fidelity = get_suite("full"), get_suite("fidelity")
    seeds = [s.seed for s in full.scenes]
    assert seeds[:10] == list(range(10)) and all(not s.small and s.noise for s in full.scenes)
    assert len(set(seeds)) == len(seeds) and [s for s in seeds if s >= 10] == [s for s in seeds if s >= FIRST_CURVED_SEED]
    assert full.min_objects == len(full.scenes) * full.objects_per_scene >= 24 and full.curved_per_scene == 1
    assert full.scenes[:5] == fidelity.scenes and full.methods == fidelity.methods and full.rules == fidelity.rules
    assert (full.iterations, full.train_overrides, full.eval_max_points) == (None, {}, None)
    assert (full.sketch_views, full.sketch_seed, full.min_occlusion) == (
        fidelity.sketch_views, fidelity.sketch_seed, fidelity.min_occlusion)
    assert "seeds 0-9, 24, 26-27, 29" in full.description


def test_heldout_seeds_are_used_by_the_heldout_suite_only() -> None:
    """Issue 23: seeds 20-23 at full size, under `full`'s rule, methods and checks, and in no other suite."""
    full, heldout = get_suite("full"), get_suite("heldout")
    assert [s.seed for s in heldout.scenes] == list(HELDOUT_SEEDS) == [20, 21, 22, 23]
    assert all(not s.small and s.noise for s in heldout.scenes) and heldout.min_objects == 8
    same = ("objects_per_scene", "curved_per_scene", "min_occlusion", "iterations", "train_overrides",
            "eval_max_points", "sketch_views", "sketch_seed", "methods", "rules")
    assert {k: getattr(heldout, k) for k in same} == {k: getattr(full, k) for k in same}
    for name, suite in SUITES.items():
        if name != "heldout":
            assert not {s.seed for s in suite.scenes} & set(HELDOUT_SEEDS), name


def test_the_curved_rule_adds_the_most_occluded_curved_object_not_picked() -> None:
    full = get_suite("full")
    candidates = [_Summary(1, 0.6), _Summary(2, 0.5), _Summary(3, 0.45), _Summary(4, 0.3), _Summary(5, 0.9, usable=False),
                  _Summary(6, 0.1)]
    everything = {1, 2, 3, 4, 5, 6}
    assert pick_objects(full, candidates, everything) == [1, 2]
    assert pick_objects(full, candidates, everything, curved={4, 3}) == [1, 2, 3]  # the most occluded curved one
    assert pick_objects(full, candidates, everything, curved={2, 4}) == [1, 2, 4]  # 2 came in on its own
    assert pick_objects(full, candidates, everything, curved={5, 6}) == [1, 2]  # unusable, under the threshold
    assert pick_objects(get_suite("fidelity"), candidates, everything, curved={4}) == [1, 2]


@pytest.mark.slow
def test_full_suite_picks_four_curved_objects_on_small_versions_of_its_curved_rooms(tmp_path: Path) -> None:
    """`full`'s rule on the small versions of its curved rooms (the full-size scenes take minutes
    each): every scene gives up at least one curved object, 4 or more in all."""
    from o2recon_core.objects import list_objects
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.groundtruth import complete_mesh_path, visible_mesh_path
    from o2recon_core.synth import curved_object_ids, generate_scene

    full = get_suite("full")
    curved_picked = 0
    for spec in full.scenes:
        if spec.seed < FIRST_CURVED_SEED:
            continue
        folder = generate_scene(tmp_path / spec.name, seed=spec.seed, small=True, noise=True)
        scene = open_scene(folder)
        summaries = list_objects(scene)
        curved = curved_object_ids(folder)
        with_gt = {s.id for s in summaries if complete_mesh_path(scene, s.id) and visible_mesh_path(scene, s.id)}
        picked = pick_objects(full, summaries, with_gt, curved)
        assert len(picked) >= 2 and curved & set(picked), (spec.seed, picked, summaries)
        curved_picked += len(curved & set(picked))
    assert curved_picked >= 4


def test_o2recon_method_trains_what_o2recon_run_trains(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The method and `o2recon run --simulate-sketch` reach `run_object` with equal settings."""
    import o2recon_core.run.object as pipeline
    from o2recon_core.cli import main

    calls: list[tuple] = []

    def fake_run_object(scene, object_id, work, config, options, reporter):
        calls.append((Path(scene), object_id, config, options))
        return {"iterations": config.schedule.iters, "interrupted": False, "mesh": str(Path(work) / "mesh.ply"),
                "timings": {"total_s": 1.0}, "peak_rss_mib": 1.0}

    monkeypatch.setattr(pipeline, "run_object", fake_run_object)
    for extra, settings in (([], RunSettings()), (["--iters", "30", "--set", "rays.rays_per_iter=32"],
                                                   RunSettings(iterations=30, train_overrides={"rays.rays_per_iter": "32"}))):
        assert main(["--progress", "quiet", "run", str(tmp_path / "scene"), "--object", "4", "--work",
                     str(tmp_path / "w"), "--simulate-sketch", *extra]) == 0
        inputs = UnitInputs(folder=tmp_path / "prepared", scene=tmp_path / "scene", object_id=4, work=tmp_path / "w",
                            settings=settings, reporter=QUIET)
        assert registry.METHODS["o2recon"].run(inputs) == tmp_path / "w" / "mesh.ply"
        assert not {"views", "sketches", "amodal"} & set(vars(inputs))  # the prepared object was never read
        (_, _, cli_config, cli_options), (scene, object_id, config, options) = calls[-2:]
        assert config == cli_config and (scene, object_id) == (tmp_path / "scene", 4)
        assert (options.simulate_sketch, options.inpaint, options.sketch_dir, options.resume) == (True, True, None, False)
        assert (cli_options.simulate_sketch, cli_options.inpaint, cli_options.sketch_dir) == (True, True, None)
    assert main(["--progress", "quiet", "run", str(tmp_path / "scene"), "--object", "4", "--work",
                 str(tmp_path / "w"), "--simulate-sketch", "rough"]) == 0
    inputs = UnitInputs(folder=tmp_path / "prepared", scene=tmp_path / "scene", object_id=4, work=tmp_path / "w",
                        settings=RunSettings(), reporter=QUIET, sketch_level="rough")
    registry.METHODS["o2recon@rough"].run(inputs)
    assert calls[-1][2] == calls[-2][2] and calls[-1][2].inpaint.sketch_level == "rough"
    assert calls[0][2].inpaint.sketch_level == "tidy"
    default = calls[0][2]
    assert default.schedule.iters == 2000 and default.field.sdf.cascade and default.semantic.clip_path is None
    assert calls[2][2].schedule.iters == 30 and calls[2][2].rays.rays_per_iter == 32


def _unit(recall: float = 0.9, vis_comp: float = 1.0, f5: float = 0.55, chamfer: float = 10.0,
          time_s: float = 2.0, rss: float | None = 300.0) -> dict:
    """A finished unit with the figures the checks read."""
    return {"status": "ok", "time_s": time_s, "peak_rss_mb": rss,
            "visible": {"at": {"2": {"recall": recall}}, "completion_cm": vis_comp},
            "complete": {"at": {"2": {"fscore": f5 - 0.2}, "5": {"fscore": f5}, "10": {"fscore": f5 + 0.1}},
                         "chamfer_cm": chamfer}}


#: o2recon's figures in `_passing_results`: every rule met with room to spare.
_CANDIDATE = {"recall": 0.89, "vis_comp": 1.15, "f5": 0.64, "chamfer": 7.0, "time_s": 250.0, "rss": 1500.0}


def _passing_results() -> tuple[list[dict], dict[str, dict[str, dict]]]:
    """10 objects of 3 categories on which o2recon meets every rule, on object s/0 exactly."""
    objects = [{"key": f"s/{i}", "label": ("chair", "cabinet", "bookshelf")[i % 3], "occlusion": 0.5}
               for i in range(10)]
    finished = {"tsdf": {o["key"]: _unit() for o in objects},
                "o2recon": {o["key"]: _unit(**_CANDIDATE) for o in objects}}
    finished["o2recon"]["s/0"] = _unit(recall=0.88, vis_comp=1.2, f5=0.64, chamfer=7.0, time_s=300.0, rss=1900.0)
    return objects, finished


def _broken(name: str, **figures: float | None):
    """A case where check `name` must fail: o2recon's unit of s/3 with `figures` (none: removed)."""
    def change(finished: dict) -> None:
        if figures:
            finished["o2recon"]["s/3"] = _unit(**{**_CANDIDATE, **figures})
        else:
            del finished["o2recon"]["s/3"]
    return pytest.param(name, change, id="-".join([name.replace(" ", "-"), *figures]))


def test_fidelity_checks_pass_on_results_that_meet_every_rule() -> None:
    objects, finished = _passing_results()
    comparison = compare(objects, finished, Rules("tsdf", "o2recon"), min_objects=10)
    assert comparison["passed"], check_lines(comparison)
    assert [c["name"] for c in comparison["checks"]] == [
        "fidelity recall@2cm", "fidelity completion", "completion F@5cm", "completion Chamfer",
        "cost time", "cost memory", "objects"]
    lines = check_lines(comparison)
    assert lines[0].startswith("PASS fidelity recall@2cm: 10/10 objects within 0.02 of tsdf (gt/visible)")
    assert "mean 0.640 against tsdf's 0.550" in lines[2] and lines[-1] == "PASS: 7 of 7 checks of o2recon against tsdf passed"
    means = comparison["means"]["o2recon"]["complete_chamfer_cm"]
    assert (means["mean"], means["min"], means["max"]) == pytest.approx((7.0, 7.0, 7.0))
    assert comparison["means"]["o2recon"]["time_s"]["max"] == 300.0
    assert comparison["categories"]["chair"]["n"] == 4 and set(comparison["categories"]) == {"chair", "cabinet", "bookshelf"}
    assert comparison["objects"][0]["o2recon"]["complete_f10"] == pytest.approx(0.74)
    assert any("F@5cm" in line and "0.550 ± 0.000" in line for line in summary_lines(comparison))


@pytest.mark.parametrize("name, change", [
    _broken("fidelity recall@2cm", recall=0.875),
    _broken("fidelity completion", vis_comp=1.21),
    _broken("completion F@5cm", f5=0.10),
    _broken("completion Chamfer", chamfer=45.0),
    _broken("cost time", time_s=301.0),
    _broken("cost memory", rss=1910.0),
    _broken("cost memory", rss=None),
    _broken("objects"),
])
def test_fidelity_checks_fail_where_one_rule_is_broken(name: str, change) -> None:
    objects, finished = _passing_results()
    change(finished)
    comparison = compare(objects, finished, Rules("tsdf", "o2recon"), min_objects=10)
    failed = [c["name"] for c in comparison["checks"] if not c["passed"]]
    assert failed == [name] and not comparison["passed"]
    check = next(c for c in comparison["checks"] if c["name"] == name)
    assert check["failing"] in ([], ["s/3"])
    assert f"FAIL {name}: " in "\n".join(check_lines(comparison))


def test_fidelity_objects_check_needs_several_categories() -> None:
    objects, finished = _passing_results()
    for obj in objects:
        obj["label"] = "chair" if obj["key"] < "s/5" else "cabinet"
    comparison = compare(objects, finished, Rules("tsdf", "o2recon"), min_objects=10)
    assert [c["name"] for c in comparison["checks"] if not c["passed"]] == ["objects"]
    assert "2 categories (at least 3): cabinet, chair" in comparison["checks"][-1]["detail"]


@pytest.mark.slow
def test_fidelity_suite_end_to_end_on_a_small_scene(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The fidelity suite's path on one small scene, its most occluded object, 3 iterations:
    scene generated once, units in their own processes, resumed, the report's acceptance section."""
    from o2recon_core.benchmark import suites

    tiny = replace(get_suite("fidelity"), name="tiny", scenes=(SceneSpec(seed=0, small=True),), objects_per_scene=1,
                   min_objects=1, iterations=3, eval_max_points=20_000,
                   train_overrides={"rays.rays_per_iter": "32", "renderer.n_samples": "4",
                                    "renderer.n_depth_samples": "4", "renderer.n_importance": "0",
                                    "checkpoint_every": "0", "extract.resolution": "32"})
    monkeypatch.setitem(suites.SUITES, "tiny", tiny)
    results = run_benchmark("tiny", tmp_path, None, RunSettings(), QUIET)
    assert (results["run"]["ran"], results["run"]["failed"]) == (3, 0) and results["run"]["jobs"] == 1
    assert set(results["machine"]["load_average"]) == {"start", "end"}
    comparison = results["comparison"]
    assert len(comparison["objects"]) == 1
    row = comparison["objects"][0]
    assert row["key"].startswith("synth-small-000/") and row["label"] == results["objects"][0]["label"]
    assert row["o2recon"]["peak_rss_mib"] > 100 and 0 <= row["o2recon"]["visible_recall_2cm"] <= 1
    assert 0 < row["o2recon"]["complete_nc"] <= 1 and 0 <= row["tsdf"]["hidden_recall"] <= 1  # shape (#23)
    scene, object_id = row["key"].split("/")
    stages = json.loads((tmp_path / "units" / scene / object_id / "o2recon.json").read_text())["stages_s"]
    assert {"views_and_inpaint_s", "train_s", "extract_s"} <= set(stages) and stages["train_s"] > 0
    report = json.loads((tmp_path / "work" / scene / object_id / "o2recon" / "inpaint" / "report.json").read_text())
    with np.load(tmp_path / "objects" / scene / object_id / "sketches.npz") as shared:
        assert report["sketched_frames"] == sorted(int(k) for k in shared.files)  # the pipeline's own = the shared
    text = (tmp_path / "results.md").read_text()
    assert "## Acceptance: `o2recon` against `tsdf`" in text and f"| {row['key']} | {row['label']} |" in text
    assert f"| {row['key']} | {row['label']} | o2recon@rough | " in text.split("## Shape")[1]
    assert (tmp_path / "results.png").is_file()
    assert "## Simulated sketches: tidy / rough" in text and "| o2recon | " in text.split("tidy / rough")[-1]
    rough_work = tmp_path / "work" / scene / object_id / "o2recon@rough"
    rough = json.loads((rough_work / "inpaint" / "report.json").read_text())
    with np.load(tmp_path / "objects" / scene / object_id / "sketches-rough.npz") as shared:
        assert rough["sketched_frames"] == sorted(int(k) for k in shared.files)
        assert rough["settings"]["sketch_level"] == "rough" and report["settings"]["sketch_level"] == "tidy"
    again = run_benchmark("tiny", tmp_path, None, RunSettings(), QUIET)
    assert (again["run"]["ran"], again["run"]["skipped"]) == (0, 3)
    assert again["comparison"]["objects"] == comparison["objects"]


@pytest.mark.slow
def test_scenes_are_prepared_side_by_side_as_units_with_the_serial_paths_result(tmp_path: Path) -> None:
    """With units side by side, each unprepared scene is generated and prepared in its own
    process; the records are the serial path's, their times and memory are kept, a re-run reads."""
    from o2recon_core.benchmark.runner import prepare_suite
    from o2recon_core.run.executors import Execution

    two = replace(get_suite("small"), name="two", scenes=(SceneSpec(seed=0, small=True), SceneSpec(seed=1, small=True)),
                  objects_per_scene=1, min_objects=2)
    parallel = prepare_suite(two, tmp_path / "parallel", QUIET, Execution(jobs=2))
    assert set(parallel.scenes) == {"synth-small-000", "synth-small-001"}
    assert all(s["peak_rss_mb"] > 50 and s["time_s"] > 0 for s in parallel.scenes.values())
    assert [r.scene for r in parallel.records] == ["synth-small-000", "synth-small-001"]
    result = json.loads((tmp_path / "parallel" / "objects" / "synth-small-001" / "prepare_result.json").read_text())
    assert result["status"] == "ok" and result["objects"] == [parallel.records[1].to_json()]
    serial = prepare_suite(replace(two, scenes=two.scenes[1:], min_objects=1), tmp_path / "serial", QUIET,
                           Execution(jobs=2))  # one scene pending: prepared here, not in a unit
    assert serial.records == parallel.records[1:] and serial.scenes["synth-small-001"]["peak_rss_mb"] is None
    again = prepare_suite(two, tmp_path / "parallel", QUIET, Execution(jobs=2))
    assert again.scenes == {} and again.records == parallel.records


def test_benchmark_set_refuses_a_wrong_setting_before_any_unit_runs(tmp_path, capsys) -> None:
    from o2recon_core.cli import main

    assert main(["--progress", "quiet", "benchmark", "--suite", "small", "--out", str(tmp_path / "b"),
                 "--set", "loss.solid_bx=0"]) != 0
    assert "loss.solid_bx" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()
