"""A picture of a built room: its meshes from `run/overview.py`'s camera, in their own colours.

Triangles are rasterised exactly (`mesh.rasterize_first_hits`, the z-buffer extraction uses to
find what the cameras see), each face in its vertices' mean colour, Lambert-shaded for a light
at the camera; the walls nearest the camera and anything above the tallest object are cut away,
as in `scene.png`. `moved` shifts named meshes first, which shows what rearranging reveals.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw

from o2recon_core.figures import label_font
from o2recon_core.camera import project
from o2recon_core.fileio import atomic_path
from o2recon_core.mesh import rasterize_first_hits
from o2recon_core.room.build import ROOM_JSON
from o2recon_core.run.overview import SIZE, cutaway, fit_intrinsics, overview_pose

BACKDROP = (250, 250, 250)


def load_room_meshes(room: Path, moved: dict[str, np.ndarray] | None = None) -> list[tuple[dict, trimesh.Trimesh]]:
    """(room.json entry, mesh) per mesh of ROOM, the `moved` ones shifted by their offset."""
    meta = json.loads((room / ROOM_JSON).read_text())
    out = []
    for entry in meta["meshes"]:
        mesh = trimesh.load(room / entry["ply"], force="mesh", process=False)
        if moved and entry["name"] in moved:
            mesh.apply_translation(np.asarray(moved[entry["name"]], np.float64))
        out.append((entry, mesh))
    return out


def draw_room(room: str | Path, path: str | Path, moved: dict[str, np.ndarray] | None = None,
              facing: np.ndarray | None = None, title: str | None = None, size: tuple[int, int] = SIZE) -> Path:
    """The PNG of ROOM from above one side (opposite the horizontal direction `facing`, by default
    the room's longer axis seen from its front), labelled with the objects' names."""
    room, path = Path(room), Path(path)
    meshes = load_room_meshes(room, moved)
    background = next(m for e, m in meshes if e["kind"] == "background")
    vertices = np.asarray(background.vertices)
    pose, direction = overview_pose(vertices, np.array([0.0, 1.0, 0.0]) if facing is None else facing)
    tallest = max([float(m.bounds[1][2]) for e, m in meshes if e["kind"] == "object"] + [1.2])
    allv, allf, colours, offset = [], [], [], 0
    for entry, mesh in meshes:
        faces = np.asarray(mesh.faces)
        keep = cutaway(mesh.triangles_center, direction, tallest + 0.1) if entry["kind"] == "background" \
            else np.ones(len(faces), bool)
        allv.append(np.asarray(mesh.vertices))
        allf.append(faces[keep] + offset)
        rgb = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64)
        colours.append(rgb[faces[keep]].mean(axis=1))
        offset += len(mesh.vertices)
    V, F, C = np.concatenate(allv), np.concatenate(allf), np.concatenate(colours)
    K = fit_intrinsics(V[F].reshape(-1, 3), pose, size)
    _, face = rasterize_first_hits(V, F, K, pose, stride=1)
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    to_cam = pose[:3, 3] - V[F].mean(axis=1)
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs(np.sum(normals * to_cam, axis=1))
    image = np.full((K.height, K.width, 3), BACKDROP, np.uint8)
    hit = face >= 0
    image[hit] = np.clip(C[face[hit]] * shade[face[hit], None], 0, 255).astype(np.uint8)
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    font = label_font(15)
    for entry, mesh in meshes:
        if entry["kind"] != "object":
            continue
        top = np.asarray(mesh.bounds).mean(axis=0)
        top[2] = mesh.bounds[1][2]
        (u, v), = project(top[None], K, pose)[0]
        text = f"{entry['name']} ({entry['source']})"
        x, y = int(np.clip(u - 30, 4, K.width - 160)), int(np.clip(v - 22, 4, K.height - 22))
        box = draw.textbbox((x, y), text, font=font)
        draw.rectangle([box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1], fill=(255, 255, 255))
        draw.text((x, y), text, fill=(20, 20, 20), font=font)
    if title:
        draw.text((8, 6), title, fill=(0, 0, 0), font=label_font(15))
    with atomic_path(path) as tmp:
        picture.quantize(colors=192).save(tmp, format="PNG", optimize=True)  # a palette PNG, as scene.png
    return path
