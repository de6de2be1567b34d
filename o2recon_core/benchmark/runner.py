"""Runs a suite: generate its scenes, prepare its objects once, run every object-method unit.

Layout of the output folder (everything written atomically through `fileio`):

    scenes/<scene>/                  the generated scene (ScanNet export layout + gt/)
    objects/<scene>/selection.json   list_objects' summaries and the suite's picks
    objects/<scene>/prepare_*.json   the scene's preparation unit (spec, result), where it ran as one
    objects/<scene>/<id>/            views/ (ObjectViews), sketches.npz (tidy), sketches-rough.npz,
                                     amodal.npz, visible_points.npy, object.json (written last)
    work/<scene>/<id>/<method>/      the method's own files (mesh.ply, checkpoints, ...)
    units/<scene>/<id>/<method>.json one finished unit: metrics, time, memory

A unit whose JSON says `"status": "ok"` with the same settings is skipped on the next run
(resume, or adding a method) unless `force` (one scored before the shape figures of issue 23
gets them from its mesh, without running its method); failed units, and units made with other settings
(another preset, budget or device), are run again. Sketches are simulated once per object and
sketch level with the suite's seed and read back by every method of that level, so all methods
see the same hidden parts.

With units side by side (`--jobs N > 1`, Ray), the scenes not prepared yet are first prepared
as units of their own, one `python -m o2recon_core.benchmark.prepare_unit` process per scene;
the serial pass then only reads their folders. Each results.json run records what it prepared
(`prepared`: seconds and peak memory per scene).

Each method unit runs in its own `python -m o2recon_core.benchmark.unit` process by default, on the
executor `--executor` names (`o2recon_core/run/executors.py`: a local pool of `--jobs` processes,
or Ray tasks on this machine or a cluster): its wall time is measured around the method call, its
peak memory is the process's peak resident set size from `os.wait4`. The unit files are the same
whichever executor ran them, so a folder started on one resumes on the other. With
`isolate=False` units run in this process (used by the tests); memory is then not measured.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from o2recon_core.benchmark.inputs import RunSettings, UnitInputs, sketch_file
from o2recon_core.benchmark.methods import Method, get_methods, not_run_reason
from o2recon_core.benchmark.suites import SceneSpec, Suite, pick_objects
from o2recon_core.camera import backproject_depth
from o2recon_core.errors import O2ReconError
from o2recon_core.fileio import save_npz, write_json
from o2recon_core.inpaint.config import SketchLevel
from o2recon_core.progress import Reporter
from o2recon_core.provenance import git_commit
from o2recon_core.run.executors import (Execution, Outcome, Task, open_executor, runs_alone, unit_progress,
                                        unit_task)
from o2recon_core.views import ObjectViews

#: Points kept of the fused visible depth, for the figure's "input" column.
VISIBLE_POINTS = 20_000


@dataclass
class ObjectRecord:
    """One prepared object of the suite."""

    scene: str
    object_id: int
    label: str
    occlusion: float
    folder: str  # objects/<scene>/<id>; all paths relative to the output folder
    complete_gt: str
    visible_gt: str

    @property
    def key(self) -> str:
        return f"{self.scene}/{self.object_id}"

    def to_json(self) -> dict:
        return asdict(self)


def scene_dir(out: Path, scene: str) -> Path:
    return out / "scenes" / scene


def unit_path(out: Path, record: ObjectRecord, method: str) -> Path:
    return out / "units" / record.scene / str(record.object_id) / f"{method}.json"


def work_dir(out: Path, record: ObjectRecord, method: str) -> Path:
    return out / "work" / record.scene / str(record.object_id) / method


def read_unit(out: Path, record: ObjectRecord, method: str) -> dict | None:
    path = unit_path(out, record, method)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_finished(unit: dict | None, settings: RunSettings, eval_max_points: int | None) -> bool:
    """A unit is reused only when it succeeded with the same settings and scoring cap."""
    from o2recon_core.evaluate import MAX_POINTS

    return (unit is not None and unit.get("status") == "ok" and unit.get("settings") == settings.to_json()
            and unit.get("eval_max_points") == (eval_max_points or MAX_POINTS))


# --- preparation --------------------------------------------------------------------------------

def _ensure_scene(spec: SceneSpec, out: Path, reporter: Reporter) -> Path:
    """Generate the scene once; a half-generated folder never takes the final name."""
    from o2recon_core.synth import generate_scene

    final = scene_dir(out, spec.name)
    if (final / "scene_meta.json").is_file():
        return final
    tmp = scene_dir(out, f".{spec.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    reporter.log(f"generating scene {spec.name} (seed {spec.seed}, small={spec.small}, noise={spec.noise})")
    generate_scene(tmp, seed=spec.seed, small=spec.small, noise=spec.noise)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def _select(suite: Suite, spec: SceneSpec, scene, out: Path, reporter: Reporter) -> list[int]:
    """The suite's objects of one scene, cached in selection.json with every candidate's summary."""
    from o2recon_core.objects import list_objects
    from o2recon_core.scan.groundtruth import complete_mesh_path, visible_mesh_path
    from o2recon_core.synth import curved_object_ids

    path = out / "objects" / spec.name / "selection.json"
    if path.is_file():
        cached = json.loads(path.read_text())
        if cached.get("rule") == _rule(suite):
            return [int(i) for i in cached["picked"]]
    reporter.log(f"listing objects of {spec.name}")
    summaries = list_objects(scene, on_progress=lambda s, t: reporter.progress(f"objects {spec.name}", s, t))
    with_gt = {s.id for s in summaries
               if complete_mesh_path(scene, s.id) is not None and visible_mesh_path(scene, s.id) is not None}
    picked = pick_objects(suite, summaries, with_gt, curved_object_ids(scene.path))
    write_json(path, {"rule": _rule(suite), "picked": picked, "candidates": [s.to_json() for s in summaries]})
    return picked


def _rule(suite: Suite) -> dict:
    return {"min_occlusion": suite.min_occlusion, "objects_per_scene": suite.objects_per_scene,
            "curved_per_scene": suite.curved_per_scene}


def _ensure_sketches(suite: Suite, folder: Path, views: ObjectViews | None = None,
                     amodal: np.ndarray | None = None, frames: list[int] | None = None) -> None:
    """The shared sketches at every level, simulated once per object on the same frames: `frames`
    for a new object (its suggested frames); a folder prepared before a level existed gets that
    level's on the frames of its tidy sketches, from its saved views and amodal masks."""
    from o2recon_core.inpaint.sketch import SKETCHERS, simulate_sketches

    for level in SKETCHERS:
        path = folder / sketch_file(level)
        if path.is_file():
            continue
        if views is None or amodal is None:
            views = ObjectViews.load(folder / "views")
            with np.load(folder / "amodal.npz") as data:
                amodal = data["amodal"]
        if frames is None:
            with np.load(folder / sketch_file("tidy")) as data:
                frames = [int(k) for k in data.files]
        sketches = simulate_sketches(views, amodal, frames, suite.sketch_seed, level)
        save_npz(path, **{str(int(k)): np.asarray(v) for k, v in sketches.items()})


def _prepare_object(suite: Suite, spec: SceneSpec, scene, object_id: int, out: Path,
                    reporter: Reporter) -> ObjectRecord:
    """Views, ground-truth paths, the shared sketches and the visible points of one object."""
    from o2recon_core.objects import suggest_sketch_frames
    from o2recon_core.run.object import load_views
    from o2recon_core.scan.groundtruth import amodal_masks, complete_mesh_path, visible_mesh_path

    folder = out / "objects" / spec.name / str(object_id)
    meta_path = folder / "object.json"
    if meta_path.is_file():
        _ensure_sketches(suite, folder)
        return ObjectRecord(**json.loads(meta_path.read_text()))
    reporter.log(f"preparing {spec.name} object {object_id}")
    # the frames `o2recon run --simulate-sketch` sketches for itself: the suggested ones, added to the views
    frames = suggest_sketch_frames(scene, object_id, None, suite.sketch_views)
    views = load_views(scene, object_id, extra_frames=frames)
    amodal = amodal_masks(scene, object_id, views.frame_ids)
    views.save(folder / "views")
    save_npz(folder / "amodal.npz", amodal=amodal)  # picked objects have amodal gt (their occlusion)
    _ensure_sketches(suite, folder, views, amodal, frames)
    points = np.concatenate([backproject_depth(views.depths[i], views.intrinsics, views.poses[i],
                                               views.visible_masks[i])[0] for i in range(len(views))])
    rng = np.random.default_rng(0)
    if len(points) > VISIBLE_POINTS:
        points = points[rng.choice(len(points), VISIBLE_POINTS, replace=False)]
    save_npz(folder / "visible_points.npz", points=points.astype(np.float32))
    occlusion = _occlusion_of(out, spec, object_id)
    record = ObjectRecord(scene=spec.name, object_id=int(object_id), label=views.label, occlusion=occlusion,
                          folder=str(folder.relative_to(out)),
                          complete_gt=_relative(complete_mesh_path(scene, object_id), out),
                          visible_gt=_relative(visible_mesh_path(scene, object_id), out))
    write_json(meta_path, record.to_json())
    return record


def _relative(path: Path | None, out: Path) -> str:
    if path is None:
        raise O2ReconError(f"{out}: an object picked by the suite lost its ground-truth mesh")
    return str(Path(path).resolve().relative_to(out.resolve()))


def _occlusion_of(out: Path, spec: SceneSpec, object_id: int) -> float:
    cached = json.loads((out / "objects" / spec.name / "selection.json").read_text())
    return float(next(c["occlusion"] for c in cached["candidates"] if int(c["id"]) == object_id))


def scene_prepared(suite: Suite, spec: SceneSpec, out: Path) -> bool:
    """Whether the scene and every object the suite picks from it are prepared (read, not redone)."""
    if not (scene_dir(out, spec.name) / "scene_meta.json").is_file():
        return False
    try:
        cached = json.loads((out / "objects" / spec.name / "selection.json").read_text())
    except (OSError, ValueError):
        return False
    return cached.get("rule") == _rule(suite) and all(
        (out / "objects" / spec.name / str(i) / "object.json").is_file() for i in cached["picked"])


def prepare_scene(suite: Suite, spec: SceneSpec, out: Path, reporter: Reporter) -> list[ObjectRecord]:
    """One scene generated (once) and the suite's objects of it prepared (once)."""
    from o2recon_core.scan import open_scene

    scene = open_scene(_ensure_scene(spec, out, reporter))
    return [_prepare_object(suite, spec, scene, object_id, out, reporter)
            for object_id in _select(suite, spec, scene, out, reporter)]


@dataclass
class PreparedSuite:
    records: list[ObjectRecord]
    #: The scenes this invocation generated or prepared: seconds, and peak RSS where they ran as units.
    scenes: dict[str, dict] = field(default_factory=dict)


def prepare_suite(suite: Suite, out: Path, reporter: Reporter, execution: Execution | None = None) -> PreparedSuite:
    """Every object of the suite, prepared once (re-runs read the cached folders). Where
    `execution` runs units side by side, the scenes not prepared yet are first prepared as units of
    their own (`prepare_unit`), one process per scene: a full-size scene is minutes of
    single-threaded generation, ten of them serially most of an hour."""
    out = Path(out).resolve()
    pending = [spec for spec in suite.scenes if not scene_prepared(suite, spec, out)]
    prepared: dict[str, dict] = {}
    if execution is not None and len(pending) > 1 and not runs_alone(execution):
        prepared = _prepare_in_units(suite, pending, out, reporter, execution)
    records: list[ObjectRecord] = []
    for spec in suite.scenes:
        start = time.perf_counter()
        records.extend(prepare_scene(suite, spec, out, reporter))
        if spec in pending and spec.name not in prepared:
            prepared[spec.name] = {"time_s": round(time.perf_counter() - start, 1), "peak_rss_mb": None}
    if len(records) < suite.min_objects:
        raise O2ReconError(
            f"suite {suite.name!r} needs at least {suite.min_objects} objects with occlusion >= "
            f"{suite.min_occlusion} but its scenes have {len(records)}; see {out / 'objects'}/*/selection.json")
    return PreparedSuite(records, prepared)


def _prepare_in_units(suite: Suite, pending: list[SceneSpec], out: Path, reporter: Reporter,
                      execution: Execution) -> dict[str, dict]:
    """The pending scenes prepared by `execution`'s units; a failed one stops the suite, naming it."""
    tasks, specs = [], {}
    for spec in pending:
        folder = out / "objects" / spec.name
        folder.mkdir(parents=True, exist_ok=True)
        spec_path, result_path = folder / "prepare_spec.json", folder / "prepare_result.json"
        write_json(spec_path, {"out": str(out), "suite": suite.to_json(), "scene": asdict(spec),
                               "result": str(result_path), "progress": unit_progress(execution, reporter.mode)})
        tasks.append(unit_task(f"prepare {spec.name}", "o2recon_core.benchmark.prepare_unit", spec_path,
                               result_path, execution, "cpu"))
        specs[tasks[-1].key] = spec
    times: dict[str, dict] = {}
    failures: list[str] = []

    def started(task: Task) -> None:
        reporter.log(f"preparing {specs[task.key].name} in its own process")

    def done(outcome: Outcome) -> None:
        name = specs[outcome.task.key].name
        if outcome.result.get("status") != "ok":
            failures.append(f"{name}: {outcome.result.get('error')}")
            return
        times[name] = {"time_s": round(outcome.process_s, 1), "peak_rss_mb": outcome.peak_rss_mb,
                       "node": outcome.node}
        reporter.log(f"prepared {name}: {len(outcome.result['objects'])} object(s) in {outcome.process_s:.0f} s"
                     + ("" if outcome.peak_rss_mb is None else f", peak RSS {outcome.peak_rss_mb:.0f} MiB"))
        reporter.progress("preparing scenes", len(times) + len(failures), len(tasks))

    with open_executor(execution, reporter) as executor:
        executor.run(tasks, started, done)
    if failures:
        raise O2ReconError("preparing the suite's scenes failed: " + "; ".join(failures))
    return times


# --- units -------------------------------------------------------------------------------------

def load_inputs(out: Path, record: ObjectRecord, method: str, settings: RunSettings,
                reporter: Reporter, sketch_level: SketchLevel = "tidy") -> UnitInputs:
    work = work_dir(out, record, method)
    work.mkdir(parents=True, exist_ok=True)
    return UnitInputs(folder=out / record.folder, scene=scene_dir(out, record.scene), object_id=record.object_id,
                      work=work, settings=settings, reporter=reporter, sketch_level=sketch_level)


def execute_unit(out: Path, record: ObjectRecord, method: Method, settings: RunSettings,
                 reporter: Reporter, eval_max_points: int | None = None) -> dict:
    """Run one method on one object and score its mesh (`score_mesh`)."""
    from o2recon_core.evaluate import MAX_POINTS

    inputs = load_inputs(out, record, method.name, settings, reporter, method.sketch_level or "tidy")
    start = time.perf_counter()
    mesh = method.run(inputs)
    elapsed = time.perf_counter() - start
    cap = eval_max_points or MAX_POINTS
    return {
        "status": "ok", "time_s": elapsed, "mesh": str(Path(mesh).resolve().relative_to(out.resolve())),
        "sketch_level": method.sketch_level, "eval_max_points": cap, "git_commit": git_commit(),
        "stages_s": {k: round(v, 1) for k, v in inputs.stage_times.items()},
        **score_mesh(out, record, Path(mesh), cap),
    }


def score_mesh(out: Path, record: ObjectRecord, mesh: Path, cap: int) -> dict[str, dict]:
    """A method's mesh against both ground truths and by the seen/hidden split ("complete",
    "visible", "split"), as `o2recon evaluate --visible` scores it (surface samples, same seeds),
    at most `cap` samples per surface."""
    from o2recon_core.evaluate import load_samples, score_split

    pred = load_samples(mesh, seed=0, max_points=cap)  # the seeds of `evaluate_paths`
    complete, visible = (load_samples(out / path, seed=1, max_points=cap)
                         for path in (record.complete_gt, record.visible_gt))
    return score_split(pred, complete, visible)


def _rescore_if_older(out: Path, record: ObjectRecord, method: str, unit: dict, reporter: Reporter) -> None:
    """A finished unit scored before the shape figures (issue 23) gets them from its own mesh,
    without running its method again."""
    if "split" in unit or not (out / unit.get("mesh", "")).is_file():
        return
    reporter.log(f"{record.key} {method}: adding the shape figures to its unit file")
    unit.update(score_mesh(out, record, out / unit["mesh"], unit["eval_max_points"]), rescored=True)
    write_json(unit_path(out, record, method), unit)


def _unit_task(out: Path, record: ObjectRecord, method: Method, settings: RunSettings, progress_mode: str,
               eval_max_points: int | None, execution: Execution) -> Task:
    """One unit as a task: its spec for `benchmark.unit`, its result in work/.../unit_result.json."""
    work = work_dir(out, record, method.name)
    spec_path, result_path = work / "unit_spec.json", work / "unit_result.json"
    write_json(spec_path, {"out": str(out), "record": record.to_json(), "method": method.name,
                           "settings": settings.to_json(), "result": str(result_path),
                           "progress": unit_progress(execution, progress_mode), "eval_max_points": eval_max_points})
    return unit_task(f"{record.key} {method.name}", "o2recon_core.benchmark.unit", spec_path, result_path,
                     execution, settings.device)


def _run_in_process(out: Path, record: ObjectRecord, method: Method, settings: RunSettings,
                    reporter: Reporter, eval_max_points: int | None) -> dict:
    start = time.perf_counter()
    try:
        result = execute_unit(out, record, method, settings, reporter, eval_max_points)
    except Exception as exc:  # a failing method is recorded and the suite goes on
        result = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    result.update(process_s=time.perf_counter() - start, peak_rss_mb=None, memory="not measured (in-process)")
    return result


@dataclass
class RunSummary:
    records: list[ObjectRecord]
    methods: list[str]
    not_run: dict[str, str]  # method -> reason
    ran: int
    skipped: int
    failed: int
    executor: dict = field(default_factory=dict)  # what ran the units (`Executor.describe`)
    prepared: dict = field(default_factory=dict)  # scene -> its preparation's seconds and memory, this run


def run_units(records: list[ObjectRecord], method_names: list[str], settings: RunSettings, out: Path,
              reporter: Reporter, force: bool = False, isolate: bool = True,
              eval_max_points: int | None = None, report_only: bool = False,
              execution: Execution | None = None) -> RunSummary:
    """Run every unit of prepared objects not already finished; objects outer, methods inner.
    With `report_only` nothing runs: the summary counts what is finished. Isolated units run
    through `execution`'s executor (default: one local unit at a time); with `--jobs N` each gets
    cores / N threads: the fast preset's small MLPs keep a second thread poorly busy, so on 2
    cores two 1-thread units beat one 2-thread unit."""
    out = Path(out).resolve()
    execution = execution or Execution()
    methods = get_methods(method_names)
    not_run = {m.name: r for m in methods if (r := not_run_reason(m, settings)) is not None}
    runnable = [m for m in methods if m.name not in not_run]
    for name, reason in not_run.items():
        reporter.log(f"{name}: {reason}")
    total = len(records) * len(runnable)
    todo: list[tuple[int, ObjectRecord, Method]] = []
    skipped = 0
    for step, (record, method) in enumerate(((r, m) for r in records for m in runnable), start=1):
        unit = read_unit(out, record, method.name)
        if not force and is_finished(unit, settings, eval_max_points):
            if not report_only:
                _rescore_if_older(out, record, method.name, unit, reporter)
            skipped += 1
        elif not report_only:
            todo.append((step, record, method))
    ran = failed = 0

    def finish(record: ObjectRecord, method: Method, result: dict) -> None:
        nonlocal ran, failed
        result.update(object=record.key, method=method.name, settings=settings.to_json(),
                      finished=datetime.now(timezone.utc).isoformat(timespec="seconds"))  # a killed run's span
        write_json(unit_path(out, record, method.name), result)
        ran += 1
        if result["status"] != "ok":
            failed += 1
            reporter.log(f"{record.key} {method.name} failed: {result.get('error')}")
        else:
            rss = result.get("peak_rss_mb")
            reporter.log(f"{record.key} {method.name}: {result['time_s']:.1f} s"
                         + ("" if rss is None else f", peak RSS {rss:.0f} MiB")
                         + f"; gt/complete F@5cm {result['complete']['fscore']:.3f}, "
                           f"CD {result['complete']['chamfer_cm']:.2f} cm")
        reporter.progress("benchmark", skipped + ran, total)

    def summary(executor: dict) -> RunSummary:
        return RunSummary(records, [m.name for m in methods], not_run, ran, skipped, failed, executor)

    if not isolate:
        for step, record, method in todo:
            reporter.log(f"[{step}/{total}] {record.key} ({record.label}) {method.name}")
            finish(record, method, _run_in_process(out, record, method, settings, reporter, eval_max_points))
        return summary({"executor": "in-process"})
    if not todo:  # nothing to run: no Ray cluster started for it
        return summary({})
    tasks, units = [], {}
    for step, record, method in todo:
        tasks.append(_unit_task(out, record, method, settings, reporter.mode, eval_max_points, execution))
        units[tasks[-1].key] = (step, record, method)

    def started(task: Task) -> None:
        step, record, method = units[task.key]
        reporter.log(f"[{step}/{total}] {record.key} ({record.label}) {method.name}")

    def done(outcome: Outcome) -> None:
        _, record, method = units[outcome.task.key]
        finish(record, method, {**outcome.result, "process_s": outcome.process_s, "peak_rss_mb": outcome.peak_rss_mb,
                                "memory": "peak RSS of the unit process", "node": outcome.node})

    with open_executor(execution, reporter) as executor:
        executor.run(tasks, started, done)
        return summary(executor.describe())


def run_suite(suite: Suite, method_names: list[str], settings: RunSettings, out: Path, reporter: Reporter,
              force: bool = False, isolate: bool = True, report_only: bool = False,
              execution: Execution | None = None) -> RunSummary:
    """Prepare the suite's objects (once), then run its unfinished units through `execution`."""
    out = Path(out).resolve()
    get_methods(method_names)  # unknown names fail before any scene is generated
    prepared = prepare_suite(suite, out, reporter, execution if isolate and not report_only else None)
    summary = run_units(prepared.records, method_names, settings, out, reporter, force=force, isolate=isolate,
                        eval_max_points=suite.eval_max_points, report_only=report_only, execution=execution)
    summary.prepared = prepared.scenes
    return summary
