"""Make `o2recon_core` importable in Blender's process when the extension ships it.

Also says plainly what to install when Blender's Python lacks the scan readers' dependencies
(Blender bundles numpy but not OpenCV or Pillow), instead of a traceback from deep inside.

The built extension carries `o2recon_core/` beside `o2recon_blender/`, but the core uses absolute
imports (`import o2recon_core...`), so its parent folder must be on `sys.path`. A checkout or an
installed core that is already importable is left alone. Only the numpy-only parts (scan
readers, objects, camera) are imported in Blender; torch work always runs in a subprocess.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

#: The folder that holds `o2recon_core` in the extension or the checkout.
CORE_ROOT = Path(__file__).resolve().parents[2]


#: Modules the numpy-only parts of the core need, and the pip package providing each.
NEEDED = {"numpy": "numpy", "cv2": "opencv-python-headless", "PIL": "pillow"}


def ensure_core_importable() -> None:
    if importlib.util.find_spec("o2recon_core") is None and (CORE_ROOT / "o2recon_core").is_dir():
        sys.path.append(str(CORE_ROOT))
    missing = [pkg for mod, pkg in NEEDED.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise ImportError(f"O2-Recon needs {', '.join(missing)} in Blender's Python; install with: "
                          f"\"{sys.executable}\" -m pip install {' '.join(missing)}")


ensure_core_importable()
