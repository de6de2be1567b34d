"""Complete objects: a queue of core runs, their progress on the panel, cancel, resume, placement.

Each object runs `python -m o2recon_core --progress json run ...` in a subprocess of the
configured interpreter, in a run folder `<object>/.run-*` (see `staging`). Only when the core
exits cleanly *and* reported its result does the run folder become `<object>/result` and the
mesh get placed, so a cancel or an error leaves earlier results and the scene as they were. A
run that stopped after training began keeps its folder with the core's checkpoint, and the next
Complete offers to continue it with `--resume` (or to start over). Cancel never waits: it
signals the core, and its exit arrives through the same events. In the UI a `bpy.app.timers`
callback drains them; in background mode (where timers never fire) `run_blocking` follows the
same path synchronously.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import bpy

from o2recon_core.contract import MESH_PLY, OBJECT_EVENT

from ..io import staging
from ..io.jobs import CoreJob, JobEvent
from .place import place_result, ResultError
from .preferences import Settings, interpreter_status, settings
from .properties import tag_redraw
from .runner import POLL_S, RUNNERS, JobRunner, busy_runners



@dataclass
class Request:
    scene_name: str  # the bpy scene to update (looked up again on every tick: data may be replaced)
    scan_path: str
    object_id: int
    label: str
    object_dir: Path
    sketch_dir: Path | None  # None: simulate sketches from ground truth
    preset: str = "fast"
    iters: int = 0
    overrides: tuple[str, ...] = ()  # the core's `--set KEY=VALUE` training settings
    resume_from: Path | None = None  # a stopped run folder to continue from its checkpoint


def core_argv(python: str, request: Request, work: Path, s: Settings) -> list[str]:
    argv = [python, "-m", "o2recon_core", "--progress", "json", "run", request.scan_path,
            "--object", str(request.object_id), "--work", str(work), "--preset", request.preset,
            "--device", s.device, "--no-baseline"]  # the TSDF baseline is for benchmarks only
    argv += ["--sketch", str(request.sketch_dir)] if request.sketch_dir is not None else ["--simulate-sketch"]
    if request.resume_from is not None:
        argv.append("--resume")
    return argv + training_flags(request.iters, request.overrides, s)


#: The panel's Sketch Trim choices as the core's in-painting settings (o2recon_core/inpaint/trim.py).
SKETCH_TRIM_SETTINGS = {"spill": ("inpaint.sketch_trim_rule=spill",), "fixed": ("inpaint.sketch_trim_rule=fixed",),
                        "off": ("inpaint.sketch_trim=0",)}


def sketch_trim_overrides(state) -> tuple[str, ...]:
    """The `--set` settings of the scene's Sketch Trim choice, for `run` and `run-scene` alike."""
    return SKETCH_TRIM_SETTINGS[state.sketch_trim]


def training_flags(iters: int, overrides: tuple[str, ...], s: Settings) -> list[str]:
    """The flags `run` and `run-scene` share: iterations, `--set` settings, the preferences' models."""
    argv = ["--iters", str(iters)] if iters > 0 else []
    for override in overrides:
        argv += ["--set", override]
    if s.inpaint_model:
        argv += ["--backend", "diffusers", "--model", s.inpaint_model]
    if s.clip_model:
        argv += ["--clip", s.clip_model]
    return argv


def show_progress(state, event: JobEvent) -> None:
    """A core progress or log line on the panel's job fields."""
    if event.kind == "progress":
        state.job_stage = str(event.data.get("stage", ""))
        state.job_percent = _percent(event.data)
        losses = event.data.get("losses") or {}
        state.job_loss = f"{losses['total']:.4g}" if "total" in losses else \
            ", ".join(f"{k} {v:.3g}" for k, v in list(losses.items())[:2])
        state.job_eta = _eta_text(event.data.get("eta_s"))
    elif event.kind in ("log", OBJECT_EVENT):
        state.job_message = str(event.data.get("message", ""))[:200]


def _percent(data: dict) -> float:
    total = data.get("total") or 0
    return 100.0 * float(data.get("step", 0)) / float(total) if total else 0.0


def _eta_text(eta: float | None) -> str:
    if eta is None:
        return ""
    eta = int(round(eta))
    return f"{eta // 60} min {eta % 60:02d} s" if eta >= 60 else f"{eta} s"


class CompletionQueue(JobRunner):
    """Runs requests one after another; the state on the bpy scene mirrors the running one."""

    def __init__(self) -> None:
        super().__init__()
        self.pending: list[Request] = []
        self.current: Request | None = None
        self.job: CoreJob | None = None
        self.run_dir: Path | None = None
        self.settings: Settings | None = None
        self.on_placed: Callable[[Request, bpy.types.Object], None] | None = None

    @property
    def busy(self) -> bool:
        return self.current is not None or bool(self.pending)

    def submit(self, requests: list[Request], s: Settings) -> None:
        self.settings = s
        for r in requests:
            state = self._state(r)
            item = state.item(r.object_id) if state is not None else None
            if item is not None:
                item.status = "queued"
        self.pending.extend(requests)
        if self.current is None:
            self._start_next()

    def _state(self, request: Request):
        scene = bpy.data.scenes.get(request.scene_name)
        return scene.o2recon if scene is not None else None

    def _start_next(self) -> None:
        if not self.pending:
            self.current = self.job = self.run_dir = None
            return
        request = self.current = self.pending.pop(0)
        s = self.settings
        request.object_dir.mkdir(parents=True, exist_ok=True)
        staging.clean_runs(request.object_dir, keep=request.resume_from)  # leftovers, or the run not resumed
        self.run_dir = request.resume_from or staging.new_run(request.object_dir)
        self.job = CoreJob(core_argv(s.python, request, self.run_dir, s)).start()
        state = self._state(request)
        if state is not None:
            state.job_running, state.job_object_id = True, request.object_id
            state.job_stage, state.job_percent, state.job_loss, state.job_eta = "starting", 0.0, "", ""
            state.job_message = f"{request.label} {request.object_id}"
            item = state.item(request.object_id)
            if item is not None:
                item.status = "running"

    def handle(self, event: JobEvent) -> None:
        if event.kind == "exit":
            self._finish()
            return
        state = self._state(self.current) if self.current is not None else None
        if state is not None:
            show_progress(state, event)

    def _finish(self) -> None:
        request, job, run = self.current, self.job, self.run_dir
        state = self._state(request)
        item = state.item(request.object_id) if state is not None else None
        ok = job.returncode == 0 and not job.cancelled and job.result is not None and (run / MESH_PLY).is_file()
        status, error = "done", ""
        if ok:
            result_dir = request.object_dir / "result"
            scene = bpy.data.scenes.get(request.scene_name)
            try:
                staging.promote(run, result_dir)
                obj = place_result(scene, request.object_id, request.label, result_dir)
                if self.on_placed is not None:
                    self.on_placed(request, obj)
            except (ResultError, ValueError, OSError) as exc:
                status, error = "failed", str(exc)
        else:
            kept = staging.keep_if_resumable(run)
            status = ("stopped" if kept else "cancelled") if job.cancelled else "failed"
            if not job.cancelled:
                error = job.error or f"object {request.object_id}: the core finished without a result"
                error += "; its checkpoint is kept: Complete resumes it" if kept else ""
        if state is not None:
            if item is not None:
                item.status = status
            if error:
                state.last_error = f"{request.label} {request.object_id}: {error}"
            if status == "stopped":
                state.job_message = f"{request.label} {request.object_id}: stopped; Complete resumes it"
            state.job_running = False
            state.job_stage = status
            state.job_percent = 100.0 if status == "done" else state.job_percent
        self._start_next()

    def cancel(self) -> None:
        """Signal the running job and drop the queue, without waiting: the job's exit event
        (drained by the timer, or `run_blocking`) keeps or removes its run folder."""
        for r in self.pending:
            state = self._state(r)
            item = state.item(r.object_id) if state is not None else None
            if item is not None:
                item.status = "cancelled"
        self.pending.clear()
        if self.job is not None:
            self.job.cancel()

    def forget(self) -> None:
        """Unregistering: stop the job and drop the queue's state. Nobody drains its exit any
        more, so its run folder stays, and the next Complete resumes or removes it."""
        self.cancel()
        self.current = self.job = self.run_dir = None


QUEUE = CompletionQueue()


def _tick() -> float | None:
    more = QUEUE.drain()
    tag_redraw()
    return POLL_S if more else None


def requests_for(context: bpy.types.Context, object_ids: list[int], s: Settings, sketch_root: Path | None = None,
                 overrides: tuple[str, ...] = (), resume: bool = True) -> list[Request]:
    """One request per object; sketches from `s`'s work folder unless `sketch_root` is given
    (`<root>/<object>/` when it exists, else `<root>` itself for a single object). With `resume`,
    an object with a stopped run continues it; without, it starts over (and the run is removed)."""
    state = context.scene.o2recon
    overrides = (*sketch_trim_overrides(state), *overrides)  # the caller's settings win
    out = []
    for oid in object_ids:
        item = state.item(oid)
        if state.simulate_sketch:
            sketch_dir = None
        elif sketch_root is not None:
            sketch_dir = sketch_root / str(oid) if (sketch_root / str(oid)).is_dir() else sketch_root
        else:
            sketch_dir = s.sketch_dir(state.scan_name, oid)
        object_dir = s.object_dir(state.scan_name, oid)
        out.append(Request(context.scene.name, state.scan_path, oid, item.label if item else "object", object_dir,
                           sketch_dir, state.preset, state.iters, overrides,
                           staging.resumable_run(object_dir) if resume else None))
    return out


def check_ready(requests: list[Request], s: Settings) -> str | None:
    """Why these requests cannot run now (a sentence for the user), or None."""
    if not requests:
        return "Tick the objects to complete (or choose one)"
    if not requests[0].scan_path:
        return "Import a scan first"
    for r in requests:
        if r.sketch_dir is not None and not any(r.sketch_dir.glob("*.png")):
            return (f"Object {r.object_id} has no sketches in {r.sketch_dir}: sketch 1-3 frames, "
                    "or enable Simulate Sketches")
    ok, message = interpreter_status(s.python)
    return None if ok else (f"Core interpreter not usable: {message} (set Core Python in the add-on "
                            "preferences, or pass run.py --python)")


def stopped_run(context: bpy.types.Context, object_id: int) -> Path | None:
    """The object's stopped run that Complete would resume (not the one running now)."""
    state = context.scene.o2recon
    run = staging.resumable_run(settings(context).object_dir(state.scan_name, object_id))
    return None if run is not None and run == QUEUE.run_dir else run


class O2RECON_OT_complete(bpy.types.Operator):
    """Complete the ticked objects (or the active one) with the core, in the background"""

    bl_idname = "o2recon.complete"
    bl_label = "Complete Objects"

    resume: bpy.props.BoolProperty(name="Resume Stopped Runs", default=True, options={"SKIP_SAVE"},
                                   description="Continue stopped runs from their checkpoints; off: start over "
                                               "and discard them")

    def _ids(self, context: bpy.types.Context) -> list[int]:
        state = context.scene.o2recon
        ids = [o.object_id for o in state.objects if o.selected and not (QUEUE.busy and o.status in ("queued", "running"))]
        if not ids and state.active_item() is not None:
            ids = [state.active_item().object_id]
        return ids

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        """Ask first when some of the objects have a stopped run to resume."""
        if any(stopped_run(context, oid) is not None for oid in self._ids(context)):
            return context.window_manager.invoke_props_dialog(self)
        return self.execute(context)

    def draw(self, context: bpy.types.Context) -> None:
        stopped = [oid for oid in self._ids(context) if stopped_run(context, oid) is not None]
        self.layout.label(text=f"Object(s) {', '.join(map(str, stopped))} stopped before finishing")
        self.layout.prop(self, "resume")

    def execute(self, context: bpy.types.Context) -> set[str]:
        if any(r is not QUEUE for r in busy_runners()):
            self.report({"ERROR"}, "Complete All is running: cancel it first, or wait")
            return {"CANCELLED"}
        state = context.scene.o2recon
        ids = self._ids(context)
        s = settings(context)
        requests = requests_for(context, ids, s, resume=self.resume)
        problem = check_ready(requests, s)
        if problem:
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}
        state.last_error = ""
        QUEUE.submit(requests, s)
        if bpy.app.background:
            QUEUE.run_blocking()
            if state.last_error:
                self.report({"ERROR"}, state.last_error)
                return {"CANCELLED"}
            self.report({"INFO"}, f"Completed {len(ids)} object(s)")
        elif not bpy.app.timers.is_registered(_tick):
            bpy.app.timers.register(_tick, first_interval=POLL_S)
        return {"FINISHED"}


class O2RECON_OT_cancel(bpy.types.Operator):
    """Stop the running completion and drop the queue; the scene and earlier results stay as they were, and a
    run stopped during training keeps its checkpoint for Complete to resume"""

    bl_idname = "o2recon.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return bool(busy_runners())

    def execute(self, context: bpy.types.Context) -> set[str]:
        for runner in RUNNERS:
            runner.cancel()
        self.report({"INFO"}, "Stopping the completion")
        return {"FINISHED"}


class O2RECON_OT_discard_run(bpy.types.Operator):
    """Delete the chosen object's stopped run, so Complete starts it over"""

    bl_idname = "o2recon.discard_run"
    bl_label = "Discard Stopped Run"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        item = context.scene.o2recon.active_item()
        return item is not None and stopped_run(context, item.object_id) is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        state = context.scene.o2recon
        object_dir = settings(context).object_dir(state.scan_name, state.active_item().object_id)
        staging.clean_runs(object_dir, keep=QUEUE.run_dir)
        return {"FINISHED"}


CLASSES = (O2RECON_OT_complete, O2RECON_OT_cancel, O2RECON_OT_discard_run)


def unregister() -> None:
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    QUEUE.forget()
