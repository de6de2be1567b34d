"""Complete All's files: the sketches staged for `o2recon run-scene`, and its per-object results.

`run-scene --sketch DIR` wants one folder per object (`DIR/<id>/<frame>.png`) while the panel keeps
each object's sketches in `<object>/sketches/`; `stage_sketches` copies them into that layout.
`run-scene` writes `WORK/object-<id>/result.json` as each object ends (ok, interrupted or
failed); `object_results` reads them, so the panel can place a finished object at once and a
cancel keeps it. Re-running the same `run-scene` skips the objects already ok. No bpy here.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

from .staging import promote

SKETCHES = "sketches"
#: `o2recon_core.run.scene.object_work` and `RESULT_JSON` (not importable here: the core's
#: scene module pulls in torch).
OBJECT_WORK = "object-{}"
RESULT_JSON = "result.json"
#: run-scene's log line when an object's process starts ("object 7 (chair, 40% hidden): starting").
_STARTED = re.compile(r"^object (\d+) \(.*\): (starting|resuming)")


def stage_sketches(sources: dict[int, Path], staging: Path) -> Path:
    """Copy each object's sketch PNGs into `staging/sketches/<id>/`, replacing what was staged
    before with renames only (`staging.promote`); returns the sketch root for `--sketch`."""
    root = staging / SKETCHES
    fresh = staging / f".{SKETCHES}-{time.time_ns()}"
    for object_id, folder in sources.items():
        target = fresh / str(int(object_id))
        target.mkdir(parents=True)
        for png in sorted(folder.glob("*.png")):
            shutil.copy2(png, target / png.name)
    fresh.mkdir(parents=True, exist_ok=True)
    promote(fresh, root)
    return root


def object_results(work: Path, object_ids: list[int]) -> dict[int, dict]:
    """The result files run-scene has written so far, by object id (objects without one left out)."""
    out: dict[int, dict] = {}
    for oid in object_ids:
        path = work / OBJECT_WORK.format(int(oid)) / RESULT_JSON
        try:
            out[int(oid)] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
    return out


def object_dir(work: Path, object_id: int) -> Path:
    """An object's folder in run-scene's work folder (mesh.ply, views.json: what placing reads)."""
    return work / OBJECT_WORK.format(int(object_id))


def started_object(message: str) -> int | None:
    """The object a run-scene log line says just started, or None."""
    match = _STARTED.match(message)
    return int(match.group(1)) if match else None
