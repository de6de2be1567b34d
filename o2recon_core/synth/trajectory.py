"""A hand-held-like camera path: a slow sweep along the front of the room, looking in.

Real scans see a room from a limited set of viewpoints; this path walks along the front wall
at 1.3-1.6 m with a smooth wobble (sums of low-frequency sinusoids with seeded phases) in
position, gaze and roll, so the far sides of objects stay unseen. Poses are OpenCV
camera-to-world matrices built with `camera.look_at`.
"""

from __future__ import annotations

import math

import numpy as np

from o2recon_core.camera import look_at
from o2recon_core.synth.layout import Room


def _wobble(rng: np.random.Generator, s: np.ndarray, amplitude: float, n_waves: int = 3) -> np.ndarray:
    """Smooth random signal over path parameter s in [0, 1], roughly within +-amplitude."""
    out = np.zeros_like(s)
    for k in range(n_waves):
        freq = rng.uniform(0.8, 2.5) * (k + 1)
        out += np.sin(2 * math.pi * freq * s + rng.uniform(0, 2 * math.pi))
    return amplitude * out / n_waves


def camera_path(rng: np.random.Generator, room: Room, n_frames: int) -> np.ndarray:
    """(n_frames, 4, 4) camera-to-world poses along the front of `room`."""
    s = np.linspace(0.0, 1.0, n_frames)
    W, D = room.width, room.depth
    start, end = (0.2, 0.82) if rng.random() < 0.5 else (0.82, 0.2)
    x = W * (start + (end - start) * s) + _wobble(rng, s, 0.08)
    y = 0.35 + 0.2 * np.sin(np.pi * s) + _wobble(rng, s, 0.05)  # a shallow arc into the room
    z = rng.uniform(1.35, 1.5) + _wobble(rng, s, 0.08)
    gaze_x = W * (0.5 + 0.75 * (x / W - 0.5)) + _wobble(rng, s, 0.35)  # mostly straight ahead
    gaze_y = D * rng.uniform(0.62, 0.72) + _wobble(rng, s, 0.2)
    gaze_z = rng.uniform(0.4, 0.6) + _wobble(rng, s, 0.12)
    roll = _wobble(rng, s, math.radians(2.5))
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        pose = look_at(np.array([x[i], y[i], z[i]]), np.array([gaze_x[i], gaze_y[i], gaze_z[i]]))
        c, sn = math.cos(roll[i]), math.sin(roll[i])
        roll_cam = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])  # about the optical axis
        pose[:3, :3] = pose[:3, :3] @ roll_cam
        poses[i] = pose
    return poses


def invalid_frames(rng: np.random.Generator, n_frames: int, count: int) -> list[int]:
    """Frames whose pose is written as -inf (lost tracking), away from the path's ends."""
    inner = np.arange(2, n_frames - 2)
    return sorted(int(i) for i in rng.choice(inner, size=min(count, len(inner)), replace=False))
