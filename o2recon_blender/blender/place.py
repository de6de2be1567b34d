"""Bring a finished result into the scan: one object per completed mesh, origin at its middle.

The core writes `mesh.ply` in world coordinates. The object's origin is the middle of the
completed mesh (its bounding-box centre; `views.json`'s centre is only the visible part's), and
the mesh is stored relative to it, so the object turns about its own middle while it starts
exactly where the scan saw it. Placed objects hang from the scan's frame (`import_scan.scan_frame`),
so a scan turned upright shows its results upright too; their own transform stays in the scan's
coordinates. An instance has one object: when the room (`room.py`) brought it in as its TSDF
mesh, its completed mesh replaces that object's mesh.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import mathutils
import numpy as np

from o2recon_core.contract import MESH_PLY

from .import_scan import hidden_instances, scan_frame, set_points_hidden
from .materials import (CONFIDENCE_ATTR, OBSERVED_ATTR, add_color_attribute, add_vertex_values,
                        color_attribute_material, set_completed_tint)
from ..io.ply import PlyMesh, read_ply

COLLECTION = "O2-Recon objects"
ROOM_COLLECTION = "Room"  # the imported room's background and instances (blender/room.py)
MATERIAL = "O2-Recon object colours"
ID_PROP = "o2r_object_id"
SOURCE_PROP = "o2r_source"  # completed (a result), tsdf (the room's fusion) or background
MADE_UP_PROP = "o2r_made_up"  # on the mesh: the share of its vertices the completion made up
ORIGIN_PROP = "o2r_origin"  # where the scan put the origin (world), to keep the artist's move on refresh


class ResultError(ValueError):
    """A result folder is incomplete or unreadable; the message names the file."""


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None,
                     values: dict[str, np.ndarray] | None = None) -> bpy.types.Mesh:
    """A triangle mesh with its colours, its per-vertex `values` as float attributes, and the
    results' material (which can tint the made-up part)."""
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
    add_vertex_values(mesh, values or {})
    mesh.update(calc_edges=True)
    mesh.materials.append(color_attribute_material(MATERIAL, tint=True))
    return mesh


def mesh_from_ply(name: str, ply: PlyMesh, origin: np.ndarray) -> bpy.types.Mesh:
    """The PLY's mesh relative to `origin`, with its `observed` and `confidence` (1 where the
    file has none: a mesh that says nothing is taken as seen, so it is never tinted)."""
    ones = np.ones(len(ply.vertices), np.float32)
    values = {k: ply.vertex_properties.get(k, ones) for k in (OBSERVED_ATTR, CONFIDENCE_ATTR)}
    mesh = mesh_from_arrays(name, ply.vertices - origin, ply.faces, ply.colors, values)
    if OBSERVED_ATTR in ply.vertex_properties and len(ply.vertices):  # the panel's "made up" share
        mesh[MADE_UP_PROP] = float(np.mean(ply.vertex_properties[OBSERVED_ATTR] <= 0))
    return mesh


def objects_collection(scene: bpy.types.Scene, name: str = COLLECTION) -> bpy.types.Collection:
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def instance_object(object_id: int) -> bpy.types.Object | None:
    """The one object that stands for an instance: a placed result, or the room's mesh of it."""
    for name in (COLLECTION, ROOM_COLLECTION):
        coll = bpy.data.collections.get(name)
        obj = next((o for o in coll.objects if o.get(ID_PROP) == int(object_id)), None) if coll else None
        if obj is not None:
            return obj
    return None


def placed_object(object_id: int) -> bpy.types.Object | None:
    """The instance's completed object (None while it is missing or the room's TSDF mesh)."""
    obj = instance_object(object_id)
    return obj if obj is not None and obj.get(SOURCE_PROP, "completed") == "completed" else None


def bounds_centre(vertices: np.ndarray) -> np.ndarray:
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0


def frame_of(scene: bpy.types.Scene) -> bpy.types.Object | None:
    """What the scene's scan objects hang from: the scan's frame, else a room's own (or None)."""
    state = scene.o2recon
    return scan_frame(state) or state.room_frame


def set_instance_mesh(scene: bpy.types.Scene, object_id: int, name: str, mesh: bpy.types.Mesh,
                      origin: np.ndarray, coll: bpy.types.Collection) -> bpy.types.Object:
    """The instance's object with `mesh` (stored relative to `origin`, in the scan's coordinates):
    a new one in `coll`, or the existing one given the new mesh keeping the artist's move, so
    the new vertices land where the old transform would have put them."""
    obj = instance_object(object_id)
    if obj is None:
        obj = bpy.data.objects.new(name, mesh)
        obj[ID_PROP] = int(object_id)
        obj.parent = frame_of(scene)
        obj.location = origin.tolist()  # relative to the scan's frame: the scan's coordinates
        coll.objects.link(obj)
    else:
        old_origin = np.asarray(obj.get(ORIGIN_PROP, origin), dtype=np.float64)
        # on its own transform (`matrix_basis`, always current; `matrix_world` waits for a depsgraph update)
        obj.matrix_basis = obj.matrix_basis @ mathutils.Matrix.Translation((origin - old_origin).tolist())
        old = obj.data
        obj.data = mesh
        if old.users == 0:
            bpy.data.meshes.remove(old)
    obj[ORIGIN_PROP] = origin.tolist()
    set_completed_tint(scene.o2recon.tint_completed)  # a material made just now follows the panel too
    return obj


def place_result(scene: bpy.types.Scene, object_id: int, label: str, result_dir: str | Path) -> bpy.types.Object:
    """Create the object for a finished result, or refresh its mesh keeping the artist's move;
    an instance the room shows as its TSDF mesh gets the completed mesh in that object (same
    name and collection)."""
    result_dir = Path(result_dir)
    ply = read_ply(result_dir / MESH_PLY)
    if len(ply.faces) == 0:
        raise ResultError(f"{result_dir / MESH_PLY}: the mesh has no faces")
    origin = bounds_centre(ply.vertices)
    name = f"{label} {int(object_id)}"
    obj = set_instance_mesh(scene, object_id, name, mesh_from_ply(name, ply, origin), origin,
                            objects_collection(scene))
    obj[SOURCE_PROP] = "completed"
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
