"""Scan readers: a ScanNet export folder or a raw `.sens` file, both opened as a `Scene`.

Only numpy, OpenCV and Pillow are imported here, so Blender's Python can read scans too.
"""

from __future__ import annotations

from pathlib import Path

from o2recon_core.errors import ScanError
from o2recon_core.scan.export import open_export
from o2recon_core.scan.scene import RGBDFrame, Scene

__all__ = ["open_scene", "Scene", "RGBDFrame"]


def open_scene(path: str | Path) -> Scene:
    """Open a ScanNet export folder (color/, depth/, pose/, intrinsic/, instance-filt/, ...)."""
    path = Path(path)
    if not path.exists():
        raise ScanError(path, "does not exist")
    return open_export(path)
