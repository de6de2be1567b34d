"""Import a room (the folder `o2recon room` writes): the background and one movable mesh per instance.

The scan as meshes instead of points: the background (floor, walls, whatever has no instance,
with the floor and walls filled where objects stood) and one object per instance in the
collection "Room", each with its origin at its bounding-box centre (`center` in room.json) so
it moves and turns about its middle while it starts where the scan saw it. The meshes are in
the scan's coordinates and hang from the scan's frame (`import_scan.scan_frame`), or, imported
without the scan, from a frame of their own turned upright by room.json's `up` and floor. An
instance has one object (`place.instance_object`): an object already completed keeps its mesh
where the room only has the TSDF fusion, and a later Complete puts its result into the room's
object. The scan's points are hidden (not removed: showing them again is one click).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from o2recon_core.errors import O2ReconError

from .import_scan import import_scan, set_upright
from .place import (ORIGIN_PROP, ROOM_COLLECTION, SOURCE_PROP, frame_of, instance_object, mesh_from_ply,
                    objects_collection, set_instance_mesh)
from .preferences import settings
from ..io.ply import PlyMesh, read_ply
from ..io.room import ROOM_JSON, Room, RoomError, RoomMesh, read_room

BACKGROUND = "background"


def _room_frame(scene: bpy.types.Scene, room: Room, coll: bpy.types.Collection) -> bpy.types.Object:
    """The scan's frame, or (no scan imported) a new empty turning the room's up into +Z."""
    frame = frame_of(scene)
    if frame is None:
        frame = bpy.data.objects.new(f"{Path(room.scene).name or 'room'} room frame", None)
        frame.empty_display_type = "ARROWS"
        coll.objects.link(frame)
        set_upright(frame, {"up": list(room.up), "floor": room.floor_height()})
        scene.o2recon.room_frame = frame
    return frame


def _only_in(obj: bpy.types.Object, coll: bpy.types.Collection) -> None:
    for other in list(obj.users_collection):
        if other != coll:
            other.objects.unlink(obj)
    if obj.name not in coll.objects:
        coll.objects.link(obj)


def _background(scene: bpy.types.Scene, entry: RoomMesh, ply: PlyMesh, coll: bpy.types.Collection,
                frame: bpy.types.Object) -> bpy.types.Object:
    """The room's background object, replacing the one an earlier import made."""
    for old in [o for o in coll.objects if o.get(SOURCE_PROP) == BACKGROUND]:
        mesh = old.data
        bpy.data.objects.remove(old)
        if mesh.users == 0:
            bpy.data.meshes.remove(mesh)
    origin = np.asarray(entry.center, np.float64)
    obj = bpy.data.objects.new(entry.name, mesh_from_ply(entry.name, ply, origin))
    obj.parent = frame
    obj.location = origin.tolist()
    obj[SOURCE_PROP], obj[ORIGIN_PROP] = BACKGROUND, origin.tolist()
    coll.objects.link(obj)
    return obj


def _instance(scene: bpy.types.Scene, entry: RoomMesh, ply: PlyMesh, coll: bpy.types.Collection) -> bpy.types.Object:
    """The instance's object in the room: the room's mesh, unless only a TSDF fusion would
    replace a completed object."""
    obj = instance_object(entry.object_id)
    keep = obj is not None and obj.get(SOURCE_PROP, "completed") == "completed" and entry.source == "tsdf"
    if not keep:
        origin = np.asarray(entry.center, np.float64)
        obj = set_instance_mesh(scene, entry.object_id, entry.name, mesh_from_ply(entry.name, ply, origin), origin,
                                coll)
        obj[SOURCE_PROP] = entry.source
        obj.name = entry.name
    _only_in(obj, coll)
    obj["o2r_label"] = entry.label
    return obj


def import_room(context: bpy.types.Context, folder: str | Path) -> bpy.types.Collection:
    """The room in `folder` as the collection "Room"; every file is read and checked before the
    scene changes. Raises RoomError or PlyError (both ValueErrors naming the file)."""
    room = read_room(folder)
    plys = [(entry, read_ply(entry.ply)) for entry in room.meshes]
    for entry, ply in plys:
        if len(ply.faces) == 0:
            raise RoomError(f"{entry.ply}: the mesh of {entry.name!r} has no faces")
    scene = context.scene
    coll = objects_collection(scene, ROOM_COLLECTION)
    frame = _room_frame(scene, room, coll)
    for entry, ply in plys:
        if entry.kind == "background":
            _background(scene, entry, ply, coll, frame)
        else:
            _instance(scene, entry, ply, coll)
    state = scene.o2recon
    state.room_path = str(room.folder)
    if state.points is not None:  # the meshes stand for the points now
        state.points.hide_render = True
        if state.points.name in context.view_layer.objects:
            state.points.hide_set(True)
    return coll


class IMPORT_SCENE_OT_o2recon_room(bpy.types.Operator, ImportHelper):
    """Import a room written by `o2recon room`: the background and one movable mesh per object, instead of points"""

    bl_idname = "import_scene.o2recon_room"
    bl_label = "Import Room Meshes"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="room.json", options={"HIDDEN"})
    with_scan: bpy.props.BoolProperty(name="With the Scan", default=True,
                                      description="Also import the room's scan, for its cameras and object list "
                                                  "(its points come in hidden), unless a scan is imported already")
    frame_step: bpy.props.IntProperty(name="Camera Every", default=10, min=1,
                                      description="One camera every k-th valid frame")

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        state = context.scene.o2recon
        if state.scan_name and not self.filepath:  # where run.py and the panel's work folder keep it
            self.filepath = str(settings(context).room_dir(state.scan_name) / ROOM_JSON)
        return super().invoke(context, event)

    def execute(self, context: bpy.types.Context) -> set[str]:
        state = context.scene.o2recon
        try:
            room = read_room(self.filepath)
            if self.with_scan and not state.scan_path and Path(room.scene).exists():
                import_scan(context, room.scene, frame_step=self.frame_step)
            coll = import_room(context, room.folder)
        except (O2ReconError, ValueError) as exc:  # RoomError and PlyError are ValueErrors
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Imported {len(room.objects)} object(s) and the background into {coll.name}")
        return {"FINISHED"}


def menu_import(self: bpy.types.Menu, context: bpy.types.Context) -> None:
    self.layout.operator(IMPORT_SCENE_OT_o2recon_room.bl_idname, text="O2-Recon Room (meshes)")


CLASSES = (IMPORT_SCENE_OT_o2recon_room,)


def register() -> None:
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
