"""Complete All: every occluded object of the scan in one `o2recon run-scene`, placed as each ends.

One core process (`python -m o2recon_core --progress json run-scene ...`, through the same
`CoreJob` as Complete) works in `<work>/<scan>/all/`. Which objects: with Simulate Sketches, the
ones the core finds occluded (its ground-truth rule); otherwise the objects the artist sketched,
whose sketches are staged as `all/sketches/<id>/<frame>.png`. The panel follows its JSON lines:
an object's start and end from its object events (`scene_run.object_event`), its status from the
`result.json` run-scene writes, and places every finished mesh at once, so Cancel (SIGTERM: the running object saves its checkpoint) keeps
what finished. Re-running Complete All resumes: run-scene skips the objects already done with
the same settings and continues the stopped one from its checkpoint. Timers drive it in the UI;
`run_blocking` in background mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import bpy

from o2recon_core.contract import FINISHED

from ..io import scene_run
from ..io.jobs import CoreJob, JobEvent
from .complete import check_ready, requests_for, show_progress, sketch_trim_overrides, training_flags
from .place import ResultError, place_result
from .preferences import Settings, settings
from .properties import tag_redraw
from .runner import POLL_S, JobRunner, busy_runners

STAGING = "all"


@dataclass
class SceneRequest:
    scene_name: str
    scan_path: str
    work: Path  # run-scene's work folder
    sketch_root: Path | None  # DIR/<id>/<frame>.png; None: simulate sketches
    preset: str = "fast"
    iters: int = 0
    overrides: tuple[str, ...] = ()
    force: bool = False  # run finished objects again
    queued: tuple[int, ...] = ()  # the objects known to run (the sketched ones; with simulate, the core decides)



def scene_argv(python: str, r: SceneRequest, s: Settings) -> list[str]:
    argv = [python, "-m", "o2recon_core", "--progress", "json", "run-scene", r.scan_path, "--work", str(r.work),
            "--preset", r.preset, "--device", s.device, "--no-baseline"]
    argv += ["--sketch", str(r.sketch_root)] if r.sketch_root is not None else ["--simulate-sketch"]
    return argv + (["--force"] if r.force else []) + training_flags(r.iters, r.overrides, s)


class SceneRun(JobRunner):
    """The one run-scene process; its objects' statuses and meshes go onto the bpy scene."""

    def __init__(self) -> None:
        super().__init__()
        self.request: SceneRequest | None = None
        self.job: CoreJob | None = None
        self.placed: set[int] = set()  # objects placed by this run
        self.chosen: list[int] = []  # the objects run-scene completed or tried, from its result
        self.on_placed: Callable[[int, bpy.types.Object], None] | None = None

    def start(self, request: SceneRequest, s: Settings) -> None:
        self.request, self.placed, self.chosen = request, set(), []
        request.work.mkdir(parents=True, exist_ok=True)
        self.job = CoreJob(scene_argv(s.python, request, s)).start()
        state = self._state()
        if state is not None:
            state.job_running, state.job_object_id = True, -1
            state.job_stage, state.job_percent, state.job_loss, state.job_eta = "starting", 0.0, "", ""
            state.job_message, state.last_error = "Complete All: listing the occluded objects", ""
            for oid in request.queued:
                item = state.item(oid)
                if item is not None:
                    item.status = "queued"

    def _state(self):
        scene = bpy.data.scenes.get(self.request.scene_name) if self.request is not None else None
        return scene.o2recon if scene is not None else None

    def handle(self, event: JobEvent) -> None:
        state = self._state()
        if event.kind == "exit":
            self._finish(state)
            return
        if state is None:
            return
        if event.kind == "progress" and event.data.get("stage") == "scene":
            state.job_message = f"Complete All: {event.data.get('step')} of {event.data.get('total')} object(s) ended"
            return
        show_progress(state, event)
        change = scene_run.object_event(event)
        if change is None:
            return
        if change.phase == FINISHED:  # its result file is written: place it, show its status
            self._collect(state)
            return
        state.job_object_id, state.job_percent = change.object_id, 0.0
        item = state.item(change.object_id)
        if item is not None:
            item.status = "running"

    def _collect(self, state) -> None:
        """Statuses from the result files; every newly finished mesh placed."""
        scene = bpy.data.scenes.get(self.request.scene_name)
        results = scene_run.object_results(self.request.work, [o.object_id for o in state.objects])
        for oid, result in results.items():
            item = state.item(oid)
            status = {"ok": "done", "interrupted": "stopped"}.get(result.get("status"), "failed")
            if status == "done" and oid not in self.placed:
                try:
                    mesh = Path(result["summary"]["mesh"])
                    obj = place_result(scene, oid, item.label if item else "object", mesh.parent)
                except (KeyError, TypeError, ResultError, ValueError, OSError) as exc:
                    status, state.last_error = "failed", f"object {oid}: {exc}"
                else:
                    self.placed.add(oid)
                    if self.on_placed is not None:
                        self.on_placed(oid, obj)
            elif status == "failed" and result.get("error"):
                state.last_error = f"object {oid}: {result['error']}"[:360]
            if item is not None:
                item.status = status

    def _finish(self, state) -> None:
        job = self.job
        if job.result is not None and isinstance(job.result.get("objects"), list):
            self.chosen = [int(o["id"]) for o in job.result["objects"]]
        if state is not None:
            self._collect(state)
            for item in state.objects:  # started but never wrote a result (killed), or never started
                if item.status in ("running", "queued"):
                    item.status = "stopped" if job.cancelled else "failed"
            if job.error and not job.cancelled and job.returncode not in (0, 1):
                state.last_error = f"Complete All: {job.error}"[:360]
            done = len(self.placed)
            state.job_message = (f"Complete All: {done} object(s) placed"
                                 + ("; stopped: Complete All resumes it" if job.cancelled else ""))
            state.job_running, state.job_stage = False, "stopped" if job.cancelled else "done"
        self.job = None

    def cancel(self) -> None:
        if self.job is not None:
            self.job.cancel()

    def forget(self) -> None:
        self.cancel()
        self.job = None


SCENE_RUN = SceneRun()


def _tick() -> float | None:
    more = SCENE_RUN.drain()
    tag_redraw()
    return POLL_S if more else None


def scene_request(context: bpy.types.Context, s: Settings, sketch_root: Path | None = None,
                  overrides: tuple[str, ...] = (), force: bool = False) -> tuple[SceneRequest | None, str | None]:
    """The run-scene request for the scan, or why there is none. Without Simulate Sketches and
    without `sketch_root`, the objects the artist sketched are staged (`requests_for` finds their
    sketch folders, `check_ready` checks them and the interpreter, as Complete does)."""
    state = context.scene.o2recon
    if not state.scan_path:
        return None, "Import a scan first"
    work = s.work_dir / state.scan_name / STAGING
    requests = requests_for(context, [o.object_id for o in state.objects if o.usable], s, sketch_root, resume=False)
    if not state.simulate_sketch:  # only the sketched objects: DIR/<id>/ given, or the panel's own
        requests = [r for r in requests if (sketch_root is None or r.sketch_dir.name == str(r.object_id))
                    and r.sketch_dir.is_dir() and any(r.sketch_dir.glob("*.png"))]
        if not requests:
            return None, (f"{sketch_root}: no folder <object id>/ of sketch PNGs" if sketch_root else
                          "Sketch at least one object (or enable Simulate Sketches on a generated scene)")
    problem = check_ready(requests, s)
    if problem:
        return None, problem
    if not state.simulate_sketch and sketch_root is None:
        sketch_root = scene_run.stage_sketches({r.object_id: r.sketch_dir for r in requests}, work)
    return SceneRequest(context.scene.name, state.scan_path, work, None if state.simulate_sketch else sketch_root,
                        state.preset, state.iters, (*sketch_trim_overrides(state), *overrides), force,
                        () if state.simulate_sketch else tuple(r.object_id for r in requests)), None


class O2RECON_OT_complete_all(bpy.types.Operator):
    """Complete every occluded object of the scan in one core run (the sketched ones, or with Simulate Sketches
    those ground truth shows hidden), placing each as it finishes; a second run resumes and skips finished ones"""

    bl_idname = "o2recon.complete_all"
    bl_label = "Complete All"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return not busy_runners()

    def execute(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        request, problem = scene_request(context, s)
        if problem:
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}
        SCENE_RUN.start(request, s)
        if bpy.app.background:
            SCENE_RUN.run_blocking()
            self.report({"INFO"}, context.scene.o2recon.job_message)
        elif not bpy.app.timers.is_registered(_tick):
            bpy.app.timers.register(_tick, first_interval=POLL_S)
        return {"FINISHED"}


CLASSES = (O2RECON_OT_complete_all,)


def unregister() -> None:
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    SCENE_RUN.forget()
