"""Meshes an artist can use: floaters removed, decimated to a face budget, a textured GLB beside the PLY.

`export_mesh_products` is the one entry point (extraction, `o2recon run`, the room builder): it
takes a mesh (or a mesh file) with vertex colours and, where it has them, the `observed` /
`confidence` attributes (`mesh_attributes.py`), and writes
- the PLY: binary, vertex colours, the attributes as named vertex properties;
- with `glb`, the same mesh as a GLB next to it: a UV atlas (xatlas) whose texture is baked
  from the vertex colours (`texture_bake.py`), the attributes as `_observed` / `_confidence`.

Decimation is fast-simplification's quadric edge collapse (the library trimesh wraps); it
returns bare positions, so each new vertex takes the colour and attributes of its nearest
original vertex: quadric collapse places vertices on or next to the original surface, so that
is the surface's colour there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from o2recon_core import mesh as meshlib
from o2recon_core.errors import ConfigError
from o2recon_core.mesh_attributes import has_observation, load_mesh, mark_observed, observation_shares
from o2recon_core.texture_bake import bake_vertex_colors, uv_atlas


@dataclass(frozen=True)
class MeshProducts:
    """What `export_mesh_products` wrote, and what the mesh says about itself."""

    ply: Path
    glb: Path | None
    faces: int
    vertices: int
    observed_share: float
    completed_share: float
    bbox_min: tuple[float, float, float]  # of the mesh as written (decimation moves vertices)
    bbox_max: tuple[float, float, float]

    def to_json(self) -> dict:
        return {"ply": str(self.ply), "glb": None if self.glb is None else str(self.glb), "faces": self.faces,
                "vertices": self.vertices, "observed_share": round(self.observed_share, 4),
                "completed_share": round(self.completed_share, 4)}


def vertex_rgba(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V, 4) uint8 vertex colours; mid grey where the mesh has none."""
    if mesh.visual.kind == "vertex":
        return np.asarray(mesh.visual.vertex_colors, dtype=np.uint8)
    return np.full((len(mesh.vertices), 4), (128, 128, 128, 255), np.uint8)


def carry_vertex_data(source: trimesh.Trimesh, target: trimesh.Trimesh) -> trimesh.Trimesh:
    """`target` with the colour and vertex attributes of each vertex's nearest `source` vertex."""
    _, nearest = cKDTree(np.asarray(source.vertices)).query(np.asarray(target.vertices), workers=-1)
    out = meshlib.color_vertices(target, vertex_rgba(source)[nearest])
    for name, values in source.vertex_attributes.items():
        if name != "color" and len(values) == len(source.vertices):
            out.vertex_attributes[name] = np.asarray(values)[nearest]
    return out


def decimate(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """Quadric decimation to about `faces` faces (fast-simplification), colours and attributes
    carried over (`carry_vertex_data`); a mesh already within the budget is returned as it is."""
    from fast_simplification import simplify

    if faces < 4:
        raise ConfigError(f"a face budget needs at least 4 faces, got {faces}")
    if len(mesh.faces) <= faces:
        return mesh
    points, triangles = simplify(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64),
                                 target_count=int(faces))
    simple = trimesh.Trimesh(points, triangles, process=False)
    simple.remove_unreferenced_vertices()
    return carry_vertex_data(mesh, simple)


def textured_mesh(mesh: trimesh.Trimesh, size: int | None = None) -> trimesh.Trimesh:
    """The mesh on a UV atlas with its vertex colours baked into a texture (sRGB, as they are);
    vertex attributes follow their vertices across the atlas' seams."""
    atlas = uv_atlas(mesh.vertices, mesh.faces, size)
    rgb = vertex_rgba(mesh)[atlas.vmapping, :3]
    texture = Image.fromarray(bake_vertex_colors(atlas.uvs, atlas.faces, rgb, atlas.width, atlas.height), mode="RGB")
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=texture, metallicFactor=0.0,
                                                   roughnessFactor=1.0, doubleSided=True)
    out = trimesh.Trimesh(np.asarray(mesh.vertices)[atlas.vmapping], atlas.faces, process=False,
                          visual=trimesh.visual.TextureVisuals(uv=atlas.uvs, material=material))
    for name, values in mesh.vertex_attributes.items():
        if name != "color" and len(values) == len(mesh.vertices):
            # glTF attributes are floats or normalised integers: a float 0/1 reads back the same everywhere
            out.vertex_attributes[name] = np.asarray(values)[atlas.vmapping].astype(np.float32)
    return out


def export_mesh_products(mesh_or_path: trimesh.Trimesh | str | Path, out_ply: str | Path,
                         faces: int | None = None, glb: bool = False, drop_floaters: bool = True) -> MeshProducts:
    """Write `out_ply` (and with `glb` `out_ply` with suffix .glb): floaters removed
    (`mesh.remove_floaters`, unless `drop_floaters` is False), decimated to `faces` where given.
    A mesh without the `observed` / `confidence` attributes (a TSDF fusion, the room's
    background) is all data: it gets 1 and 1 everywhere (`mesh_attributes.mark_observed`)."""
    mesh = load_mesh(mesh_or_path) if isinstance(mesh_or_path, (str, Path)) else mesh_or_path
    if not has_observation(mesh):
        mesh = mark_observed(mesh)
    out_ply = Path(out_ply)
    if out_ply.suffix.lower() != ".ply":
        raise ConfigError(f"{out_ply}: the mesh products are written as .ply (+ .glb), not {out_ply.suffix or 'no suffix'}")
    if drop_floaters:
        mesh = meshlib.remove_floaters(mesh)
    if faces is not None:
        mesh = decimate(mesh, faces)
    meshlib.export_mesh(mesh, out_ply)
    glb_path = meshlib.export_mesh(textured_mesh(mesh), out_ply.with_suffix(".glb")) if glb else None
    shares = observation_shares(mesh)
    lo, hi = (tuple(float(v) for v in b) for b in mesh.bounds)
    return MeshProducts(out_ply, glb_path, len(mesh.faces), len(mesh.vertices), shares["observed_share"],
                        shares["completed_share"], lo, hi)

