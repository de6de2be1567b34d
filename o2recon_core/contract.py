"""The run contract: the names of a work folder's files and the events `run-scene` emits.

Two processes read one work folder: the core writes it, the Blender add-on (which never imports
torch) follows it from outside. This module is the one place that spells its names, so both
sides import it; it imports nothing but the standard library.

One object's work folder (`o2recon run`; `run-scene`'s `object-<id>/`):

    views.npz, views.json    the object's training views (`views.ObjectViews`)
    train/checkpoint.pt      the trainer's checkpoint (`--resume` continues from it)
    mesh.ply                 the completed mesh, world coordinates
    tsdf.ply, metrics.json   with ground truth: the TSDF baseline and the metrics
    task.json, result.json   under run-scene: what its process was asked, and how it ended
    .o2recon.lock            the one writer's lock (`workfolder`)

`run-scene`'s work folder holds objects.json, scene.json, scene.png and the `object-<id>/`
folders. With `--progress json`, run-scene says when each object's process starts (or resumes
from its checkpoint) and when it ends as `ObjectEvent` lines; the add-on reads those, not the
sentences they carry for people.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

# --- one object's work folder --------------------------------------------------------------------

VIEWS_NPZ = "views.npz"
VIEWS_JSON = "views.json"
TRAIN_DIR = "train"
CHECKPOINT = "checkpoint.pt"
MESH_PLY = "mesh.ply"
MESH_GLB = "mesh.glb"  # beside mesh.ply with --glb
TSDF_PLY = "tsdf.ply"
METRICS_JSON = "metrics.json"
TASK_JSON = "task.json"
RESULT_JSON = "result.json"
LOCK_FILE = ".o2recon.lock"

# --- run-scene's work folder ----------------------------------------------------------------------

OBJECTS_JSON = "objects.json"
SCENE_JSON = "scene.json"
SCENE_PNG = "scene.png"
OBJECT_DIR_PREFIX = "object-"

#: result.json's `status`: how an object's process ended.
OK, INTERRUPTED, FAILED = "ok", "interrupted", "failed"
STATUSES = (OK, INTERRUPTED, FAILED)


def checkpoint_path(work: str | Path) -> Path:
    """The trainer's checkpoint inside a work folder."""
    return Path(work) / TRAIN_DIR / CHECKPOINT


def object_work(work: str | Path, object_id: int) -> Path:
    """An object's work folder inside run-scene's."""
    return Path(work) / f"{OBJECT_DIR_PREFIX}{int(object_id)}"


# --- run-scene's events ---------------------------------------------------------------------------

#: The `event` key of an `ObjectEvent` line, beside `progress`, `log`, `result` and `error` (`progress.Reporter`).
OBJECT_EVENT = "object"
#: `ObjectEvent.phase`: its process started afresh, continued a checkpoint, or ended.
STARTED, RESUMED, FINISHED = "started", "resumed", "finished"
PHASES = (STARTED, RESUMED, FINISHED)


@dataclass(frozen=True)
class ObjectEvent:
    """One object's process started, resumed or finished (with its result's `status`)."""

    phase: str
    object_id: int
    label: str
    occlusion: float | None = None  # hidden fraction from amodal ground truth; None without it
    status: str | None = None  # FINISHED only: one of STATUSES

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"object event phase {self.phase!r}: expected one of {', '.join(PHASES)}")
        if (self.phase == FINISHED) != (self.status is not None) or (self.status is not None
                                                                     and self.status not in STATUSES):
            raise ValueError(f"object event {self.phase} with status {self.status!r}: a finished object has "
                             f"one of {', '.join(STATUSES)}, a started one none")

    def to_json(self) -> dict[str, Any]:
        return {"event": OBJECT_EVENT, "phase": self.phase, "object_id": self.object_id, "label": self.label,
                "occlusion": self.occlusion, "status": self.status}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "ObjectEvent":
        """From an event line's fields (with or without its `event` key); ValueError when malformed."""
        try:
            occlusion, status = data.get("occlusion"), data.get("status")
            return cls(str(data["phase"]), int(data["object_id"]), str(data["label"]),
                       None if occlusion is None else float(occlusion), None if status is None else str(status))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not an object event: {dict(data)!r}") from exc
