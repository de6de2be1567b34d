"""Trained field -> coloured mesh in world coordinates (`o2recon extract`).

Marching cubes runs over a world grid on the cube around the renderer's bounding sphere (the
completed object may reach beyond the box of what was seen; the field is clipped to that
sphere), its samples mapped into the field's normalised frame (``x = R (x_world - center) /
scale``, the checkpoint's normalisation). Where the object's own depth saw the surface, the
field's SDF is first replaced by the fused depth (`fusion/blend.py`: one level set, so no seam
and no double surface), so the mesh keeps what the sensor saw and the field only completes the
rest. The grid's nodes are the fusion's own voxels (`extraction_voxel`): resampled between them,
thin parts the fusion holds, such as 2 cm shelf boards, were eroded by the interpolation, and
the mesh fell below TSDF fusion's on the seen surface. The fused surface's vertices are then
smoothed (`mesh.smooth_vertices`: Taubin's steps, the completed vertices and a snapped box's
faces pinned), so the sensor's noise does not turn their normals. Vertex colours come from the
colour branch looking along the flipped normal (the most frontal view a camera could have), or from
the frames themselves where the fusion saw the surface. Floating fragments are dropped and, as
in the paper, the faces that no training camera sees removed (the mesh itself is the only
occluder, so completed surfaces behind other objects stay). Each vertex then says whether a
camera saw it (`mesh.observed_vertices`, `mesh_attributes.py`), and the mesh goes out through
`mesh_products.py` (floaters, an optional face budget and textured GLB).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
import trimesh

from o2recon_core import mesh as meshlib
from o2recon_core.config import Config, apply_overrides
from o2recon_core.contract import MESH_PLY
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.field.model import NeuSField
from o2recon_core.field.sdf import sdf_and_gradient
from o2recon_core.mesh_attributes import label_observation
from o2recon_core.mesh_products import export_mesh_products
from o2recon_core.fusion.blend import keep_observed as keep_observed_sdf
from o2recon_core.fusion.blend import snap_to_solid
from o2recon_core.fusion.carve import carve_seen_through
from o2recon_core.fusion.blend import vertex_observation
from o2recon_core.fileio import write_json
from o2recon_core.fusion.tsdf import DEFAULT_TRUNCATION_VOXELS, TSDFVolume, fuse_views
from o2recon_core.objects import object_sightings
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.scan import open_scene
from o2recon_core.train.checkpoint import TrainedField, load_field
from o2recon_core.views import ObjectViews
from o2recon_core.workfolder import claim_work_folder


#: Samples along the cube's side at most from `extract.voxel_m` (384^3 = 57M samples, ~0.2 GB per array).
MAX_RESOLUTION = 384


def extraction_voxel(side_m: float, minimum: int, voxel_m: float, lattice_m: float | None = None) -> float:
    """Voxel (metres) of the extraction grid over a cube of `side_m`: `voxel_m`, finer where that
    gives fewer than `minimum` samples along the side, coarser where it gives more than
    `MAX_RESOLUTION` (unless `minimum` asks for more). With the fusion's voxel `lattice_m`, the
    nearest whole fraction of it within the cap instead, so that every fused voxel is a sample:
    resampled between the fusion's nodes, a 2 cm shelf board on a 1 cm lattice is eroded away."""
    cap = max(int(minimum), MAX_RESOLUTION)
    voxel = min(voxel_m if voxel_m > 0 else np.inf, side_m / (int(minimum) - 1))
    voxel = max(voxel, side_m / (cap - 1))
    if lattice_m:
        for k in range(max(1, round(lattice_m / voxel)), 0, -1):
            if np.ceil(side_m / (lattice_m / k) - 1e-9) + 1 <= cap:
                return lattice_m / k
    return voxel


def extraction_grid(center: np.ndarray, half_m: float, voxel_m: float, lattice: meshlib.Grid | None = None) -> meshlib.Grid:
    """World grid of `voxel_m` voxels over the cube of half side `half_m` around `center`; its
    nodes include the `lattice`'s (the fusion's grid) where `voxel_m` divides the lattice's voxel."""
    lo, hi = np.asarray(center, dtype=np.float64) - half_m, np.asarray(center, dtype=np.float64) + half_m
    if lattice is not None and np.isclose(lattice.voxel_size / voxel_m, round(lattice.voxel_size / voxel_m)):
        lo = lattice.origin + np.floor((lo - lattice.origin) / voxel_m + 1e-9) * voxel_m
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel_m - 1e-9).astype(int) + 1)
    return meshlib.Grid(lo, float(voxel_m), shape)  # type: ignore[arg-type]


def object_grid(trained: TrainedField, cfg: Config, volume: TSDFVolume | None,
                resolution: int | None = None) -> meshlib.Grid:
    """A trained object's extraction grid (world): `resolution` samples along the bounding
    sphere's cube where given, else `cfg`'s voxel and minimum on the fusion's lattice (`volume`)."""
    half = cfg.renderer.radius * trained.scale
    if resolution:
        voxel = 2.0 * half / (resolution - 1)
    else:
        voxel = extraction_voxel(2.0 * half, cfg.extract.resolution, cfg.extract.voxel_m,
                                 volume.grid.voxel_size if volume is not None else None)
    return extraction_grid(trained.center, half, voxel, volume.grid if volume is not None else None)


def to_normalised(points_world: np.ndarray, trained: TrainedField) -> np.ndarray:
    """World points in the frame the field was trained in (``x = R (x_world - center) / scale``)."""
    return (np.asarray(points_world, dtype=np.float64) - trained.center) @ trained.rotation.T / trained.scale


def field_volume(trained: TrainedField, grid: meshlib.Grid, device: torch.device | str = "cpu",
                 chunk: int = 65536) -> np.ndarray:
    """The field's SDF in metres on a world `grid`, clipped to the renderer's bounding sphere:
    exact near its surface, interpolated from every 4th sample elsewhere (`mesh.sample_near_surface`;
    the same mesh at ~8% of the field evaluations on a full-size chair)."""
    radius, scale = trained.config.renderer.radius, trained.scale

    def sdf_fn(points: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(to_normalised(points, trained), dtype=torch.float32, device=device)
        with torch.no_grad():
            s = torch.maximum(trained.field.sdf_only(x), x.norm(dim=-1) - radius)
        return s.cpu().numpy() * scale

    return meshlib.sample_near_surface(sdf_fn, grid, chunk=chunk)[0]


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


def _flatten_seen(mesh: trimesh.Trimesh, seen: np.ndarray, views: ObjectViews, cfg: Config,
                  work: Path, reporter: Reporter) -> trimesh.Trimesh:
    """The mesh with its fused-surface vertices on the confident visible planes (`priors/flatten.py`),
    reported under `flatten` in `WORK/priors/priors.json`."""
    from o2recon_core.priors.flatten import flatten_on_planes, surface_normals
    from o2recon_core.priors.planes import canonical_cloud, detect_planes
    from o2recon_core.train.prior_terms import PRIORS_DIR, plane_settings

    settings = plane_settings(cfg)
    planes = detect_planes(canonical_cloud(views, seed=cfg.seed), settings)
    done = flatten_on_planes(mesh.vertices, surface_normals(mesh.vertices), seen, planes, views.center, views.rotation,
                             settings.tolerance_m, settings.angle_deg)
    confident = sum(p.confident for p in planes)
    report = {"status": "on" if done.moved else "off: no seen vertex on a confident plane",
              "confident_planes": int(confident), **done.to_json()}
    path = work / PRIORS_DIR / "priors.json"
    write_json(path, {**(json.loads(path.read_text()) if path.is_file() else {}), "flatten": report})
    reporter.log(f"flattened {done.moved} seen vertices onto {done.planes_used} of {confident} confident planes "
                 f"(mean shift {done.mean_shift_m * 100:.2f} cm)")
    out = mesh.copy()
    out.vertices = done.vertices
    return out


#: The solids whose faces the seen surface snaps to (`extract.snap_seen_m`): the box's faces are
#: where the fused surface's are (`solid_box.face_extent`); the chair's and the shelf's parts have
#: fixed sizes and are placed to a centimetre or two, and snapping to them moved seen legs and
#: boards off the sensor's (recall@2cm against gt/visible 0.910 -> 0.854 on one bookshelf).
SNAPPED_SOLIDS = ("solid box",)


def _confident_solid(work: Path) -> tuple[str, Any] | None:
    """The confident solid training found (`solid_box`, `chair`, `shelf`, `sofa` or `turned` in `WORK/priors/priors.json`,
    canonical metres about the trained normalisation's centre) and its name; None if none."""
    from o2recon_core.priors.chair import Chair
    from o2recon_core.priors.shelf import Shelf
    from o2recon_core.priors.sofa import Sofa
    from o2recon_core.priors.solid_box import SolidBox
    from o2recon_core.priors.turned import Turned
    from o2recon_core.train.prior_terms import PRIORS_DIR

    path = work / PRIORS_DIR / "priors.json"
    report = json.loads(path.read_text()) if path.is_file() else {}
    for name, key, kind in (("solid box", "solid_box", SolidBox), ("chair", "chair", Chair), ("shelf", "shelf", Shelf),
                            ("sofa", "sofa", Sofa), ("turned solid", "turned", Turned)):
        if report.get(key, {}).get("status") == "on":
            return name, kind.from_json(report[key])
    return None


def _solid_faces(mesh: trimesh.Trimesh, found: tuple[str, Any] | None, trained: TrainedField, margin_m: float,
                 reporter: Reporter) -> np.ndarray | None:
    """(F,) bool: the faces the confident solid `found` (`_confident_solid`) vouches for (inside
    it or within `margin_m` outside); None when there is no such solid or no margin. Those faces
    stay even where no training camera sees them: the far side of a cabinet is the box's, not the
    field's guess (docs/reconstruction.md)."""
    if found is None or margin_m <= 0 or len(mesh.faces) == 0:
        return None
    name, solid = found
    centres = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].mean(axis=1)
    canonical = (centres - trained.center) @ trained.rotation.T
    spare = solid.sdf(canonical) <= margin_m
    reporter.log(f"{name}: {spare.mean():.0%} of the faces lie on or in it and stay, seen or not")
    return spare


def _on_snapped_faces(vertices: np.ndarray, found: tuple[str, Any] | None, trained: TrainedField,
                      band_m: float) -> np.ndarray:
    """(V,) bool: the world `vertices` within `band_m` of the faces of the confident solid `found`
    where the seen surface snaps to it (`SNAPPED_SOLIDS`). They are the solid's, flat already;
    smoothing them rounded a cabinet's edges and moved its completion against gt/visible past the
    fidelity bound (synth-001/1: 0.51 cm against TSDF's 0.31 + 0.2)."""
    if found is None or band_m <= 0 or found[0] not in SNAPPED_SOLIDS:
        return np.zeros(len(vertices), bool)
    canonical = (np.asarray(vertices, dtype=np.float64) - trained.center) @ trained.rotation.T
    return np.abs(found[1].sdf(canonical)) < band_m


#: Farther than this outside a solid's bounding box, its SDF on the extraction grid is the
#: distance to that box: a lower bound of the right sign, and marching cubes reads values only
#: at the surface. A sofa's eight parts over its 367^3 grid took 40 s otherwise (metres).
SOLID_SDF_BAND_M = 0.2


def _solid_sdf(grid: meshlib.Grid, found: tuple[str, Any] | None, trained: TrainedField, field: Callable[[], np.ndarray],
               chunk: int = 1 << 20) -> tuple[str, np.ndarray] | None:
    """The confident solid `found`'s name and signed distance (metres) on the world `grid`, to stand in
    for the field's (`field()`, computed only where needed); None without one. Beyond an open
    face of a box (its back, seen from the front: only a lower bound) the field may still add
    to it (the union). The field, taught by masks, left a skirt between a chair's legs and
    ripples on a cabinet's unseen sides (docs/reconstruction.md)."""
    if found is None:
        return None
    name, solid = found
    from o2recon_core.priors.solid_box import beyond_open_faces, box_sdf

    out = np.empty(grid.size, np.float32)
    beyond = np.zeros(grid.size, bool)
    for start in range(0, grid.size, chunk):
        canonical = (grid.points(start, start + chunk) - trained.center) @ trained.rotation.T
        bound = box_sdf(canonical @ np.asarray(solid.axes).T, solid.lo, solid.hi)
        near = bound < SOLID_SDF_BAND_M
        bound[near] = solid.sdf(canonical[near])
        out[start:start + chunk] = bound
        beyond[start:start + chunk] = beyond_open_faces(solid, canonical)
    if beyond.any():
        f = np.asarray(field(), dtype=np.float32).reshape(-1)
        out[beyond] = np.minimum(out[beyond], f[beyond])
    return name, out.reshape(grid.shape)


def extract_mesh(work: Path, out: Path | None = None, resolution: int | None = None,
                 keep_unseen: bool | None = None, device: torch.device | str = "cpu",
                 reporter: Reporter = QUIET, views: ObjectViews | None = None,
                 keep_observed: bool | None = None, overrides: list[str] | None = None,
                 faces: int | None = None, glb: bool = False) -> Path:
    """Write the work folder's mesh (default `work/mesh.ply`); settings default to the trained config's.

    A PLY goes through `mesh_products.export_mesh_products`: floaters dropped, decimated to
    `faces` where given, and with `glb` a textured GLB beside it; every vertex carries the
    `observed` / `confidence` attributes (`mesh_attributes.py`). `keep_observed` False gives the field's own level set (no fused depth), for ablations;
    `overrides` ("KEY=VALUE", as `--set`) change the trained config's settings for this extraction.
    A mesh written into the work folder claims it (`workfolder.claim_work_folder`)."""
    work = Path(work)
    out = Path(out) if out is not None else work / MESH_PLY
    inside = out.parent.resolve().is_relative_to(work.resolve())  # not the file: it may be a link
    with claim_work_folder(work) if inside else contextlib.nullcontext():
        return _extract_mesh(work, out, resolution, keep_unseen, device, reporter, views, keep_observed, overrides,
                             faces, glb)


def _extract_mesh(work: Path, out: Path, resolution: int | None, keep_unseen: bool | None,
                  device: torch.device | str, reporter: Reporter, views: ObjectViews | None,
                  keep_observed: bool | None, overrides: list[str] | None, faces: int | None, glb: bool) -> Path:
    if (faces is not None or glb) and out.suffix.lower() != ".ply":
        raise ConfigError(f"{out}: --faces and --glb make a .ply (and a .glb beside it), not {out.suffix or 'no suffix'}")
    views = views if views is not None else ObjectViews.load(work)
    trained = load_field(work, device, views)
    field, cfg, iteration = trained.field, trained.config, trained.iteration
    if overrides:
        apply_overrides(cfg, overrides)
        cfg.validate()
    keep = cfg.extract.keep_unseen if keep_unseen is None else keep_unseen
    observed = cfg.extract.observed if keep_observed is None else keep_observed
    volume = fuse_views(views, cfg.fusion.voxel_m, free_space_m=cfg.fusion.free_space_m) if observed else None
    grid = object_grid(trained, cfg, volume, resolution)
    reporter.progress("extract", 0, 3, message=f"marching cubes at {'x'.join(map(str, grid.shape))}, "
                                               f"{grid.voxel_size * 100:.2f} cm voxels (iteration {iteration})")
    found = _confident_solid(work)  # priors.json, read once for the SDF, the snap and the faces it spares
    solid = _solid_sdf(grid, found, trained, lambda: field_volume(trained, grid, device)) if cfg.extract.solid_sdf else None
    if solid is not None:
        reporter.log(f"{solid[0]}: its SDF stands in for the field's; the fused depth keeps what was seen")
    sdf = field_volume(trained, grid, device) if solid is None else solid[1]
    if volume is not None:
        sdf, share = keep_observed_sdf(sdf, grid, volume, cfg.fusion.full_weight)
        reporter.log(f"kept the fused depth in {share:.1%} of the grid (observed space)")
        if solid is not None and solid[0] in SNAPPED_SOLIDS and cfg.extract.snap_seen_m > 0:
            sdf, snapped = snap_to_solid(sdf, solid[1], cfg.extract.snap_seen_m)
            reporter.log(f"{solid[0]}: {snapped:.2%} of the grid snapped to its faces, where the fused surface "
                         f"lies within {cfg.extract.snap_seen_m * 100:.1f} cm of them")
    if cfg.extract.carve and views.seen_through is not None:
        sdf, carved = carve_seen_through(sdf, grid, views.seen_through, cfg.extract.carve_margin_m)
        reporter.log(f"carved {carved:.1%} of the grid: space {len(views.seen_through.frame_ids)} frames of "
                     "the scan saw through")
    mesh = meshlib.marching_cubes_volume(sdf, grid.origin, grid.voxel_size)
    del sdf  # a sofa's grid is 0.2 GB a volume; the colour pass below needs its own working memory
    colors = vertex_colors(field, to_normalised(mesh.vertices, trained), device)
    reporter.progress("extract", 1, 3, message="cleaning")
    seen = None
    if volume is not None:
        colors, seen = vertex_observation(colors, mesh.vertices, volume, cfg.fusion.full_weight)
        if cfg.priors.flatten_seen:
            mesh = _flatten_seen(mesh, seen, views, cfg, work, reporter)
        if cfg.extract.smooth_seen_iterations > 0:
            snapped_to = found if solid is not None else None  # no solid SDF on the grid: nothing snapped
            movable = seen & ~_on_snapped_faces(mesh.vertices, snapped_to, trained, cfg.extract.snap_seen_m)
            mesh = meshlib.smooth_vertices(mesh, movable, cfg.extract.smooth_seen_iterations)
            reporter.log(f"smoothed {int(movable.sum())} of the {int(seen.sum())} fused-surface vertices "
                         f"({cfg.extract.smooth_seen_iterations} Taubin steps; the completed ones and those "
                         "on a snapped solid's faces pinned)")
    mesh = meshlib.keep_largest_components(meshlib.color_vertices(mesh, colors), protected=seen)
    if not keep:
        spare = _solid_faces(mesh, found, trained, cfg.extract.box_unseen_m, reporter)
        mesh = meshlib.remove_unseen_faces(mesh, views.poses, views.intrinsics, spare=spare)
    mesh = label_observation(mesh, meshlib.observed_vertices(mesh, sightings(views, cfg, reporter), views.intrinsics,
                                                             observed_band_m(cfg)))
    if out.suffix.lower() == ".ply":
        products = export_mesh_products(mesh, out, faces, glb)
        path, faces_out = products.ply, products.faces
        shares = f"; {products.observed_share:.0%} observed, {products.completed_share:.0%} completed"
    else:
        path, faces_out, shares = meshlib.export_mesh(mesh, out), len(mesh.faces), ""
    reporter.progress("extract", 3, 3, message=f"{faces_out} faces -> {path}{shares}")
    return path


def sightings(views: ObjectViews, cfg: Config, reporter: Reporter = QUIET
              ) -> Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(pose, mask, depth) of every frame of the scan that shows the object
    (`objects.object_sightings`); the views' own frames where the scan is no longer there."""
    try:
        scene = open_scene(views.scene_path)
    except O2ReconError as exc:
        reporter.log(f"observed vertices from the {len(views.frame_ids)} training views only: {exc}")
        return zip(views.poses, views.visible_masks, views.depths)
    return object_sightings(scene, views.object_id, cfg.selection)


def observed_band_m(cfg: Config) -> float:
    """How far (metres) the sensor's depth may lie from a vertex that counts as seen: half the
    object's fusion truncation, the band in which extraction keeps the fused surface outright."""
    return 0.5 * DEFAULT_TRUNCATION_VOXELS * cfg.fusion.voxel_m
