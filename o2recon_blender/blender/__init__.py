"""The add-on's Blender side: operators, panels, properties and preferences, registered in order."""

from __future__ import annotations

import bpy

from ..io import core_path  # noqa: F401  (before anything imports o2recon_core)
from . import complete, complete_all, import_scan, paint, place, preferences, properties, room, ui

_MODULES = (preferences, properties, import_scan, paint, complete, complete_all, place, room, ui)


def register() -> None:
    for module in _MODULES:
        for cls in getattr(module, "CLASSES", ()):
            bpy.utils.register_class(cls)
        if hasattr(module, "register"):
            module.register()


def unregister() -> None:
    for module in reversed(_MODULES):
        if hasattr(module, "unregister"):
            module.unregister()
        for cls in reversed(getattr(module, "CLASSES", ())):
            bpy.utils.unregister_class(cls)
