"""`build_room`: the whole scan as meshes, every object its own, for rearranging a room.

    ROOM/room.json                   what is there (docs/room.md; the contract of issue 24)
    ROOM/background.ply (+ .glb)     floor, walls and every pixel with no instance
    ROOM/objects/<id>-<label>.ply    one mesh per instance (+ .glb)

Steps, each timed in the summary:
1. *frames*: up to `max_frames` frames, read once (`room/frames.py`), and the scan's up and floor
   (`scan/up.py`);
2. *background*: the depth where the instance image is 0 (a pixel off every instance, so object
   edges do not leak into it) fused into one TSDF (`fusion/tsdf.py`) at `background_voxel_m`;
3. *planes*: the floor and the walls, their holes behind the objects filled (`room/fill.py`);
4. *objects*: each instance's mesh: the completed one where a `run` / `run-scene` work folder
   has it (`WORK/mesh.ply`), else its visible-only TSDF fusion (`fuse_object`, the
   `baseline-tsdf` baseline) over the frames that show it, at `object_voxel_m`.

Meshes are PLY in world coordinates with vertex colours and the vertex properties `observed`
and `confidence`: 1 everywhere on fused meshes; a completed mesh keeps its own (or has none,
when it was extracted before they existed). The room is built in a folder beside ROOM and moved
onto it when complete (`fileio.replace_folder`): a failed or cancelled build leaves the old room.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from o2recon_core.camera import backproject_depth
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.fileio import replace_folder, write_json
from o2recon_core.fusion.tsdf import MAX_VOXELS, fuse_object
from o2recon_core.mesh import keep_largest_components
from o2recon_core.mesh_attributes import load_mesh
from o2recon_core.mesh_products import export_mesh_products
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.room.fill import WALL_POINTS, fill_plane, find_planes, sample_points
from o2recon_core.room.frames import RoomFrames, read_room_frames
from o2recon_core.contract import MESH_PLY, SCENE_JSON, VIEWS_JSON
from o2recon_core.views import ObjectViews

ROOM_JSON = "room.json"
BACKGROUND = "background"
OBJECTS_DIR = "objects"
VERSION = 1
#: A depth this share of a pixel's own off it is another surface (`ObjectSelection.edge_jump`'s).
BLEED_JUMP = 0.04
#: Fused pieces under this share of the largest piece's faces are specks of sensor noise.
MIN_PIECE = 0.005


@dataclass
class RoomSettings:
    """How the room is built; the defaults build the full-size seed-0 scene in about a minute."""

    max_frames: int = 100  # frames read, spread over the scan
    background_voxel_m: float = 0.02
    object_voxel_m: float = 0.01  # the TSDF baseline's
    object_frames: int = 80  # frames an object is fused from at most (those showing most of it)
    min_object_pixels: int = 50  # on the depth grid: fewer in a frame and it does not count
    cell_m: float = 0.02  # the floor and wall fill's grid
    edge_margin_px: int = 1  # pixels around an instance that stay out of the background
    faces: int | None = None  # decimate every mesh to at most this many faces
    glb: bool = False  # a .glb next to each .ply

    def validate(self) -> None:
        problems = [name for name, bad in (
            ("max_frames >= 1", self.max_frames < 1),
            ("background_voxel_m > 0", not self.background_voxel_m > 0),
            ("object_voxel_m > 0", not self.object_voxel_m > 0),
            ("object_frames >= 1", self.object_frames < 1),
            ("cell_m > 0", not self.cell_m > 0),
            ("edge_margin_px >= 0", self.edge_margin_px < 0),
            ("faces >= 4 (or none)", self.faces is not None and self.faces < 4),
        ) if bad]
        if problems:
            raise ConfigError(f"room settings must satisfy: {', '.join(problems)}")


@dataclass
class CompletedMesh:
    """An instance's completed mesh and the work folder it came from."""

    object_id: int
    mesh: Path
    work: Path


@dataclass
class _Record:
    """What the build measured: seconds per step and per object, and what each plane's fill did."""

    steps: dict[str, float] = field(default_factory=dict)
    objects: dict[str, float] = field(default_factory=dict)
    planes: list[dict[str, Any]] = field(default_factory=list)


def completed_from_work(work: str | Path) -> CompletedMesh:
    """The completed mesh of an `o2recon run` work folder (its views.json names the object)."""
    work = Path(work)
    meta_path, mesh = work / VIEWS_JSON, work / MESH_PLY
    try:
        object_id = int(json.loads(meta_path.read_text())["object_id"])
    except FileNotFoundError:
        raise O2ReconError(f"{meta_path}: missing; {work} is no `o2recon run` work folder") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise O2ReconError(f"{meta_path}: unreadable or without an object_id ({exc})") from exc
    if not mesh.is_file():
        raise O2ReconError(f"{mesh}: missing; object {object_id} has no completed mesh yet (run `o2recon run` "
                           f"or `o2recon extract` on {work})")
    return CompletedMesh(object_id, mesh, work)


def completed_from_scene_work(work: str | Path) -> list[CompletedMesh]:
    """Every completed object of a `run-scene` work folder (scene.json, status ok)."""
    work = Path(work)
    path = work / SCENE_JSON
    try:
        lines = json.loads(path.read_text())["objects"]
        done = [(int(o["id"]), work / o["mesh"]) for o in lines if o.get("status") == "ok"]
    except FileNotFoundError:
        raise O2ReconError(f"{path}: missing; {work} is no `o2recon run-scene` work folder") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise O2ReconError(f"{path}: unreadable or malformed ({type(exc).__name__}: {exc})") from exc
    for object_id, mesh in done:
        if not mesh.is_file():
            raise O2ReconError(f"{mesh}: missing, though {path} says object {object_id} was completed")
    return [CompletedMesh(object_id, mesh, mesh.parent) for object_id, mesh in done]


def mesh_name(object_id: int, label: str) -> str:
    """`<id>-<label>`, the label's characters outside letters, digits, '_' and '-' as '_'."""
    return f"{int(object_id)}-{re.sub(r'[^A-Za-z0-9_-]+', '_', label.strip()) or 'object'}"


def build_room(scene_path: str | Path, out: str | Path, completed: list[CompletedMesh] | None = None,
               settings: RoomSettings | None = None, reporter: Reporter = QUIET) -> dict[str, Any]:
    """Build ROOM (`out`) from the scan; returns room.json's content plus the step timings."""
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.up import estimate_up

    settings = settings or RoomSettings()
    settings.validate()
    out = Path(out)
    start, record = time.monotonic(), _Record()
    scene = open_scene(scene_path)
    by_id = _completed_by_id(completed or [])
    t = time.monotonic()
    frames = read_room_frames(scene, settings.max_frames, reporter)
    gravity = estimate_up(scene)
    ids = frames.instance_ids()
    unknown = sorted(set(by_id) - set(ids))
    if unknown:
        raise ConfigError(f"{by_id[unknown[0]].work}: object {unknown[0]} does not appear in the frames of "
                          f"{scene.path} (instances: {', '.join(map(str, ids)) or 'none'})")
    record.steps["frames_s"] = time.monotonic() - t

    staging = out.with_name(f".{out.name}.new")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / OBJECTS_DIR).mkdir(parents=True)
    try:
        entries = [_build_background(frames, scene, gravity, settings, staging, record, reporter)]
        for n, object_id in enumerate(ids, start=1):
            t = time.monotonic()
            label = frames.label(scene, object_id)
            entry = _build_object(frames, scene, object_id, label, by_id.get(object_id), settings, staging)
            if entry is not None:
                entries.append(entry)
            record.objects[mesh_name(object_id, label)] = time.monotonic() - t
            reporter.progress("room objects", n, len(ids), message=mesh_name(object_id, label))
        floor = None if gravity.floor is None else {"normal": [float(c) for c in gravity.up],
                                                    "offset": -float(gravity.floor)}
        room = {"version": VERSION, "scene": str(Path(scene_path).resolve()),
                "up": [float(c) for c in gravity.up], "floor": floor, "meshes": entries}
        summary = {**room, "frames": len(frames), "planes": record.planes,
                   "timings": {**{k: round(v, 2) for k, v in record.steps.items()},
                               "objects": {k: round(v, 2) for k, v in record.objects.items()},
                               "total_s": round(time.monotonic() - start, 2)}}
        write_json(staging / ROOM_JSON, {**room, "build": {k: summary[k] for k in ("frames", "planes", "timings")}})
        replace_folder(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    reporter.log(f"wrote {out / ROOM_JSON}: the background and {len(entries) - 1} object(s) in "
                 f"{summary['timings']['total_s']:.0f} s")
    return summary


def _completed_by_id(completed: list[CompletedMesh]) -> dict[int, CompletedMesh]:
    by_id: dict[int, CompletedMesh] = {}
    for c in completed:
        if c.object_id in by_id and by_id[c.object_id].mesh.resolve() != c.mesh.resolve():
            raise ConfigError(f"{c.work}: object {c.object_id} is completed in {by_id[c.object_id].work} too; "
                              "give one completed mesh per object")
        by_id[c.object_id] = c
    return by_id


def _views(frames: RoomFrames, scene: Any, object_id: int, label: str, pick: np.ndarray,
           masks: np.ndarray) -> ObjectViews:
    """The frames `pick` with `masks` as `fuse_object`'s input (no normalisation: fusion needs none)."""
    return ObjectViews(object_id=object_id, label=label, scene_path=str(scene.path),
                       frame_ids=[frames.frame_ids[i] for i in pick], intrinsics=frames.intrinsics,
                       poses=frames.poses[pick], colors=frames.colors[pick], depths=frames.depths[pick],
                       visible_masks=masks, updated_masks=masks, center=np.zeros(3), scale=1.0)


def _build_background(frames: RoomFrames, scene: Any, gravity: Any, settings: RoomSettings, staging: Path,
                      record: _Record, reporter: Reporter) -> dict[str, Any]:
    t = time.monotonic()
    reporter.log(f"fusing the background of {len(frames)} frames")
    size = 2 * settings.edge_margin_px + 1
    kernel = np.ones((size, size), np.uint8)
    masks = np.stack([cv2.dilate((inst > 0).astype(np.uint8), kernel) == 0 for inst in frames.instances])
    views = _views(frames, scene, 0, BACKGROUND, np.arange(len(frames)), masks)
    fused = fuse_object(views, voxel_size=_background_voxel(frames, masks, settings.background_voxel_m, scene.path))
    record.steps["background_fusion_s"] = time.monotonic() - t
    reporter.progress("room background", 1, 2, message="fused")

    t = time.monotonic()
    points = sample_points(frames, masks, WALL_POINTS)
    objects = sample_points(frames, frames.instances > 0, WALL_POINTS)
    planes = find_planes(points, objects, gravity.up, gravity.floor, frames.poses[:, :3, 3])
    fills = [fill_plane(frames, masks, np.asarray(fused.vertices), plane, settings.cell_m) for plane in planes]
    parts = [fused] + [f.mesh for f in fills if f.mesh is not None]
    background = trimesh.util.concatenate(parts) if len(parts) > 1 else fused
    record.steps["planes_s"] = time.monotonic() - t
    record.planes = [f.to_json() for f in fills]
    reporter.progress("room background", 2, 2, message=f"{len(planes)} planes filled")
    return _export_entry(background, BACKGROUND, BACKGROUND, staging, settings, {"kind": BACKGROUND})


def _background_voxel(frames: RoomFrames, masks: np.ndarray, voxel: float, where: Path) -> float:
    """`voxel`, or the smallest larger one whose grid over the background's box (as `fuse_views`
    will make it, with a margin) stays under `fusion.tsdf.MAX_VOXELS`: a large hall at 2 cm would not."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for depth, pose, mask in zip(frames.depths, frames.poses, masks):
        pts = backproject_depth(depth, frames.intrinsics, pose, mask)[0]
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
    if not np.all(np.isfinite(lo)):
        raise O2ReconError(f"{where}: no background depth in the frames read (every valid pixel belongs to an instance)")
    extent = hi - lo + 0.2
    return max(voxel, float(np.cbrt(np.prod(extent) / (0.8 * MAX_VOXELS))))


def _build_object(frames: RoomFrames, scene: Any, object_id: int, label: str, completed: CompletedMesh | None,
                  settings: RoomSettings, staging: Path) -> dict[str, Any] | None:
    """The instance's entry: its completed mesh, else its fusion; None when too little shows it."""
    name = mesh_name(object_id, label)
    extra = {"kind": "object", "id": int(object_id), "label": label}
    if completed is not None:
        mesh = load_mesh(completed.mesh)
        return _export_entry(mesh, name, f"{OBJECTS_DIR}/{name}", staging, settings, {**extra, "source": "completed"})
    masks = np.stack([_without_bleeding(inst == object_id, depth, settings.edge_margin_px + 1)
                      for inst, depth in zip(frames.instances, frames.depths)])
    pixels = masks.reshape(len(masks), -1).sum(axis=1)
    showing = np.flatnonzero(pixels >= settings.min_object_pixels)
    if len(showing) == 0:
        return None
    pick = np.sort(showing[np.argsort(-pixels[showing], kind="stable")[:settings.object_frames]])
    try:
        mesh = fuse_object(_views(frames, scene, object_id, label, pick, masks[pick]), settings.object_voxel_m)
    except O2ReconError:  # too little depth to fuse a surface: no mesh, the room goes on
        return None
    mesh = keep_largest_components(mesh, MIN_PIECE)
    return _export_entry(mesh, name, f"{OBJECTS_DIR}/{name}", staging, settings, {**extra, "source": "tsdf"})


def _without_bleeding(mask: np.ndarray, depth: np.ndarray, radius: int, jump: float = BLEED_JUMP) -> np.ndarray:
    """`mask` without its pixels that carry another surface's depth: a pixel whose depth a pixel
    outside the mask within `radius` shares (within `jump` of it) while a pixel of the mask there
    lies off it by more. At an occluding edge a mask is a pixel or two off the depth edge, so its
    rim carries the occluder's depth (or the wall's behind): fused, a strip of sofa top joins the
    cabinet behind it. A thin part (a chair's leg) has the floor far behind it, not at its depth,
    and stays."""
    if not mask.any():
        return mask
    v, u = np.nonzero(mask)
    h, w = mask.shape
    y0, y1 = max(0, v.min() - radius), min(h, v.max() + radius + 1)
    x0, x1 = max(0, u.min() - radius), min(w, u.max() + radius + 1)
    m, d = mask[y0:y1, x0:x1], depth[y0:y1, x0:x1].astype(np.float32)
    pad = lambda a, fill: np.pad(a, radius, constant_values=fill)  # noqa: E731
    mp, dp = pad(m, False), pad(d, 0.0)
    continues_outside = np.zeros(m.shape, bool)
    off_inside = np.zeros(m.shape, bool)
    tol = jump * d
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            om, od = mp[dy:dy + m.shape[0], dx:dx + m.shape[1]], dp[dy:dy + m.shape[0], dx:dx + m.shape[1]]
            near = (od > 0) & (np.abs(od - d) < tol)
            continues_outside |= ~om & near
            off_inside |= om & (od > 0) & ~near
    out = mask.copy()
    out[y0:y1, x0:x1] &= ~(continues_outside & off_inside & (d > 0))
    return out


def _export_entry(mesh: trimesh.Trimesh, name: str, stem: str, staging: Path, settings: RoomSettings,
                  extra: dict[str, Any]) -> dict[str, Any]:
    """Write the mesh's products (`mesh_products.export_mesh_products`: decimated to
    `settings.faces`, a textured GLB with `settings.glb`; a fused mesh is all observed) and
    return its line in room.json. Small pieces were dropped already, by the room's own rule."""
    products = export_mesh_products(mesh, staging / f"{stem}.ply", settings.faces, settings.glb, drop_floaters=False)
    lo, hi = np.asarray(products.bbox_min), np.asarray(products.bbox_max)
    entry: dict[str, Any] = {"name": name, **extra, "ply": f"{stem}.ply",
                             "glb": None if products.glb is None else f"{stem}.glb", "faces": products.faces,
                             "bbox_min": lo.tolist(), "bbox_max": hi.tolist(), "center": ((lo + hi) / 2).tolist()}
    if extra.get("kind") == "object":
        entry["observed_share"] = round(products.observed_share, 4)
        entry["completed_share"] = round(products.completed_share, 4)
    return entry
