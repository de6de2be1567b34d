"""Add-on preferences: the core's interpreter (or setting one up), the work folder, models, device.

`settings(context)` turns them into a plain `Settings`, with defaults when the add-on runs
without being enabled as an extension (run.py imports the package directly). *Set Up the Core*
and *Check* run as an `io.core_env.EnvTask`, polled by a timer: Blender's thread never waits
for pip or for the import of torch (headless, where timers never fire, the operators wait).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..io.core_env import TORCH_BUILDS, EnvTask, env_python, probe_step, setup_steps

from o2recon_core.errors import O2ReconError  # after ..io: importable once io.core_path ran

#: The add-on's module name: `bl_ext.<repo>.o2recon` as an extension (two packages above this one),
#: `o2recon_blender` when a script imports the checkout's package directly.
ADDON_ID = __package__.rsplit(".", 2)[0]

#: The interpreter check's answer per interpreter: (ok, message); ok is None while it runs.
_checked: dict[str, tuple[bool | None, str]] = {}

#: The set-up or check running now (one at a time), and the last set-up's outcome.
_task: EnvTask | None = None
_setup_outcome: tuple[bool | None, str] = (None, "")

_POLL_S = 0.25
_CHECK_TIMEOUT_S = 120.0


@dataclass
class Settings:
    python: str
    work_dir: Path
    inpaint_model: str = ""
    clip_model: str = ""
    device: str = "cpu"

    def object_dir(self, scan_name: str, object_id: int) -> Path:
        """`<work>/<scan>/<object>`: sketches/ (what the artist painted) and result/ (the core's output)."""
        return self.work_dir / scan_name / str(int(object_id))

    def sketch_dir(self, scan_name: str, object_id: int) -> Path:
        return self.object_dir(scan_name, object_id) / "sketches"

    def room_dir(self, scan_name: str) -> Path:
        """`<work>/<scan>/room`: the room run.py --room builds (`o2recon room --out`), imported as meshes."""
        return self.work_dir / scan_name / "room"


def interpreter_status(python: str, refresh: bool = False) -> tuple[bool, str]:
    """The cached check, waiting for it (a Python that imports torch: seconds); for headless
    callers and a first Complete. The preferences' Check runs it off Blender's thread instead."""
    ok, message = _checked.get(python, (None, ""))
    if refresh or ok is None:
        task = EnvTask([probe_step(python)]).start()
        try:
            task.wait(timeout=_CHECK_TIMEOUT_S)
            ok, message = bool(task.ok), task.message
        except TimeoutError:
            ok, message = False, f"{python}: no answer within {_CHECK_TIMEOUT_S:.0f} s"
        _checked[python] = (ok, message)
    return bool(ok), message


def core_env_dir(create: bool = False) -> Path | None:
    """Where *Set Up the Core* makes its environment: the extension's user folder (None when
    the add-on does not run as an extension and has no such folder)."""
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path="core-env", create=create))
    except (ValueError, KeyError, RuntimeError):
        return None


def default_work_dir() -> Path:
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path="work", create=True))
    except (ValueError, KeyError, RuntimeError):  # not running as an extension
        return Path(bpy.app.tempdir or "/tmp") / "o2recon-work"


def addon_preferences(context: bpy.types.Context) -> "O2ReconPreferences | None":
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def settings(context: bpy.types.Context) -> Settings:
    prefs = addon_preferences(context)
    if prefs is None:
        return Settings(python=sys.executable, work_dir=default_work_dir())
    return Settings(python=bpy.path.abspath(prefs.python_path) if prefs.python_path else sys.executable,
                    work_dir=Path(bpy.path.abspath(prefs.work_dir)) if prefs.work_dir else default_work_dir(),
                    inpaint_model=bpy.path.abspath(prefs.inpaint_model) if prefs.inpaint_model else "",
                    clip_model=bpy.path.abspath(prefs.clip_model) if prefs.clip_model else "",
                    device=prefs.device)


def _redraw_preferences() -> None:
    for window in getattr(bpy.context.window_manager, "windows", ()):
        for area in window.screen.areas:
            if area.type == "PREFERENCES":
                area.tag_redraw()


def _run(task: EnvTask) -> None:
    """Start `task`: polled by a timer in the UI, waited for headless."""
    global _task, _setup_outcome
    _task = task.start()
    if _is_setup(task):
        _setup_outcome = (None, "")
    else:
        _checked[task.python] = (None, f"{task.python}: checking...")
    if bpy.app.background:
        task.wait(timeout=None if _is_setup(task) else _CHECK_TIMEOUT_S)
        _finish(task)
    else:
        bpy.app.timers.register(_poll, first_interval=_POLL_S)


def _is_setup(task: EnvTask) -> bool:
    return len(task.steps) > 1  # a lone probe is a check


def _poll() -> float | None:
    task = _task
    if task is None:
        return None
    running = task.poll()
    _redraw_preferences()
    if running:
        return _POLL_S
    _finish(task)
    return None


def _finish(task: EnvTask) -> None:
    """Record how `task` ended; a finished set-up points the add-on at its environment."""
    global _task, _setup_outcome
    _task = None
    _checked[task.python] = (bool(task.ok), task.message)
    if _is_setup(task):
        _setup_outcome = (task.ok, task.message)
        prefs = addon_preferences(bpy.context)
        if task.ok and prefs is not None:
            prefs.python_path = task.python
    _redraw_preferences()


def _reported(op: bpy.types.Operator, ok: bool | None, message: str) -> set[str]:
    """A finished task's outcome as the operator's report and result (headless)."""
    op.report({"INFO"} if ok else {"ERROR"}, message)
    return {"FINISHED"} if ok else {"CANCELLED"}


class O2RECON_OT_check_interpreter(bpy.types.Operator):
    """Check that the configured Python can import o2recon_core and torch (in the background)"""

    bl_idname = "o2recon.check_interpreter"
    bl_label = "Check Interpreter"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _task is None

    def execute(self, context: bpy.types.Context) -> set[str]:
        _run(EnvTask([probe_step(settings(context).python)]))
        if bpy.app.background:  # it has finished: say how
            return _reported(self, *_checked[settings(context).python])
        return {"FINISHED"}


class O2RECON_OT_setup_core(bpy.types.Operator):
    """Create a Python environment in the extension's user folder with the core and torch, and use it"""

    bl_idname = "o2recon.setup_core"
    bl_label = "Set Up the Core"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _task is None

    def execute(self, context: bpy.types.Context) -> set[str]:
        prefs, env_dir = addon_preferences(context), core_env_dir(create=True)
        if prefs is None or env_dir is None:
            self.report({"ERROR"}, "Set Up the Core needs the add-on enabled as an extension")
            return {"CANCELLED"}
        try:
            steps = setup_steps(env_dir, prefs.torch_build, prefs.torch_index.strip(), prefs.torch_version.strip())
        except O2ReconError as exc:  # an extension without the core's wheel
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _run(EnvTask(steps))
        if bpy.app.background:
            return _reported(self, *_setup_outcome)
        self.report({"INFO"}, f"Setting up the core in {env_dir}")
        return {"FINISHED"}


class O2RECON_OT_cancel_setup(bpy.types.Operator):
    """Stop setting up the core (running it again continues where it stopped)"""

    bl_idname = "o2recon.cancel_setup"
    bl_label = "Cancel Set-Up"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _task is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        if _task is not None:
            _task.cancel()
        return {"FINISHED"}


class O2ReconPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    python_path: bpy.props.StringProperty(
        name="Core Python", subtype="FILE_PATH",
        description="Python interpreter with o2recon_core's dependencies and torch; empty: Blender's own")
    work_dir: bpy.props.StringProperty(
        name="Work Folder", subtype="DIR_PATH",
        description="Where sketches and results are kept; empty: the extension's user folder")
    inpaint_model: bpy.props.StringProperty(
        name="In-painting Model", subtype="DIR_PATH",
        description="Local Stable Diffusion in-painting folder (optional; classical in-painting otherwise)")
    clip_model: bpy.props.StringProperty(
        name="CLIP Model", subtype="DIR_PATH", description="Local CLIP folder for the semantic loss (optional)")
    device: bpy.props.EnumProperty(
        name="Device", items=[("cpu", "CPU", "Run the core on the CPU"), ("cuda", "CUDA", "Run the core on a GPU")],
        default="cpu")
    torch_build: bpy.props.EnumProperty(
        name="Torch", default="cpu",
        items=[(b, b.upper(), f"Set up the core with the {b.upper()} build of torch") for b in TORCH_BUILDS])
    torch_index: bpy.props.StringProperty(
        name="Torch Index",
        description="Extra package index for torch (PyTorch's index of CPU-only or CUDA wheels); "
                    "empty: pip's own configuration")
    torch_version: bpy.props.StringProperty(
        name="Torch Version", description="Pin torch to this version (empty: the newest the core supports)")

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        self._draw_setup(layout.box())
        layout.prop(self, "python_path")
        row = layout.row()
        python = settings(context).python
        ok, message = _checked.get(python, (None, f"{python}: not checked yet"))
        row.label(text=message, icon="CHECKMARK" if ok else ("ERROR" if ok is False else "QUESTION"))
        row.operator(O2RECON_OT_check_interpreter.bl_idname, text="Check")
        layout.prop(self, "work_dir")
        layout.prop(self, "inpaint_model")
        layout.prop(self, "clip_model")
        layout.prop(self, "device")

    def _draw_setup(self, box: bpy.types.UILayout) -> None:
        env_dir = core_env_dir()
        box.label(text="Core environment" + (f": {env_dir}" if env_dir is not None else " (needs the extension)"))
        row = box.row()
        row.prop(self, "torch_build", expand=True)
        row.prop(self, "torch_version")
        box.prop(self, "torch_index")
        task = _task
        if task is not None and _is_setup(task):
            row = box.row()
            row.progress(factor=task.progress, type="BAR",
                         text=f"{task.index + 1}/{len(task.steps)} {task.label}: {task.line[-60:]}")
            row.operator(O2RECON_OT_cancel_setup.bl_idname, text="Cancel", icon="CANCEL")
            return
        exists = env_dir is not None and env_python(env_dir).exists()
        box.operator(O2RECON_OT_setup_core.bl_idname, text="Set Up Again" if exists else "Set Up the Core")
        ok, message = _setup_outcome
        if message:
            box.label(text=message, icon="CHECKMARK" if ok else "ERROR")


CLASSES = (O2RECON_OT_check_interpreter, O2RECON_OT_setup_core, O2RECON_OT_cancel_setup, O2ReconPreferences)


def unregister() -> None:
    """A set-up still running when the add-on goes away is stopped, and its timer with it."""
    if _task is not None:
        _task.cancel()
    if bpy.app.timers.is_registered(_poll):
        bpy.app.timers.unregister(_poll)

