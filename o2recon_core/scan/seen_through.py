"""Where the sensor saw through: free-space evidence from every frame of the scan.

A camera whose depth at a pixel lies well behind a point saw through that point: nothing is
there. The object's own views say so only from where the object shows well. The rest of the scan
looks at the same space from other sides (past the occluder's end, over the table, from across
the room), and that is what rules out a completion that bulges into space the sensor saw empty:
on the full-size seed-0 chair, two or more of the scan's 80 frames see through 54% of the mesh
surface that lies over 5 cm from the complete ground truth, but the object's 22 views alone see
through only 3.5% of it.

Each frame is kept as its *nearest* depth over a small window on a coarser grid (about 320 px
wide): a min-pool, so that a point that projects a pixel or two off a thin leg or slat is judged
by the leg, not by the wall behind it. At the full-size chair's 76 usable frames no point of its
complete ground-truth surface is then seen through by two frames (with a plain per-pixel look-up
7% are, with a 3x3 minimum 4%: thin parts a rounding off their few pixels). Zero depth is no
evidence either way.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Intrinsics

#: Frames kept at most (evenly spaced over the scan): a ScanNet video has thousands, and the
#: evidence of neighbouring frames is nearly the same.
MAX_FRAMES = 240
#: Width the pooled depth grid aims at (320 keeps 12 MB of evidence for 80 VGA frames).
POOLED_WIDTH = 320
#: Pixels around a point's own pixel whose depth is always in its cell's minimum.
NEAREST_PX = 2
#: Frames that must see through a point before it counts as empty: one frame may be misregistered.
MIN_FRAMES = 2


def sensor_tolerance(d: np.ndarray, margin: float) -> np.ndarray:
    """Depth tolerance at sensor depth d: margin plus 3 sigma of structured-light noise."""
    sigma = 0.0012 + 0.0019 * (np.asarray(d, dtype=np.float64) - 0.4) ** 2
    return margin + 3.0 * sigma


def saw_through(z: np.ndarray, d: np.ndarray, margin: float) -> np.ndarray:
    """True where a camera that measured depth d (0 = nothing) saw past a point at depth z."""
    d = np.asarray(d, dtype=np.float64)
    return (d > 0) & (np.asarray(z, dtype=np.float64) < d - sensor_tolerance(d, margin))


def nearest_depth_pooled(depth: np.ndarray, pool: int) -> np.ndarray:
    """`depth` (metres, 0 = none) on a grid `pool` times coarser: per cell the nearest valid
    depth within `NEAREST_PX` pixels of any pixel the cell stands for (0 where none is valid)."""
    far = np.float32(1e4)
    d = np.where(depth > 0, depth, far).astype(np.float32)
    size = 2 * (NEAREST_PX + pool // 2) + 1
    near = cv2.erode(d, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
    out = near[pool // 2::pool, pool // 2::pool]
    return np.where(out < far, out, 0.0).astype(np.float32)


@dataclass
class SeenThrough:
    """The scan's frames as pooled nearest depth, for free-space votes anywhere in the scene."""

    frame_ids: list[int]
    poses: np.ndarray  # (F, 4, 4) camera-to-world
    depths: np.ndarray  # (F, h, w) float32 metres, 0 = none: nearest depth per pooled cell
    intrinsics: Intrinsics  # of the pooled grid

    def votes(self, points_world: np.ndarray, margin: float = 0.02, chunk: int = 1 << 18) -> np.ndarray:
        """Per point, the frames whose depth lies more than the sensor's tolerance behind it."""
        points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        counts = np.zeros(len(points), np.int16)
        K = self.intrinsics
        for start in range(0, len(points), chunk):
            part = points[start:start + chunk]
            for depth, pose in zip(self.depths, self.poses):
                idx, pu, pv, z = camera.project_to_pixels(part, K, pose)
                counts[start + idx[saw_through(z, depth[pv, pu], margin)]] += 1
        return counts

    def empty(self, points_world: np.ndarray, margin: float = 0.02, min_frames: int = MIN_FRAMES) -> np.ndarray:
        """True where at least `min_frames` frames saw through the point."""
        return self.votes(points_world, margin) >= min_frames

    def to_arrays(self) -> dict[str, np.ndarray]:
        """For `views.npz`: millimetres as uint16 halve the size and keep the sensor's own step."""
        return {"seen_through_poses": self.poses,
                "seen_through_depth_mm": np.clip(np.round(self.depths * 1000.0), 0, 65535).astype(np.uint16)}

    def to_json(self) -> dict:
        return {"frame_ids": [int(f) for f in self.frame_ids], "intrinsics": asdict(self.intrinsics)}

    @classmethod
    def from_saved(cls, meta: dict, arrays: dict[str, np.ndarray]) -> "SeenThrough":
        return cls(frame_ids=[int(f) for f in meta["frame_ids"]], poses=np.asarray(arrays["seen_through_poses"]),
                   depths=arrays["seen_through_depth_mm"].astype(np.float32) / np.float32(1000.0),
                   intrinsics=Intrinsics(**meta["intrinsics"]))


def pooled_intrinsics(K: Intrinsics, pool: int) -> Intrinsics:
    """The camera of `nearest_depth_pooled`'s grid: cell (i, j) is pixel (pool i + pool // 2, pool j + pool // 2)."""
    off = pool // 2
    return Intrinsics(K.fx / pool, K.fy / pool, (K.cx - off) / pool, (K.cy - off) / pool,
                      len(range(off, K.width, pool)), len(range(off, K.height, pool)))


def gather_seen_through(frame_ids: list[int], read_depth, poses: dict[int, np.ndarray], K: Intrinsics,
                        max_frames: int = MAX_FRAMES) -> SeenThrough:
    """Every usable frame (at most `max_frames`, evenly spaced), pooled. `read_depth(frame_id)`
    gives metres on the grid `K` describes."""
    ids = list(frame_ids)
    if len(ids) > max_frames:
        ids = list(dict.fromkeys(ids[int(i)] for i in np.linspace(0, len(ids) - 1, max_frames).round()))
    pool = max(1, int(round(K.width / POOLED_WIDTH)))
    pooled = pooled_intrinsics(K, pool)
    depths = np.zeros((len(ids), pooled.height, pooled.width), np.float32)
    for n, f in enumerate(ids):
        depths[n] = nearest_depth_pooled(read_depth(f), pool)
    poses_a = np.stack([poses[f] for f in ids]) if ids else np.zeros((0, 4, 4))
    return SeenThrough(frame_ids=ids, poses=poses_a, depths=depths, intrinsics=pooled)
