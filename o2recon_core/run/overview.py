"""scene.png: the scan from one overview camera with every completed object in place, in colour.

No GPU and no OpenGL, as `o2recon_core/figures.py`: the room is the scan's own depth, back-projected
from a spread of frames with its colours (faded, so the completions stand out), minus the
completed objects' pixels; each completed mesh is sampled into points in its own colour,
Lambert-shaded, and everything is splatted with a z-buffer. The camera looks down at 55 degrees
from the side the trajectory's first frame faces; the ceiling and the two walls nearest the camera
are cut away, as in a doll's house, so that the room's inside is seen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from PIL import Image, ImageDraw

from o2recon_core.camera import Intrinsics, backproject_depth, look_at, project
from o2recon_core.figures import label_font, splat, surface_points
from o2recon_core.fileio import atomic_path

SIZE = (1024, 768)
FRAMES = 40  # frames whose depth makes the room
POINTS_PER_FRAME = 12_000
MESH_POINTS = 60_000
ELEVATION_DEG = 55.0
WALL_M = 0.15  # how far inside the room's box a point still counts as the cut-away wall
FADE = 0.45  # the room's colours are mixed this much towards light grey
PALETTE = [(230, 90, 30), (40, 120, 220), (40, 170, 80), (200, 40, 140), (240, 190, 20), (120, 70, 200),
           (20, 180, 190), (170, 110, 40)]


def room_points(scene: Any, skip_ids: set[int], frames: int = FRAMES,
                per_frame: int = POINTS_PER_FRAME) -> tuple[np.ndarray, np.ndarray]:
    """World points and RGB colours of the scan's depth over `frames` frames spread along the
    trajectory, without the pixels of the objects in `skip_ids` (their completions replace them)."""
    rng = np.random.default_rng(0)
    ids = scene.frame_ids[::max(1, len(scene.frame_ids) // frames)][:frames]
    points, colours = [], []
    for fid in ids:
        frame = scene.rgbd(fid)
        keep = ~np.isin(frame.instance, list(skip_ids)) if skip_ids else None
        pts, vu = backproject_depth(frame.depth, frame.intrinsics, frame.pose, keep)
        if len(pts) > per_frame:
            pick = rng.choice(len(pts), per_frame, replace=False)
            pts, vu = pts[pick], vu[pick]
        points.append(pts)
        colours.append(frame.color[vu[:, 0], vu[:, 1]])
    return np.concatenate(points), np.concatenate(colours)


def overview_pose(points: np.ndarray, facing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world pose and unit direction (centre to camera) of a view that looks down at
    the room from the side opposite `facing` (a horizontal viewing direction)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    horizontal = -np.asarray(facing[:2], float)
    horizontal = horizontal / (np.linalg.norm(horizontal) or 1.0)
    el = np.radians(ELEVATION_DEG)
    direction = np.array([np.cos(el) * horizontal[0], np.cos(el) * horizontal[1], np.sin(el)])
    return look_at(center + direction * 2.5 * radius, center), direction


def fit_intrinsics(points: np.ndarray, pose: np.ndarray, size: tuple[int, int] = SIZE,
                   fill: float = 0.92) -> Intrinsics:
    """The pinhole camera at `pose` whose image the points just fill (`fill` of it, centred)."""
    cam = (points - pose[:3, 3]) @ pose[:3, :3]
    cam = cam[cam[:, 2] > 1e-3]
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    (x0, x1), (y0, y1) = np.percentile(x, [0.5, 99.5]), np.percentile(y, [0.5, 99.5])
    w, h = size
    f = fill * min(w / max(x1 - x0, 1e-6), h / max(y1 - y0, 1e-6))
    return Intrinsics(f, f, w / 2 - f * (x0 + x1) / 2, h / 2 - f * (y0 + y1) / 2, w, h)


def cutaway(points: np.ndarray, direction: np.ndarray, top: float) -> np.ndarray:
    """Points to keep: nothing above `top`, and nothing of the walls on the camera's side of the
    room's box (the floor's edge stays)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    keep = points[:, 2] <= top
    above_floor = points[:, 2] > lo[2] + 0.05
    for axis in (0, 1):
        if direction[axis] > 0.1:
            keep &= ~(above_floor & (points[:, axis] > hi[axis] - WALL_M))
        elif direction[axis] < -0.1:
            keep &= ~(above_floor & (points[:, axis] < lo[axis] + WALL_M))
    return keep


def draw_overview(scene: Any, completed: Sequence[tuple[int, str, Path]], path: Path) -> Path:
    """The PNG: the room and each (id, label, mesh) of `completed`, labelled."""
    import trimesh

    room, room_rgb = room_points(scene, {int(i) for i, _, _ in completed})
    facing = scene.poses[scene.frame_ids[0]][:3, 2]
    pose, direction = overview_pose(room, facing)
    meshes = [(i, label, trimesh.load(p, force="mesh", process=False)) for i, label, p in completed]
    floor = float(np.percentile(room[:, 2], 1))
    tallest = max([float(m.bounds[1][2]) for _, _, m in meshes] + [floor + 1.2])
    keep = cutaway(room, direction, tallest + 0.1)
    room, room_rgb = room[keep], room_rgb[keep].astype(np.float64)
    K = fit_intrinsics(room, pose)
    points = [room]
    colours = [room_rgb * (1 - FADE) + 215.0 * FADE]
    shades = [np.ones(len(room))]
    labels = []
    for n, (object_id, label, mesh_path) in enumerate(completed):
        pts, shade = surface_points(mesh_path, pose, MESH_POINTS)
        colour = PALETTE[n % len(PALETTE)]
        points.append(pts)
        colours.append(np.broadcast_to(np.asarray(colour, np.float64), (len(pts), 3)))
        shades.append(shade)
        labels.append((object_id, label, colour, pts))
    image = Image.fromarray(splat(np.concatenate(points), np.concatenate(shades), np.concatenate(colours), K, pose))
    draw = ImageDraw.Draw(image)
    font = label_font(16)
    for object_id, label, colour, pts in labels:
        top = pts[np.argmax(pts[:, 2])]
        (u, v), = project(top[None], K, pose)[0]
        text = f"{object_id} {label}"
        x, y = int(np.clip(u, 4, K.width - 120)), int(np.clip(v - 26, 4, K.height - 24))
        box = draw.textbbox((x, y), text, font=font)
        draw.rectangle([box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2], fill=(255, 255, 255), outline=colour)
        draw.text((x, y), text, fill=colour, font=font)
    draw.text((8, 6), f"{scene.name}: {len(completed)} completed object(s) in colour", fill=(0, 0, 0), font=label_font(15))
    with atomic_path(path) as tmp:
        image.quantize(colors=192).save(tmp, format="PNG", optimize=True)  # a palette PNG: a fifth the size
    return path
