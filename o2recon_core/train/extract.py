"""Trained field -> coloured mesh in world coordinates (`o2recon extract`).

Marching cubes over the bounding sphere's cube in normalised coordinates (the completed object
may reach beyond the box of what was seen; the field is clipped to the sphere the renderer
used), vertex colours from the colour branch looking along the flipped normal (the most frontal
view a camera could have), back to world by ``x * scale + center`` (the normalisation stored in
the checkpoint: the trainer re-fits it to the updated masks), floating fragments
dropped, and, as in the paper, the faces that no training camera sees removed (the mesh itself
is the only occluder, so completed surfaces behind other objects stay).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from o2recon_core import mesh as meshlib
from o2recon_core.field.model import NeuSField
from o2recon_core.field.sdf import sdf_and_gradient
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.train.trainer import load_field
from o2recon_core.views import ObjectViews


def field_mesh(field: NeuSField, radius: float, resolution: int, device: torch.device | str = "cpu",
               chunk: int = 65536) -> trimesh.Trimesh:
    """Zero level set of the field inside the sphere of `radius`, normalised coordinates, coloured."""

    def sdf_fn(points: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(points, dtype=torch.float32, device=device)
        with torch.no_grad():
            s = torch.maximum(field.sdf_only(x), x.norm(dim=-1) - radius)
        return s.cpu().numpy()

    mesh = meshlib.sdf_to_mesh(sdf_fn, (-radius,) * 3, (radius,) * 3, resolution, chunk)
    return meshlib.color_vertices(mesh, vertex_colors(field, np.asarray(mesh.vertices), device, chunk))


def vertex_colors(field: NeuSField, vertices: np.ndarray, device: torch.device | str = "cpu",
                  chunk: int = 65536) -> np.ndarray:
    """Colour branch at the vertices, viewed head-on (view direction = -normal)."""
    out = []
    for start in range(0, len(vertices), chunk):
        x = torch.as_tensor(vertices[start:start + chunk], dtype=torch.float32, device=device)
        _, feat, grad = sdf_and_gradient(field.sdf, x, field.gradient_method, False, field.fd_eps)
        feat, grad = feat.detach(), grad.detach()
        with torch.no_grad():
            out.append(field.color(x, -torch.nn.functional.normalize(grad, dim=-1), grad, feat).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def extract_mesh(work: Path, out: Path | None = None, resolution: int | None = None,
                 keep_unseen: bool | None = None, device: torch.device | str = "cpu",
                 reporter: Reporter = QUIET, views: ObjectViews | None = None) -> Path:
    """Write the work folder's mesh (default `work/mesh.ply`); settings default to the trained config's."""
    work = Path(work)
    trained = load_field(work, device)
    field, cfg, iteration = trained.field, trained.config, trained.iteration
    views = views if views is not None else ObjectViews.load(work)
    res = resolution or cfg.extract_resolution
    keep = cfg.keep_unseen if keep_unseen is None else keep_unseen
    reporter.progress("extract", 0, 3, message=f"marching cubes at {res}^3 (iteration {iteration})")
    mesh = field_mesh(field, cfg.renderer.radius, res, device)
    reporter.progress("extract", 1, 3, message="cleaning")
    mesh = meshlib.keep_largest_components(meshlib.to_world(mesh, trained.center, trained.scale))
    if not keep:
        mesh = meshlib.remove_unseen_faces(mesh, views.poses, views.intrinsics)
    path = meshlib.export_mesh(mesh, out or work / "mesh.ply")
    reporter.progress("extract", 3, 3, message=f"{len(mesh.faces)} faces -> {path}")
    return path
