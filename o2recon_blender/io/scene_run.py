"""Complete All's files: the sketches staged for `o2recon run-scene`, and its per-object results.

`run-scene --sketch DIR` wants one folder per object (`DIR/<id>/<frame>.png`) while the panel keeps
each object's sketches in `<object>/sketches/`; `stage_sketches` copies them into that layout.
`run-scene` says when each object starts and ends (`object_event` reads its `ObjectEvent` lines) and
writes `WORK/object-<id>/result.json` as each object ends (ok, interrupted or failed);
`object_results` reads them, so the panel can place a finished object at once and a cancel keeps
it. Re-running the same `run-scene` skips the objects already ok. The names and events are the
core's run contract (`o2recon_core.contract`, torch-free). No bpy here.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from . import core_path  # noqa: F401  (before anything imports o2recon_core)
from .jobs import JobEvent
from .staging import promote

from o2recon_core.contract import OBJECT_EVENT, RESULT_JSON, ObjectEvent, object_work

SKETCHES = "sketches"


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
        path = object_work(work, oid) / RESULT_JSON
        try:
            out[int(oid)] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
    return out


def object_event(event: JobEvent) -> ObjectEvent | None:
    """The object a run-scene event says started, resumed or finished; None for any other event
    (and for a malformed one, which the panel then only shows as text)."""
    if event.kind != OBJECT_EVENT:
        return None
    try:
        return ObjectEvent.from_json(event.data)
    except ValueError:
        return None
