"""Small headless renders of the completed objects: the scan's view, and one that shows the completion.

From a scan camera a completed object stays behind whatever hid it in the scan, so a second
view lifts every completed object straight up (world +Z, the scan's up) by its own height and a
margin, above its occluders, and renders it through a copy of that camera widened until every
lifted object is in the frame. The objects go back where they were afterwards. Cycles on the
CPU; the Standard view transform, so the scan's points show the photos' colours.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import bpy
import mathutils
from bpy_extras.object_utils import world_to_camera_view

LIFT_MARGIN = 0.2  # of the object's height, between its old top and its lifted bottom
FRAME_MARGIN = 0.04  # of the image, kept free around the lifted objects
ZOOM_OUT = 0.85  # lens factor per widening step


def preview_camera(scene: bpy.types.Scene, targets: list[bpy.types.Object]) -> bpy.types.Object | None:
    """The scan camera that sees the completed objects' origins nearest the middle of its image."""
    best, best_score = None, float("inf")
    for cam in (o for o in scene.objects if o.type == "CAMERA" and "o2r_frame" in o):
        score = 0.0
        for t in targets:
            co = world_to_camera_view(scene, cam, t.matrix_world.translation)
            score += (co.x - 0.5) ** 2 + (co.y - 0.5) ** 2 + (0.0 if co.z > 0 else 100.0)
        if score < best_score:
            best, best_score = cam, score
    return best


def world_corners(obj: bpy.types.Object) -> list[mathutils.Vector]:
    return [obj.matrix_world @ mathutils.Vector(corner) for corner in obj.bound_box]


def in_frame(scene: bpy.types.Scene, cam: bpy.types.Object, points: list[mathutils.Vector]) -> bool:
    lo, hi = FRAME_MARGIN, 1.0 - FRAME_MARGIN
    return all(co.z > 0 and lo <= co.x <= hi and lo <= co.y <= hi
               for co in (world_to_camera_view(scene, cam, p) for p in points))


@contextmanager
def lifted(objects: list[bpy.types.Object]) -> Iterator[None]:
    """Each object raised by its height and `LIFT_MARGIN`, for as long as the block runs."""
    saved = [obj.matrix_world.copy() for obj in objects]
    for obj in objects:
        heights = [c.z for c in world_corners(obj)]
        lift = (max(heights) - min(heights)) * (1.0 + LIFT_MARGIN)
        obj.matrix_world = mathutils.Matrix.Translation((0.0, 0.0, lift)) @ obj.matrix_world
    bpy.context.view_layer.update()
    try:
        yield
    finally:
        for obj, matrix in zip(objects, saved):
            obj.matrix_world = matrix
        bpy.context.view_layer.update()


@contextmanager
def widened(scene: bpy.types.Scene, cam: bpy.types.Object, points: list[mathutils.Vector]) -> Iterator[bpy.types.Object]:
    """A temporary copy of `cam`, zoomed out until `points` are in its frame (at most ten steps)."""
    wide = bpy.data.objects.new(f"{cam.name} widened", cam.data.copy())
    wide.matrix_world = cam.matrix_world
    scene.collection.objects.link(wide)
    for _ in range(10):
        if in_frame(scene, wide, points):
            break
        wide.data.lens *= ZOOM_OUT
    try:
        yield wide
    finally:
        data = wide.data
        bpy.data.objects.remove(wide)
        bpy.data.cameras.remove(data)


def setup_render(scene: bpy.types.Scene, width: int, samples: int = 16) -> None:
    """Cycles on the CPU at `width` pixels, a grey world and a sun, PNG output."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_percentage = max(1, min(100, round(100 * width / scene.render.resolution_x)))
    world = scene.world or bpy.data.worlds.new("O2-Recon preview")
    scene.world = world
    world.color = (0.8, 0.8, 0.8)
    if world.node_tree is not None and "Background" in world.node_tree.nodes:
        world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    sun = bpy.data.objects.new("O2-Recon preview sun", bpy.data.lights.new("O2-Recon preview sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene.collection.objects.link(sun)
    scene.render.image_settings.file_format = "PNG"


def render_to(scene: bpy.types.Scene, cam: bpy.types.Object, path: Path) -> Path:
    scene.camera = cam
    scene.render.filepath = str(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.render.render(write_still=True)
    return path


def render_previews(scene: bpy.types.Scene, targets: list[bpy.types.Object], path: Path,
                    width: int = 320) -> list[Path]:
    """`path` from the scan camera that frames the results best, and `<stem>-lifted.png` with
    the completed objects lifted out of their occluders; returns the files written."""
    cam = preview_camera(scene, targets)
    if cam is None:
        raise ValueError("the scan has no camera to render from")
    setup_render(scene, width)
    written = [render_to(scene, cam, path)]
    with lifted(targets), widened(scene, cam, [c for t in targets for c in world_corners(t)]) as wide:
        written.append(render_to(scene, wide, path.with_name(f"{path.stem}-lifted{path.suffix}")))
    return written
