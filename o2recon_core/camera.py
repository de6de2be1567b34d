"""The one place for camera conventions; every other module calls these functions.

Conventions (ScanNet's):
- Poses are 4x4 camera-to-world matrices with OpenCV axes: x right, y down, z forward. ScanNet's
  world is z-up, but scans need not be: the scan's up is estimated (`scan/up.py`) and every
  function that needs "horizontal" takes it.
- Intrinsics map camera coordinates to pixels with ``u = fx * x / z + cx``; integer pixel
  coordinates are pixel centres, so pixel (0, 0) covers [-0.5, 0.5]^2.
- Depth is z-depth (distance along the optical axis) in metres, 0 where invalid. Renderers that
  integrate along rays convert with `ray_z_scale` (never compare ray distance with z-depth).
- ScanNet's colour and depth cameras share a pose: only their intrinsics and resolutions
  differ, so moving an image from one to the other is a homography (`resample_to_camera`), not a
  naive resize.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

#: Right-multiplying an OpenCV camera-to-world matrix by this gives Blender's camera matrix
#: (Blender cameras look down -z with +y up).
OPENCV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
#: ScanNet's up: the default where nothing else is known (views saved before up was estimated).
Z_UP = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, and the image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera sampled on another pixel grid (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, int(width), int(height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "Intrinsics":
        """The camera of the sub-image [y0:y0+height, x0:x0+width]."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height))


def is_valid_pose(pose: np.ndarray, tol: float = 1e-3) -> bool:
    """True for a finite rigid 4x4 transform (ScanNet marks lost tracking with -inf/nan)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return False
    R = pose[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=10 * tol) and np.linalg.det(R) > 0)


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (no general matrix inverse)."""
    R, t = pose[:3, :3], pose[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def project(points_world: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) to pixel coordinates (N, 2) and z-depth (N,); z <= 0 is behind."""
    cam = transform_points(invert_pose(cam_to_world), np.asarray(points_world, dtype=np.float64))
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * cam[:, 0] / z + K.cx
        v = K.fy * cam[:, 1] / z + K.cy
    return np.stack([u, v], axis=1), z


def project_to_pixels(points_world: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points (N, 3) that land in the image in front of the camera: their indices, nearest
    pixel (u, v) as ints and z-depth, for looking them up in the frame's depth and masks."""
    uv, z = project(points_world, K, cam_to_world)
    with np.errstate(invalid="ignore"):
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        inside = (z > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    idx = np.nonzero(inside)[0]
    return idx, u[idx].astype(int), v[idx].astype(int), z[idx]


def pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel-centre coordinates (u, v), each of shape (height, width)."""
    return np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))


def unproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray) -> np.ndarray:
    """Pixels with z-depth to world points (N, 3)."""
    x = (np.asarray(u, dtype=np.float64) - K.cx) / K.fx * z
    y = (np.asarray(v, dtype=np.float64) - K.cy) / K.fy * z
    return transform_points(cam_to_world, np.stack([x, y, np.asarray(z, dtype=np.float64)], axis=-1).reshape(-1, 3))


def backproject_depth(depth: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray,
                      mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Valid depth pixels (optionally inside `mask`) to world points (N, 3) and their (v, u) indices."""
    if depth.shape != (K.height, K.width):
        raise ValueError(f"depth of shape {depth.shape} does not match intrinsics {K.width}x{K.height}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    vv, uu = np.nonzero(valid)
    return unproject(uu, vv, depth[vv, uu], K, cam_to_world), np.stack([vv, uu], axis=1)


def camera_rays(K: Intrinsics, cam_to_world: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and unit directions (N, 3) in world space through pixel coordinates (u, v)."""
    d_cam = np.stack([(np.asarray(u, float) - K.cx) / K.fx, (np.asarray(v, float) - K.cy) / K.fy,
                      np.ones(np.shape(u))], axis=-1).reshape(-1, 3)
    d_world = d_cam @ cam_to_world[:3, :3].T
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    origins = np.broadcast_to(cam_to_world[:3, 3], d_world.shape).copy()
    return origins, d_world


def ray_z_scale(directions: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    """Per-ray factor that turns distance along a unit ray into z-depth: z = t * scale."""
    return directions @ cam_to_world[:3, 2]


def level_forward(cam_to_world: np.ndarray, up: np.ndarray = Z_UP) -> np.ndarray | None:
    """The camera's viewing direction projected onto the floor plane (perpendicular to the unit
    `up`), unit; None when the camera looks (almost) straight up or down."""
    up = np.asarray(up, dtype=np.float64)
    forward = np.array(cam_to_world[:3, 2], dtype=np.float64)
    forward -= (forward @ up) * up
    norm = np.linalg.norm(forward)
    return None if norm < 1e-3 else forward / norm


def level_range(depth: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray,
                mask: np.ndarray | None = None, up: np.ndarray = Z_UP) -> np.ndarray:
    """Per pixel with depth (optionally inside `mask`), how far ahead of the camera its point lies
    along `level_forward`; 0 elsewhere. Constant along every vertical line of the world, so a
    vertical face seen from above keeps one value from top to bottom where z-depth does not."""
    forward = level_forward(cam_to_world, up)
    if forward is None:
        raise ValueError("level range needs a camera that does not look straight up or down")
    points, pix = backproject_depth(depth, K, cam_to_world, mask)
    out = np.zeros(depth.shape, np.float32)
    out[pix[:, 0], pix[:, 1]] = (points - cam_to_world[:3, 3]) @ forward
    return out


def depth_from_level_range(ranges: np.ndarray, K: Intrinsics, cam_to_world: np.ndarray,
                           mask: np.ndarray | None = None, up: np.ndarray = Z_UP) -> np.ndarray:
    """Inverse of `level_range`: z-depth of the pixels (optionally inside `mask`) whose range is > 0."""
    forward = level_forward(cam_to_world, up)
    if forward is None:
        raise ValueError("level range needs a camera that does not look straight up or down")
    valid = np.asarray(ranges) > 0
    if mask is not None:
        valid &= np.asarray(mask, bool)
    vv, uu = np.nonzero(valid)
    _, dirs = camera_rays(K, cam_to_world, uu, vv)
    ahead = dirs @ forward
    with np.errstate(divide="ignore", invalid="ignore"):
        z = ranges[vv, uu] / ahead * ray_z_scale(dirs, cam_to_world)
    ok = (ahead > 1e-6) & np.isfinite(z) & (z > 0)
    out = np.zeros(np.shape(ranges), np.float32)
    out[vv[ok], uu[ok]] = z[ok]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV camera-to-world matrix at `eye` looking at `target`, image-up towards world `up`."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking straight along `up`: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def camera_to_camera_homography(src: Intrinsics, dst: Intrinsics) -> np.ndarray:
    """3x3 map from `dst` pixels to `src` pixels for two cameras sharing centre and orientation."""
    return src.matrix @ np.linalg.inv(dst.matrix)


def resample_to_camera(image: np.ndarray, src: Intrinsics, dst: Intrinsics, nearest: bool = False) -> np.ndarray:
    """Re-sample an image of camera `src` onto the pixel grid of camera `dst` (same pose).

    Used to register ScanNet colour (1296x968) and label images with the depth camera (640x480)
    through their intrinsics. `nearest` keeps label and mask values intact. Pixels of `dst` that
    `src` does not see are 0.
    """
    if image.shape[:2] != (src.height, src.width):
        raise ValueError(f"image of shape {image.shape[:2]} does not match intrinsics {src.width}x{src.height}")
    su, sv = _resample_maps(src, dst)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    work = image if image.dtype in (np.uint8, np.uint16, np.float32) else image.astype(np.float32)
    out = cv2.remap(work, su, sv, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(image.dtype, copy=False)


@functools.lru_cache(maxsize=16)
def _resample_maps(src: Intrinsics, dst: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """`dst`-grid maps of `src` pixel coordinates (float32, read-only); cached because a scan
    moves every frame between the same pair of cameras."""
    H = camera_to_camera_homography(src, dst)
    u, v = pixel_grid(dst.width, dst.height)
    su = (H[0, 0] * u + H[0, 1] * v + H[0, 2]).astype(np.float32)
    sv = (H[1, 0] * u + H[1, 1] * v + H[1, 2]).astype(np.float32)
    su.setflags(write=False)
    sv.setflags(write=False)
    return su, sv


def blender_camera_params(K: Intrinsics, sensor_width: float = 36.0) -> dict[str, float]:
    """Blender camera settings (horizontal sensor fit) that reproduce `K`'s projection.

    lens = fx * sensor_width / W, shift_x = -(cx - (W - 1) / 2) / W,
    shift_y = (cy - (H - 1) / 2) / W * fx / fy; fx != fy is expressed as pixel aspect: Blender
    scales the frame's height by pixel_aspect_y / pixel_aspect_x, which must equal fx / fy.
    """
    W = K.width
    return {
        "lens": K.fx * sensor_width / W,
        "sensor_width": sensor_width,
        "shift_x": -(K.cx - (W - 1) / 2.0) / W,
        "shift_y": (K.cy - (K.height - 1) / 2.0) / W * (K.fx / K.fy),
        "resolution_x": W,
        "resolution_y": K.height,
        "pixel_aspect_x": K.fy / K.fx if K.fy > K.fx else 1.0,
        "pixel_aspect_y": K.fx / K.fy if K.fx > K.fy else 1.0,
    }


def opencv_to_blender_pose(cam_to_world: np.ndarray) -> np.ndarray:
    """Blender camera matrix_world for an OpenCV camera-to-world pose."""
    return np.asarray(cam_to_world, dtype=np.float64) @ OPENCV_TO_BLENDER


def blender_to_opencv_pose(matrix_world: np.ndarray) -> np.ndarray:
    return np.asarray(matrix_world, dtype=np.float64) @ OPENCV_TO_BLENDER
