"""Bring a finished result into the scan: one object per completed mesh, origin at its middle.

The core writes `mesh.ply` in world coordinates. The object's origin is the middle of the
completed mesh (its bounding-box centre; `views.json`'s centre is only the visible part's), and
the mesh is stored relative to it, so the object turns about its own middle while it starts
exactly where the scan saw it. Placed objects hang from the scan's frame (`import_scan.scan_frame`),
so a scan turned upright shows its results upright too; their own transform stays in the scan's
coordinates.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import mathutils
import numpy as np

from o2recon_core.contract import MESH_PLY

from .import_scan import hidden_instances, scan_frame, set_points_hidden
from .materials import add_color_attribute, color_attribute_material
from ..io.ply import read_ply

COLLECTION = "O2-Recon objects"
MATERIAL = "O2-Recon object colours"
ID_PROP = "o2r_object_id"
ORIGIN_PROP = "o2r_origin"  # where the scan put the origin (world), to keep the artist's move on refresh


class ResultError(ValueError):
    """A result folder is incomplete or unreadable; the message names the file."""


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
        add_color_attribute(mesh, colors)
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


def bounds_centre(vertices: np.ndarray) -> np.ndarray:
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0


def place_result(scene: bpy.types.Scene, object_id: int, label: str, result_dir: str | Path) -> bpy.types.Object:
    """Create the object for a finished result, or refresh its mesh keeping the artist's move:
    the new mesh's vertices land where the old transform would have put them."""
    result_dir = Path(result_dir)
    ply = read_ply(result_dir / MESH_PLY)
    if len(ply.faces) == 0:
        raise ResultError(f"{result_dir / MESH_PLY}: the mesh has no faces")
    origin = bounds_centre(ply.vertices)
    name = f"{label} {int(object_id)}"
    mesh = mesh_from_arrays(name, ply.vertices - origin, ply.faces, ply.colors)
    obj = placed_object(object_id)
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
        obj[ID_PROP] = int(object_id)
        obj.parent = scan_frame(scene.o2recon)
        obj.location = origin.tolist()  # relative to the scan's frame: the scan's coordinates
        objects_collection(scene).objects.link(obj)
    else:
        old_origin = np.asarray(obj.get(ORIGIN_PROP, origin), dtype=np.float64)
        obj.matrix_world = obj.matrix_world @ mathutils.Matrix.Translation((origin - old_origin).tolist())
        old = obj.data
        obj.data = mesh
        if old.users == 0:
            bpy.data.meshes.remove(old)
    obj[ORIGIN_PROP] = origin.tolist()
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
