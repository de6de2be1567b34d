"""Bring a finished result into the scene: one object per completed mesh, origin at its centre.

The core writes `mesh.ply` in world coordinates and `views.json` with the normalisation centre;
the mesh is stored relative to that centre and the object sits at it, so rotating and moving the
object turns it about its own middle while it starts exactly where the scan saw it.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np

from .import_scan import COLOR_ATTR, color_attribute_material, hidden_instances, set_points_hidden
from .ply import read_ply

COLLECTION = "O2-Recon objects"
MATERIAL = "O2-Recon object colours"
ID_PROP = "o2r_object_id"


class ResultError(ValueError):
    """A result folder is incomplete or unreadable; the message names the file."""


def read_center(result_dir: Path) -> np.ndarray:
    path = result_dir / "views.json"
    try:
        center = np.asarray(json.loads(path.read_text())["center"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as exc:
        raise ResultError(f"{path}: no object centre ({exc})") from exc
    if center.shape != (3,):
        raise ResultError(f"{path}: centre must have three numbers")
    return center


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> bpy.types.Mesh:
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", (np.arange(len(faces)) * 3).astype(np.int32))
    mesh.polygons.foreach_set("loop_total", np.full(len(faces), 3, np.int32))
    if colors is not None:
        mesh.color_attributes.new(COLOR_ATTR, "FLOAT_COLOR", "POINT").data.foreach_set("color", colors.ravel())
    mesh.update(calc_edges=True)
    mesh.materials.append(color_attribute_material(MATERIAL))
    return mesh


def objects_collection(scene: bpy.types.Scene) -> bpy.types.Collection:
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def placed_object(object_id: int) -> bpy.types.Object | None:
    coll = bpy.data.collections.get(COLLECTION)
    if coll is None:
        return None
    return next((o for o in coll.objects if o.get(ID_PROP) == int(object_id)), None)


def place_result(scene: bpy.types.Scene, object_id: int, label: str, result_dir: str | Path) -> bpy.types.Object:
    """Create (or refresh, keeping the artist's transform) the object for a finished result."""
    result_dir = Path(result_dir)
    center = read_center(result_dir)
    ply = read_ply(result_dir / "mesh.ply")
    if len(ply.faces) == 0:
        raise ResultError(f"{result_dir / 'mesh.ply'}: the mesh has no faces")
    name = f"{label} {int(object_id)}"
    mesh = mesh_from_arrays(name, ply.vertices - center, ply.faces, ply.colors)
    obj = placed_object(object_id)
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
        obj[ID_PROP] = int(object_id)
        obj.location = center.tolist()
        objects_collection(scene).objects.link(obj)
    else:
        old = obj.data
        obj.data = mesh
        if old.users == 0:
            bpy.data.meshes.remove(old)
    obj["o2r_result"] = str(result_dir)
    return obj


class O2RECON_OT_toggle_points(bpy.types.Operator):
    """Hide or show the scan's points of the chosen object, so its completed mesh can be moved cleanly"""

    bl_idname = "o2recon.toggle_points"
    bl_label = "Toggle Original Points"
    bl_options = {"REGISTER", "UNDO"}

    object_id: bpy.props.IntProperty(default=-1, options={"SKIP_SAVE"})

    def execute(self, context: bpy.types.Context) -> set[str]:
        state = context.scene.o2recon
        oid = self.object_id if self.object_id >= 0 else (state.active_item().object_id if state.active_item() else -1)
        if state.points is None or oid < 0:
            self.report({"ERROR"}, "Import a scan and choose an object first")
            return {"CANCELLED"}
        hide = oid not in hidden_instances(state.points)
        n = set_points_hidden(state.points, oid, hide)
        self.report({"INFO"}, f"{'Hid' if hide else 'Showed'} {n} points of object {oid}")
        return {"FINISHED"}


CLASSES = (O2RECON_OT_toggle_points,)
