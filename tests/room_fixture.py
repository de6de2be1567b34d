"""Small rooms in the shape `o2recon room` writes (docs/blender.md, the room contract of issue 24).

A floor grid (4 m x 4 m at z = 0, filled under the objects, as the room's background fills
every footprint) and boxes standing on it, written as binary PLYs with `observed` and
`confidence` vertex properties, and a room.json listing them. No bpy, no torch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

FLOOR_SIZE, FLOOR_CELLS = 4.0, 40


def floor_grid(hole: tuple[np.ndarray, np.ndarray] | None = None) -> trimesh.Trimesh:
    """The floor as a grid of 10 cm cells centred on (1, 1, 0); `hole` (xy min, xy max) drops
    the cells whose centre lies inside, the hole a background without filling would have."""
    n = FLOOR_CELLS
    xs = np.linspace(1.0 - FLOOR_SIZE / 2, 1.0 + FLOOR_SIZE / 2, n + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    if hole is not None:
        centres = vertices[faces].mean(axis=1)[:, :2]
        faces = faces[~np.all((centres > hole[0]) & (centres < hole[1]), axis=1)]
    return trimesh.Trimesh(vertices, faces, process=False)


def standing_box(extents: tuple[float, float, float], xy: tuple[float, float]) -> trimesh.Trimesh:
    """A box standing on the floor at `xy`, subdivided so it has vertices inside its faces."""
    box = trimesh.creation.box(extents=extents).subdivide().subdivide()
    box.apply_translation([xy[0], xy[1], extents[2] / 2])
    return box


def write_mesh_ply(path: Path, mesh: trimesh.Trimesh, rgb: tuple[int, int, int],
                   observed: np.ndarray | None = None, confidence: np.ndarray | None = None) -> None:
    """A binary PLY with sRGB vertex colours and the `observed` (uchar) and `confidence` (float)
    vertex properties (left out when `observed` is None, as in a PLY from before them)."""
    mesh = mesh.copy()
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    if observed is not None:
        mesh.vertex_attributes["observed"] = observed.astype(np.uint8)
        mesh.vertex_attributes["confidence"] = (confidence if confidence is not None
                                                else np.ones(len(mesh.vertices))).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(mesh.export(file_type="ply", include_attributes=observed is not None))


def _entry(name: str, ply: str, mesh: trimesh.Trimesh) -> dict:
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    return {"name": name, "ply": ply, "glb": None, "faces": len(mesh.faces), "bbox_min": lo.tolist(),
            "bbox_max": hi.tolist(), "center": ((lo + hi) / 2).tolist()}


def write_room(folder: Path, background: trimesh.Trimesh, objects: list[dict], scene: str = "scan") -> Path:
    """room.json, background.ply and objects/<id>-<label>.ply in `folder`; each object is a dict
    with id, label, source (completed|tsdf), mesh, and optionally observed, confidence (arrays)."""
    write_mesh_ply(folder / "background.ply", background, (150, 140, 120), np.ones(len(background.vertices)))
    meshes = [{**_entry("background", "background.ply", background), "kind": "background"}]
    for o in objects:
        name = f"{o['id']}-{o['label']}"
        observed = o.get("observed", np.ones(len(o["mesh"].vertices)))
        write_mesh_ply(folder / "objects" / f"{name}.ply", o["mesh"], (200, 100, 50), observed, o.get("confidence"))
        meshes.append({**_entry(name, f"objects/{name}.ply", o["mesh"]), "kind": "object", "id": o["id"],
                       "label": o["label"], "source": o["source"], "observed_share": float(np.mean(observed)),
                       "completed_share": 1.0 - float(np.mean(observed))})
    room = {"version": 1, "scene": scene, "up": [0, 0, 1], "floor": {"normal": [0, 0, 1], "offset": 0.0},
            "meshes": meshes}
    (folder / "room.json").write_text(json.dumps(room, indent=1))
    return folder
