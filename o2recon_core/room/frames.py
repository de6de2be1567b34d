"""The frames a room is built from, read once: colour, depth, instances on the depth grid.

Every step of `o2recon room` (the background's fusion, the floor and wall fill, each object's
fusion) reads the same frames, so they are read here once, spread over the trajectory, at most
`max_frames` of them (a long scan is sampled, not read whole: 100 frames of a ScanNet sequence
see a room as well as 800 do). Depth is cleaned of flying pixels by the rule every other reader
of the project applies (`scan/depth_edges.py`, the `selection.edge_jump` default).
"""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ScanError
from o2recon_core.objects import ObjectSelection, UNLABELLED
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.scan.depth_edges import drop_depth_edges
from o2recon_core.scan.scene import RGBDFrame, Scene

#: Frames read per progress event: a long scan shows its progress while it is read.
BATCH = 10


@dataclass
class RoomFrames:
    """The frames on the depth camera's grid, stacked (N, H, W[, 3])."""

    frame_ids: list[int]
    intrinsics: Intrinsics
    poses: np.ndarray  # (N, 4, 4) camera-to-world
    colors: np.ndarray  # (N, H, W, 3) uint8
    depths: np.ndarray  # (N, H, W) float32 metres, 0 = invalid (flying pixels dropped)
    instances: np.ndarray  # (N, H, W) int32, 0 = no instance
    label_votes: dict[int, Counter] = field(default_factory=dict)  # instance id -> label id -> pixels

    def __len__(self) -> int:
        return len(self.frame_ids)

    def instance_ids(self) -> list[int]:
        """Every instance some frame shows."""
        return [int(i) for i in np.unique(self.instances) if i > 0]

    def label(self, scene: Scene, instance_id: int) -> str:
        """The label most of the instance's pixels carry (the object listing's rule)."""
        votes = self.label_votes.get(int(instance_id))
        return scene.label_name(votes.most_common(1)[0][0]) if votes else UNLABELLED


def spread_frames(frame_ids: list[int], count: int) -> list[int]:
    """`count` frames evenly spread over the trajectory (all of them when there are fewer)."""
    if count >= len(frame_ids):
        return list(frame_ids)
    picks = np.linspace(0, len(frame_ids) - 1, count).round().astype(int)
    return [frame_ids[i] for i in sorted(set(picks.tolist()))]


def read_room_frames(scene: Scene, max_frames: int = 100, reporter: Reporter = QUIET,
                     edge_jump: float = ObjectSelection.edge_jump) -> RoomFrames:
    """Read the frames (progress every `BATCH` frames as stage 'room frames')."""
    if max_frames < 1:
        raise ScanError(f"{scene.path}: at least one frame is needed to build a room (max_frames = {max_frames})")
    ids = spread_frames(scene.frame_ids, max_frames)
    if not ids:
        raise ScanError(f"{scene.path}: the scan has no usable frame")
    K = scene.depth_intrinsics
    n = len(ids)
    colors = np.zeros((n, K.height, K.width, 3), np.uint8)
    depths = np.zeros((n, K.height, K.width), np.float32)
    instances = np.zeros((n, K.height, K.width), np.int32)
    votes: dict[int, Counter] = {}

    def read(fid: int) -> tuple[RGBDFrame, np.ndarray]:
        frame = scene.rgbd(fid)
        return frame, drop_depth_edges(frame.depth, edge_jump)

    # image decoding releases the GIL: a few frames are read at once, in order
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for i, (fid, (frame, depth)) in enumerate(zip(ids, pool.map(read, ids))):
            _keep(i, frame, depth, colors, depths, instances, votes)
            if (i + 1) % BATCH == 0 or i + 1 == n:
                reporter.progress("room frames", i + 1, n, message=f"frame {fid}")
    poses = np.stack([scene.poses[f] for f in ids])
    return RoomFrames(ids, K, poses, colors, depths, instances, votes)


def _keep(i: int, frame: RGBDFrame, depth: np.ndarray, colors: np.ndarray, depths: np.ndarray,
          instances: np.ndarray, votes: dict[int, Counter]) -> None:
    """Frame `i` into the stacks, its instances' label pixels into `votes`."""
    colors[i], depths[i], instances[i] = frame.color, depth, frame.instance
    fg = frame.instance > 0
    if fg.any():
        keys, counts = np.unique(np.stack([frame.instance[fg], frame.label[fg]]), axis=1, return_counts=True)
        for (oid, lid), c in zip(keys.T.tolist(), counts.tolist()):
            if lid > 0:
                votes.setdefault(oid, Counter())[lid] += c
