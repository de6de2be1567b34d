"""`run_scene`: complete every usable, occluded object of a scan, one process per object.

Layout of the work folder (everything written atomically through `fileio`):

    objects.json             `list_objects`' summaries (a re-run does not survey the scan again)
    object-<id>/             `o2recon run`'s layout (views.*, inpaint/, train/, mesh.ply, tsdf.ply,
                             metrics.json), plus task.json (what its process was asked) and
                             result.json (how it ended: ok, interrupted or failed)
    scene.json               per object: status, label, occlusion, runs, time, memory, mesh, metrics;
                             and every invocation that built the folder
    scene.png                the scan from one overview camera, each completed object in colour

Which objects: `--objects ID...` exactly; otherwise with `--sketch DIR` the usable objects with
a folder DIR/<id>/ (a person sketched them, so they are the occluded ones); otherwise the usable
objects that amodal ground truth shows at least `min_occlusion` hidden (`objects.is_occluded`, the
benchmark's rule). A real scan has no amodal ground truth: it needs --objects or --sketch.

Resume: an object whose result.json says `ok` with the same settings is kept as it is. Any other
continues from its checkpoint when its last attempt had the same settings (`RunOptions.resume`:
its views are reused and training goes on where it stopped), and starts afresh otherwise.
"""

from __future__ import annotations

import json
import time
import signal
import threading
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from o2recon_core.config import Config, config_to_dict
from o2recon_core.contract import (FAILED, FINISHED, INTERRUPTED, OBJECTS_JSON, OK, RESULT_JSON, RESUMED, SCENE_JSON,
                                   SCENE_PNG, STARTED, TASK_JSON, ObjectEvent, checkpoint_path, object_work)
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.fileio import write_json
from o2recon_core.objects import MIN_OCCLUSION, ObjectSummary, is_occluded
from o2recon_core.progress import Reporter
from o2recon_core.run.executors import Execution, Outcome, Task, open_executor, unit_progress, unit_task
from o2recon_core.run.object import RunOptions

@dataclass
class SceneOptions:
    """What `o2recon run-scene` lets a user choose besides the settings (`Config`)."""

    objects: list[int] | None = None  # exactly these; None: the occluded (or sketched) ones
    min_occlusion: float = MIN_OCCLUSION
    sketch_root: Path | None = None  # DIR/<id>/<frame id>.png per object
    simulate_sketch: bool = False
    inpaint: bool = True
    baseline: bool = True
    metrics: bool = True
    force: bool = False  # run finished objects again

    def run_options(self, object_id: int, resume: bool) -> RunOptions:
        sketch = None if self.sketch_root is None else self.sketch_root / str(object_id)
        # not resuming, run-scene has decided to start the object over (`run_scene`)
        return RunOptions(sketch_dir=sketch, simulate_sketch=self.simulate_sketch, inpaint=self.inpaint,
                          baseline=self.baseline, metrics=self.metrics, resume=resume, force=not resume)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _options_json(options: RunOptions) -> dict[str, Any]:
    return {**asdict(options), "sketch_dir": None if options.sketch_dir is None else str(options.sketch_dir)}


def object_settings(config: Config, options: RunOptions) -> dict[str, Any]:
    """What decides an object's result: every setting and option but whether it resumed (or
    started over); as JSON values (tuples as lists), to compare with what a result file says."""
    chosen = {k: v for k, v in _options_json(options).items() if k != "force"}
    return json.loads(json.dumps({"config": config_to_dict(config), "options": {**chosen, "resume": None}}))


# --- which objects --------------------------------------------------------------------------------

def scene_objects(scene: Any, work: Path, reporter: Reporter, selection: Any = None) -> list[ObjectSummary]:
    """`list_objects` of the scan with the run's frame `selection`, cached in WORK/objects.json for
    this scan, frame count and selection."""
    from o2recon_core.objects import ObjectSelection, list_objects

    selection = selection or ObjectSelection()
    key = {"scene": str(Path(scene.path).resolve()), "frames": len(scene.frame_ids), "selection": selection.to_json()}
    cached = _read_json(work / OBJECTS_JSON)
    if cached and cached.get("key") == key:
        return [ObjectSummary(**o) for o in cached["objects"]]
    reporter.log(f"listing the objects of {scene.path}")
    summaries = list_objects(scene, selection, lambda s, t: reporter.progress("objects", s, t))
    write_json(work / OBJECTS_JSON, {"key": key, "objects": [s.to_json() for s in summaries]})
    return summaries


def choose_objects(summaries: list[ObjectSummary], options: SceneOptions, scene_path: Path) -> list[ObjectSummary]:
    """The objects to complete, by id (see the module's docstring for the rule)."""
    by_id = {s.id: s for s in summaries}
    listing = ", ".join(f"{s.id} ({s.label})" for s in summaries if s.usable) or "none"
    if options.objects is not None:
        unknown = [i for i in options.objects if i not in by_id]
        if unknown:
            raise ConfigError(f"{scene_path}: no object {', '.join(map(str, unknown))}: it does not exist in the "
                              f"instance images; usable objects: {listing} (`o2recon objects` lists them all)")
        unusable = [by_id[i] for i in options.objects if not by_id[i].usable]
        if unusable:
            raise ConfigError(f"{scene_path}: object(s) {', '.join(f'{s.id} ({s.label}, {s.frames} frames)' for s in unusable)} "
                              f"are seen in too few frames to be reconstructed; usable objects: {listing}")
        return [by_id[i] for i in sorted(set(options.objects))]
    if options.sketch_root is not None:
        if not options.sketch_root.is_dir():
            raise ConfigError(f"{options.sketch_root}: no such sketch folder (expected one folder per object, "
                              "DIR/<object id>/<frame id>.png)")
        named = {int(p.name) for p in options.sketch_root.iterdir() if p.is_dir() and p.name.isdigit()}
        chosen = [s for s in summaries if s.id in named and s.usable]
        if not chosen:
            raise ConfigError(f"{options.sketch_root}: no folder named after a usable object's id "
                              f"(DIR/<object id>/<frame id>.png); usable objects: {listing}")
        return chosen
    if all(s.occlusion is None for s in summaries):
        raise ConfigError(f"{scene_path}: the scan has no amodal ground truth, so which objects are occluded is "
                          "unknown; name them with --objects ID... or sketch them into --sketch DIR/<id>/")
    chosen = [s for s in summaries if is_occluded(s, options.min_occlusion)]
    if not chosen:
        raise O2ReconError(f"{scene_path}: no usable object is at least {options.min_occlusion:.0%} hidden; "
                           f"lower --min-occlusion or name objects with --objects (usable: {listing})")
    return chosen


# --- running ----------------------------------------------------------------------------------------

@dataclass
class _Entry:
    """One chosen object on its way through this invocation."""

    summary: ObjectSummary
    settings: dict[str, Any]
    runs: int  # processes started (on Ray: submitted) for it, over every invocation
    task: Task | None = None  # None: finished earlier with the same settings
    resume: bool = False  # its process continues the last attempt's checkpoint


def _entry_json(work: Path, entry: _Entry) -> dict[str, Any]:
    """The object's line in scene.json, from its result file."""
    s = entry.summary
    owork = object_work(work, s.id)
    result = _read_json(owork / RESULT_JSON) or {"status": "not run"}
    summary = result.get("summary", {})
    line: dict[str, Any] = {"id": s.id, "label": s.label, "occlusion": s.occlusion, "status": result["status"],
                            "runs": entry.runs, "work": owork.name}
    if result["status"] == OK:
        line.update(time_s=summary.get("timings", {}).get("total_s"), iterations=summary.get("iterations"),
                    peak_rss_mb=result.get("peak_rss_mb"), node=result.get("node"),
                    mesh=str(Path(summary["mesh"]).resolve().relative_to(work)))
        if "metrics" in summary:
            line["metrics"] = summary["metrics"]
    elif result["status"] == INTERRUPTED:
        line["iterations"] = summary.get("iterations")
    elif "error" in result:
        line["error"] = result["error"]
    return line


def _is_done(result: dict | None, settings: dict) -> bool:
    return result is not None and result.get("status") == OK and result.get("settings") == settings


def run_scene(scene_path: str | Path, work: str | Path, config: Config, options: SceneOptions,
              execution: Execution | None = None, reporter: Reporter | None = None) -> dict[str, Any]:
    """Complete the chosen objects of the scan (those not finished yet) through `execution`'s
    executor; writes and returns scene.json's content, and draws scene.png."""
    from o2recon_core.workfolder import claim_work_folder

    with claim_work_folder(work):  # each object's process claims its own object-<id>/
        return _run_scene(Path(scene_path).resolve(), Path(work).resolve(), config, options,
                          execution or Execution(), reporter or Reporter("quiet"))


def _run_scene(scene_path: Path, work: Path, config: Config, options: SceneOptions, execution: Execution,
               reporter: Reporter) -> dict[str, Any]:
    from o2recon_core.provenance import git_commit, load_average
    from o2recon_core.scan import open_scene

    start, load_start = time.monotonic(), load_average()
    scene = open_scene(scene_path)
    chosen = choose_objects(scene_objects(scene, work, reporter, config.selection), options, scene_path)
    previous = _read_json(work / SCENE_JSON) or {}
    earlier_runs = {int(o["id"]): int(o.get("runs", 0)) for o in previous.get("objects", [])}

    entries: list[_Entry] = []
    for s in chosen:
        owork = object_work(work, s.id)
        settings = object_settings(config, options.run_options(s.id, resume=False))
        entry = _Entry(s, settings, earlier_runs.get(s.id, 0))
        entries.append(entry)
        if not options.force and _is_done(_read_json(owork / RESULT_JSON), settings):
            continue
        last = _read_json(owork / TASK_JSON)
        resume = (not options.force and checkpoint_path(owork).is_file() and last is not None
                  and last.get("settings") == settings)
        run_options = options.run_options(s.id, resume)
        write_json(owork / TASK_JSON, {"scene": str(scene_path), "object_id": s.id, "work": str(owork),
                                       "config": settings["config"], "options": _options_json(run_options),
                                       "settings": settings, "result": str(owork / RESULT_JSON),
                                       "progress": unit_progress(execution, reporter.mode)})
        entry.resume = resume
        entry.task = unit_task(f"object {s.id}", "o2recon_core.run.object_task", owork / TASK_JSON,
                               owork / RESULT_JSON, execution, config.device)
    todo = [e for e in entries if e.task is not None]
    by_key = {e.task.key: e for e in todo}
    total, finished = len(entries), len(entries) - len(todo)
    reporter.log(f"{total} object(s) to complete: {len(todo)} to run, {finished} finished earlier"
                 + (f" ({', '.join(str(e.summary.id) for e in entries if e.task is None)})" if finished else ""))
    counts = {"ran": 0, FAILED: 0, INTERRUPTED: 0}

    def started(task: Task) -> None:
        entry = by_key[task.key]
        entry.runs += 1
        s = entry.summary
        hidden = "" if s.occlusion is None else f", {s.occlusion:.0%} hidden"
        reporter.event(ObjectEvent(RESUMED if entry.resume else STARTED, s.id, s.label, s.occlusion).to_json(),
                       f"object {s.id} ({s.label}{hidden}): {'resuming from its checkpoint' if entry.resume else 'starting'}")

    def done(outcome: Outcome) -> None:
        nonlocal finished
        entry = by_key[outcome.task.key]
        result = {**outcome.result, "settings": entry.settings, "process_s": round(outcome.process_s, 2),
                  "peak_rss_mb": outcome.peak_rss_mb, "node": outcome.node, "exit_code": outcome.exit_code}
        write_json(outcome.task.result, result)
        counts["ran"] += 1
        finished += 1
        s = entry.summary
        if result["status"] == OK:
            line = f"object {s.id} ({s.label}) done in {outcome.process_s:.0f} s"
            m = result["summary"].get("metrics", {}).get("o2recon", {}).get("complete")
            if m:
                line += f"; gt/complete F@5cm {m['fscore']:.3f}, CD {m['chamfer_cm']:.2f} cm"
        else:
            counts[FAILED if result["status"] == FAILED else INTERRUPTED] += 1
            line = f"object {s.id} ({s.label}) {result['status']}: {result.get('error', 'checkpoint kept')}"
        reporter.event(ObjectEvent(FINISHED, s.id, s.label, s.occlusion, result["status"]).to_json(), line)
        reporter.progress("scene", finished, total, message=f"object {s.id}")

    described: dict[str, Any] = {}
    interrupted = False
    try:
        if todo:
            with _sigterm_as_interrupt(), open_executor(execution, reporter) as executor:
                executor.run([e.task for e in todo], started, done)
                described = executor.describe()
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        lines = [_entry_json(work, e) for e in entries]
        summary = {
            "scene": str(scene_path), "work": str(work), "git_commit": git_commit(),
            "selection": {"objects": [e.summary.id for e in entries], "min_occlusion": options.min_occlusion,
                          "rule": ("--objects" if options.objects is not None
                                   else "--sketch folders" if options.sketch_root is not None else "occluded")},
            "settings": {"config": config_to_dict(config), "options": {
                "sketch": None if options.sketch_root is None else str(options.sketch_root),
                "simulate_sketch": options.simulate_sketch, "inpaint": options.inpaint,
                "baseline": options.baseline, "metrics": options.metrics}},
            "objects": lines,
            "overview": None,
            "runs": previous.get("runs", []) + [{
                "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), **counts,
                "skipped": len(entries) - len(todo), "interrupted_by_user": interrupted,
                "execution": execution.to_json(), "executor": described,
                "load_average": {"start": load_start, "end": load_average()},
                "wall_s": round(time.monotonic() - start, 1)}],
        }
        if not interrupted:
            summary["overview"] = _draw(scene, work, lines, reporter)
        write_json(work / SCENE_JSON, summary)
    done_count = sum(1 for line in lines if line["status"] == OK)
    reporter.log(f"{done_count} of {total} object(s) completed; {work / SCENE_JSON}"
                 + (f", {work / SCENE_PNG}" if summary["overview"] else ""))
    return summary


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (the add-on's cancel, a job scheduler's stop) ends the run as Ctrl-C does: the
    running objects save their checkpoints and scene.json says where each stopped."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _draw(scene: Any, work: Path, lines: list[dict[str, Any]], reporter: Reporter) -> str | None:
    """scene.png with every completed object, or None when none is."""
    from o2recon_core.run.overview import draw_overview

    completed = [(line["id"], line["label"], work / line["mesh"]) for line in lines if line["status"] == OK]
    if not completed:
        return None
    reporter.log("drawing the scene with its completed objects")
    draw_overview(scene, completed, work / SCENE_PNG)
    return SCENE_PNG
