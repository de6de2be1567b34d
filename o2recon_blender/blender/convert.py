"""Blender cameras from OpenCV cameras and back, applying `o2recon_core.camera`'s conventions.

The formulas live in the core (`blender_camera_params`, `opencv_to_blender_pose`); this module
only moves their numbers onto bpy data, so the core's tests and this module's test (against
`camera.project`) pin the same convention.
"""

from __future__ import annotations

import bpy
import mathutils
import numpy as np

from o2recon_core.camera import Intrinsics, blender_camera_params, blender_to_opencv_pose, opencv_to_blender_pose


def matrix_from_numpy(array: np.ndarray) -> mathutils.Matrix:
    return mathutils.Matrix([[float(v) for v in row] for row in np.asarray(array, dtype=np.float64)])


def matrix_to_numpy(matrix: mathutils.Matrix) -> np.ndarray:
    return np.array([list(row) for row in matrix], dtype=np.float64)


def apply_intrinsics(camera: bpy.types.Camera, render: bpy.types.RenderSettings, K: Intrinsics) -> None:
    """Set lens, sensor and shift on `camera` and the image size on `render` to reproduce `K`."""
    p = blender_camera_params(K)
    camera.type = "PERSP"
    camera.sensor_fit = "HORIZONTAL"
    camera.sensor_width = p["sensor_width"]
    camera.lens = p["lens"]
    camera.shift_x = p["shift_x"]
    camera.shift_y = p["shift_y"]
    render.resolution_x = int(p["resolution_x"])
    render.resolution_y = int(p["resolution_y"])
    render.resolution_percentage = 100
    render.pixel_aspect_x = p["pixel_aspect_x"]
    render.pixel_aspect_y = p["pixel_aspect_y"]


def apply_pose(obj: bpy.types.Object, cam_to_world: np.ndarray) -> None:
    """Place a camera object at an OpenCV camera-to-world pose."""
    obj.matrix_world = matrix_from_numpy(opencv_to_blender_pose(cam_to_world))


def opencv_pose(obj: bpy.types.Object) -> np.ndarray:
    """The OpenCV camera-to-world pose of a Blender camera object."""
    return blender_to_opencv_pose(matrix_to_numpy(obj.matrix_world))
