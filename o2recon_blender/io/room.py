"""The room folder `o2recon room` writes, read and checked without bpy or torch.

    ROOM/room.json, ROOM/background.ply, ROOM/objects/<id>-<label>.ply (each maybe with a .glb)

`room.json` lists the background and one mesh per instance (the completed mesh where there is
one, its TSDF fusion where not), in the scan's world coordinates, with each mesh's bounding-box
centre, where Blender puts its origin. The Blender side imports it (`blender/room.py`); a
broken file is one `RoomError` naming it and what is wrong, before anything enters the scene.
`room_argv` is the core's command that builds a room from finished runs (run.py `--room`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

ROOM_JSON = "room.json"
VERSION = 1
KINDS = ("background", "object")
SOURCES = ("completed", "tsdf")


class RoomError(ValueError):
    """room.json is missing, unreadable or not what `o2recon room` writes; the message names it."""


@dataclass(frozen=True)
class RoomMesh:
    name: str
    kind: str  # background | object
    ply: Path  # absolute
    center: tuple[float, float, float]
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    faces: int
    object_id: int | None = None  # objects only
    label: str = ""
    source: str = ""  # objects: completed | tsdf
    observed_share: float | None = None
    completed_share: float | None = None


@dataclass(frozen=True)
class Room:
    folder: Path
    scene: str  # the scan's path, as the core was given it
    up: tuple[float, float, float]
    floor_normal: tuple[float, float, float]
    floor_offset: float  # the floor is normal . x + offset = 0
    meshes: tuple[RoomMesh, ...]

    @property
    def background(self) -> RoomMesh:
        return next(m for m in self.meshes if m.kind == "background")

    @property
    def objects(self) -> list[RoomMesh]:
        return [m for m in self.meshes if m.kind == "object"]

    def floor_height(self) -> float:
        """The floor's height along `up` (what `import_scan.upright_matrix` puts at z = 0)."""
        along = sum(n * u for n, u in zip(self.floor_normal, self.up))
        if abs(along) < 1e-6:
            raise RoomError(f"{self.folder / ROOM_JSON}: the floor's normal is perpendicular to up")
        return -self.floor_offset / along


def _vector(value: object, where: str) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value)):
        raise RoomError(f"{where}: expected three numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _mesh(entry: object, index: int, folder: Path, path: Path) -> RoomMesh:
    where = f"{path}: meshes[{index}]"
    if not isinstance(entry, dict):
        raise RoomError(f"{where}: expected an object, got {type(entry).__name__}")
    missing = [k for k in ("name", "kind", "ply", "faces", "bbox_min", "bbox_max", "center") if k not in entry]
    if missing:
        raise RoomError(f"{where}: missing {', '.join(missing)}")
    name, kind = str(entry["name"]), entry["kind"]
    where = f"{path}: mesh {name!r}"
    if kind not in KINDS:
        raise RoomError(f"{where}: kind {kind!r} is not one of {', '.join(KINDS)}")
    ply = folder / str(entry["ply"])
    if not ply.is_file():
        raise RoomError(f"{where}: its mesh {ply} does not exist")
    extra: dict = {}
    if kind == "object":
        if not isinstance(entry.get("id"), int) or entry.get("source") not in SOURCES:
            raise RoomError(f"{where}: an object needs an integer id and a source ({' or '.join(SOURCES)})")
        extra = {"object_id": entry["id"], "label": str(entry.get("label", "")), "source": entry["source"],
                 "observed_share": entry.get("observed_share"), "completed_share": entry.get("completed_share")}
    return RoomMesh(name=name, kind=kind, ply=ply, faces=int(entry["faces"]),
                    center=_vector(entry["center"], f"{where}: center"),
                    bbox_min=_vector(entry["bbox_min"], f"{where}: bbox_min"),
                    bbox_max=_vector(entry["bbox_max"], f"{where}: bbox_max"), **extra)


def read_room(folder: str | Path) -> Room:
    """The room in `folder` (or the folder of a room.json path), checked: every mesh file there,
    one background, no instance twice."""
    folder = Path(folder)
    if folder.name == ROOM_JSON:
        folder = folder.parent
    path = folder / ROOM_JSON
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RoomError(f"{path}: no room here (`o2recon room SCAN --out {folder}` writes one)") from None
    except (OSError, ValueError) as exc:
        raise RoomError(f"{path}: unreadable ({exc})") from exc
    if not isinstance(data, dict):
        raise RoomError(f"{path}: expected a JSON object")
    if data.get("version") != VERSION:
        raise RoomError(f"{path}: version {data.get('version')!r}, this add-on reads version {VERSION}")
    floor = data.get("floor")
    if not isinstance(floor, dict) or not isinstance(floor.get("offset"), (int, float)):
        raise RoomError(f"{path}: floor: expected {{\"normal\": [x, y, z], \"offset\": d}}")
    if not isinstance(data.get("meshes"), list):
        raise RoomError(f"{path}: meshes: expected a list")
    meshes = tuple(_mesh(entry, i, folder, path) for i, entry in enumerate(data["meshes"]))
    if sum(m.kind == "background" for m in meshes) != 1:
        raise RoomError(f"{path}: expected exactly one background mesh")
    ids = [m.object_id for m in meshes if m.kind == "object"]
    if len(set(ids)) != len(ids):
        raise RoomError(f"{path}: instance {next(i for i in ids if ids.count(i) > 1)} is listed twice")
    return Room(folder=folder, scene=str(data.get("scene", "")), up=_vector(data.get("up"), f"{path}: up"),
                floor_normal=_vector(floor.get("normal"), f"{path}: floor normal"),
                floor_offset=float(floor["offset"]), meshes=meshes)


def room_argv(python: str, scene: str | Path, out: Path, run_scene: Path | None = None,
              completed: Sequence[Path] = (), faces: int = 0, glb: bool = False) -> list[str]:
    """`o2recon room`: the room of `scene` in `out`, completed objects taken from a run-scene work
    folder and/or `run` result folders, every other instance its TSDF fusion; progress as JSON lines."""
    argv = [python, "-m", "o2recon_core", "--progress", "json", "room", str(scene), "--out", str(out)]
    if run_scene is not None:
        argv += ["--run-scene", str(run_scene)]
    for folder in completed:
        argv += ["--completed", str(folder)]
    if faces > 0:
        argv += ["--faces", str(faces)]
    return argv + (["--glb"] if glb else [])
