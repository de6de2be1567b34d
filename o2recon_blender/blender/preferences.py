"""Add-on preferences: the core's interpreter, the work folder, model folders, device.

`settings(context)` turns them into a plain `Settings`, with defaults when the add-on runs
without being enabled as an extension (run.py imports the package directly).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..io.jobs import check_interpreter

#: The add-on's module name: `bl_ext.<repo>.o2recon` as an extension (two packages above this one),
#: `o2recon_blender` when a script imports the checkout's package directly.
ADDON_ID = __package__.rsplit(".", 2)[0]

_checked: dict[str, tuple[bool, str]] = {}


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


def interpreter_status(python: str, refresh: bool = False) -> tuple[bool, str]:
    """Cached `check_interpreter`: the check starts a Python that imports torch (seconds)."""
    if refresh or python not in _checked:
        _checked[python] = check_interpreter(python)
    return _checked[python]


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


class O2RECON_OT_check_interpreter(bpy.types.Operator):
    """Check that the configured Python can import o2recon_core and torch"""

    bl_idname = "o2recon.check_interpreter"
    bl_label = "Check Interpreter"

    def execute(self, context: bpy.types.Context) -> set[str]:
        ok, message = interpreter_status(settings(context).python, refresh=True)
        self.report({"INFO"} if ok else {"ERROR"}, message)
        return {"FINISHED"} if ok else {"CANCELLED"}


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

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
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


CLASSES = (O2RECON_OT_check_interpreter, O2ReconPreferences)
