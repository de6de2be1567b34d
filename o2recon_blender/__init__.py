"""O2-Recon for Blender: import a scan, sketch hidden parts, complete objects, place them.

Two sub-packages, as in glTF-Blender-IO: `io` needs no bpy (the job runner, the PLY reader, the
survey of a scan, run folders) and is tested without Blender; `blender` holds everything that
touches bpy. Importing this package imports neither: `register` loads the Blender side.
"""

from __future__ import annotations


def register() -> None:
    from . import blender

    blender.register()


def unregister() -> None:
    from . import blender

    blender.unregister()
