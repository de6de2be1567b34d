"""Scan readers: a ScanNet export folder or a raw `.sens` file, both opened as a `Scene`.

Only numpy, OpenCV and Pillow are imported here, so Blender's Python can read scans too.
"""

from __future__ import annotations

from pathlib import Path

from o2recon_core.errors import ScanError
from o2recon_core.scan.export import open_export
from o2recon_core.scan.scene import RGBDFrame, Scene
from o2recon_core.scan.sens import open_sens, write_sens

__all__ = ["open_scene", "open_export", "open_sens", "write_sens", "Scene", "RGBDFrame"]


def open_scene(path: str | Path) -> Scene:
    """Open a scan: a `.sens` file, a folder in ScanNet's export layout (color/, depth/, pose/,
    intrinsic/, instance-filt/, ...), or a raw ScanNet scan folder holding one `.sens`."""
    path = Path(path)
    if not path.exists():
        raise ScanError(path, "does not exist")
    if path.is_file():
        if path.suffix.lower() != ".sens":
            raise ScanError(path, "is a file but not a .sens; give a .sens file or a ScanNet export folder")
        return open_sens(path)
    sens_files = sorted(path.glob("*.sens"))
    if not (path / "color").is_dir() and len(sens_files) == 1:
        return open_sens(sens_files[0])
    return open_export(path)
