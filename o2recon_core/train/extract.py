"""Trained field -> coloured mesh in world coordinates (`o2recon extract`).

Marching cubes over the bounding sphere's cube in normalised coordinates (the completed object
may reach beyond the box of what was seen; the field is clipped to the sphere the renderer
used). Where the object's own depth saw the surface, the field's SDF is first replaced by the
fused depth (`fusion/blend.py`: one level set, so no seam and no double surface), so the mesh
keeps what the sensor saw to the precision of fusion and the field only completes the rest.
Vertex colours come from the colour branch looking along the flipped normal (the most frontal
view a camera could have), or from the frames themselves where the fusion saw the surface. Back
to world by ``R^T x * scale + center`` (the normalisation stored in the checkpoint: the
canonical object frame's rotation R, and the trainer re-fits centre and scale to the updated
masks), floating fragments dropped, and, as in the paper, the faces that no training camera sees
removed (the mesh itself is the only occluder, so completed surfaces behind other objects stay).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from o2recon_core import mesh as meshlib
from o2recon_core.field.model import NeuSField
from o2recon_core.field.sdf import sdf_and_gradient
from o2recon_core.fusion.blend import keep_observed as keep_observed_sdf
from o2recon_core.fusion.carve import carve_seen_through
from o2recon_core.fusion.blend import vertex_observation
from o2recon_core.fusion.tsdf import fuse_views
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.train.checkpoint import load_field
from o2recon_core.train.config import apply_overrides
from o2recon_core.views import ObjectViews


#: Samples along the cube's side at most from `extract_voxel_m` (384^3 = 57M samples, ~0.2 GB per array).
MAX_RESOLUTION = 384


def grid_resolution(radius: float, scale: float, minimum: int, voxel_m: float) -> int:
    """Marching-cubes samples along the side of the cube around the sphere of `radius` (normalised;
    `scale` metres per unit): at least `minimum`, and enough for voxels of `voxel_m` metres, up to
    `MAX_RESOLUTION` unless `minimum` asks for more."""
    needed = int(np.ceil(2.0 * radius * scale / voxel_m)) + 1 if voxel_m > 0 else 0
    return max(int(minimum), min(needed, MAX_RESOLUTION))


def field_volume(field: NeuSField, grid: meshlib.Grid, radius: float, device: torch.device | str = "cpu",
                 chunk: int = 65536) -> np.ndarray:
    """The field's SDF on `grid` (normalised coordinates), clipped to the sphere of `radius`:
    exact near its surface, interpolated from every 4th sample elsewhere (`mesh.sample_near_surface`;
    the same mesh at ~8% of the field evaluations on a full-size chair)."""

    def sdf_fn(points: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(points, dtype=torch.float32, device=device)
        with torch.no_grad():
            s = torch.maximum(field.sdf_only(x), x.norm(dim=-1) - radius)
        return s.cpu().numpy()

    return meshlib.sample_near_surface(sdf_fn, grid, chunk=chunk)[0]


def field_mesh(field: NeuSField, radius: float, resolution: int, device: torch.device | str = "cpu",
               chunk: int = 65536) -> trimesh.Trimesh:
    """Zero level set of the field alone inside the sphere of `radius`, normalised coordinates, coloured."""
    grid = meshlib.make_grid((-radius,) * 3, (radius,) * 3, resolution)
    mesh = meshlib.marching_cubes_volume(field_volume(field, grid, radius, device, chunk), grid.origin,
                                         grid.voxel_size)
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
                 reporter: Reporter = QUIET, views: ObjectViews | None = None,
                 keep_observed: bool | None = None, overrides: list[str] | None = None) -> Path:
    """Write the work folder's mesh (default `work/mesh.ply`); settings default to the trained config's.

    `keep_observed` False gives the field's own level set (no fused depth), for ablations;
    `overrides` ("KEY=VALUE", as `--set`) change the trained config's settings for this extraction."""
    work = Path(work)
    trained = load_field(work, device)
    field, cfg, iteration = trained.field, trained.config, trained.iteration
    if overrides:
        apply_overrides(cfg, overrides)
    views = views if views is not None else ObjectViews.load(work)
    res = resolution or grid_resolution(cfg.renderer.radius, trained.scale, cfg.extract_resolution, cfg.extract_voxel_m)
    keep = cfg.keep_unseen if keep_unseen is None else keep_unseen
    observed = cfg.extract_observed if keep_observed is None else keep_observed
    radius = cfg.renderer.radius
    reporter.progress("extract", 0, 3, message=f"marching cubes at {res}^3 (iteration {iteration})")
    grid = meshlib.make_grid((-radius,) * 3, (radius,) * 3, res)
    sdf = field_volume(field, grid, radius, device)
    volume = fuse_views(views, cfg.fusion_voxel_m, free_space_m=cfg.fusion_free_space_m) if observed else None
    if volume is not None:
        sdf, share = keep_observed_sdf(sdf, grid, volume, trained.center, trained.scale, cfg.fusion_full_weight,
                                       rotation=trained.rotation)
        reporter.log(f"kept the fused depth in {share:.1%} of the grid (observed space)")
    if cfg.extract_carve and views.seen_through is not None:
        sdf, carved = carve_seen_through(sdf, grid, views.seen_through, trained.center, trained.scale,
                                         trained.rotation, cfg.carve_margin_m)
        reporter.log(f"carved {carved:.1%} of the grid: space {len(views.seen_through.frame_ids)} frames of "
                     "the scan saw through")
    mesh = meshlib.marching_cubes_volume(sdf, grid.origin, grid.voxel_size)
    colors = vertex_colors(field, np.asarray(mesh.vertices), device)
    reporter.progress("extract", 1, 3, message="cleaning")
    mesh = meshlib.to_world(mesh, trained.center, trained.scale, trained.rotation)
    seen = None
    if volume is not None:
        colors, seen = vertex_observation(colors, mesh.vertices, volume, cfg.fusion_full_weight)
    mesh = meshlib.keep_largest_components(meshlib.color_vertices(mesh, colors), protected=seen)
    if not keep:
        mesh = meshlib.remove_unseen_faces(mesh, views.poses, views.intrinsics)
    path = meshlib.export_mesh(mesh, out or work / "mesh.ply")
    reporter.progress("extract", 3, 3, message=f"{len(mesh.faces)} faces -> {path}")
    return path
