"""Typed settings of the reconstruction stage: the field, renderer, rays, losses, priors,
schedule, semantic step and mesh extraction, each config next to the component it builds
(`FieldConfig.build()` -> `NeuSField`, ...).

The whole run's tree, its presets and `--set key=value` are `o2recon_core/config.py`'s; the
ranges these sections need are `TRAIN_RULES`, which the tree's `validate` checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as _field
from typing import Any, Literal

from o2recon_core.errors import ConfigError
from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.encoding import PositionalEncoding
from o2recon_core.field.grid import FeatureGrid
from o2recon_core.field.model import NeuSField, SingleVariance
from o2recon_core.field.sdf import CascadedSDF, PlainSDF
from o2recon_core.render import NeuSRenderer


@dataclass
class SDFConfig:
    cascade: bool = True  # False: the ablation's single MLP
    coarse_freqs: int = 3  # 0.5x NeuS's 6 bands
    # the cascade's fine block reads a 6-band encoding (the paper: no detail under ~1/5 of the
    # object's radius) or a multi-resolution feature grid (field/grid.py)
    fine: Literal["mlp", "grid"] = "mlp"
    fine_freqs: int = 6
    grid_levels: int = 6
    grid_min_res: int = 16  # vertices per axis over [-1, 1]; 128: ~1 cm cells on a 60 cm-radius chair
    grid_max_res: int = 128
    grid_features: int = 2  # per level; the default grid is 5.9 M parameters (23 MB)
    hidden: int = 64
    coarse_layers: int = 4
    coarse_skip: tuple[int, ...] = (3,)
    fine_layers: int = 2
    feature_dims: int = 64
    init_radius: float = 0.5
    weight_norm: bool = True
    # the single MLP; NeuS's own is 6 bands, 8 x 256 (~16x the cascade's cost per point)
    plain_freqs: int = 6
    plain_hidden: int = 256
    plain_layers: int = 8
    plain_skip: tuple[int, ...] = (4,)


@dataclass
class FieldConfig:
    sdf: SDFConfig = _field(default_factory=SDFConfig)
    color_hidden: int = 64
    color_layers: int = 2
    view_freqs: int = 4
    variance_init: float = 0.3
    gradient: Literal["autograd", "finite_difference"] = "autograd"
    fd_eps: float = 5e-3  # finite-difference step (normalised units)
    grid_lr_scale: float = 10.0  # the feature grid's learning rate relative to the schedule's

    def build(self) -> NeuSField:
        s = self.sdf
        if s.cascade:
            fine = (FeatureGrid(s.grid_levels, s.grid_min_res, s.grid_max_res, s.grid_features) if s.fine == "grid"
                    else PositionalEncoding(s.fine_freqs))
            sdf = CascadedSDF(s.coarse_freqs, fine, s.hidden, s.coarse_layers, tuple(s.coarse_skip),
                              s.fine_layers, s.feature_dims, s.init_radius, s.weight_norm)
        elif s.fine == "grid":
            raise ConfigError("field.sdf.fine=grid is the cascade's fine block; it needs field.sdf.cascade=true")
        else:
            sdf = PlainSDF(s.plain_freqs, s.plain_hidden, s.plain_layers, tuple(s.plain_skip), s.feature_dims,
                           s.init_radius, s.weight_norm)
        color = ColorNetwork(s.feature_dims, self.color_hidden, self.color_layers, self.view_freqs, s.weight_norm)
        return NeuSField(sdf, color, SingleVariance(self.variance_init), self.gradient, self.fd_eps)


@dataclass
class RendererConfig:
    n_samples: int = 64
    n_importance: int = 64
    up_sample_steps: int = 4
    n_depth_samples: int = 0  # depth-guided samples where the object's own depth is observed
    depth_band: float = 0.1
    radius: float = 1.0

    def build(self, perturb: bool = True) -> NeuSRenderer:
        return NeuSRenderer(self.n_samples, self.n_importance, self.up_sample_steps, self.n_depth_samples,
                            self.depth_band, self.radius, perturb)


@dataclass
class RayConfig:
    rays_per_iter: int = 512  # from one image
    mask_fraction: float = 0.5  # share drawn inside the updated mask; the rest uniform


@dataclass
class LossConfig:
    color: float = 1.0
    silhouette: float = 5.0
    eikonal: float = 0.1
    depth: float = 1.0
    sdf: float = 1.0
    free_space: float = 1.0
    normal: float = 1.0
    normal_warmup: int = 20000  # linear ramp of the normal weight (the release's; the paper has none)
    # without --normal-model the normal term's targets are normals from the sensor depth (and the
    # in-painting's level-range depth); the paper predicts them from the in-painted colour (SNU).
    # False: without a normal model there is no normal term
    depth_normals: bool = True
    truncation: float = 0.16  # normalised units
    free_space_all_rays: bool = True  # free space in front of every observed depth, not only the object's
    # observed-space SDF targets: the fused TSDF of the visible masks at every sample (train/observed.py);
    # not in the paper (0 = off)
    observed_sdf: float = 0.0
    # shape priors for what nobody saw (o2recon_core/priors/; settings under `priors`), not in the paper:
    # a confident vertical mirror plane's SDF and colour symmetry, and support on the floor (0 = off).
    # Off by default until the fidelity ablation shows they pay (docs/reconstruction.md, "Priors");
    # the ablation ran them at 1.0 / 0.5 / 1.0
    symmetry: float = 0.0
    symmetry_color: float = 0.0
    support: float = 0.0
    # axis-aligned normals in unseen space where the seen part is axis-aligned (priors/axes.py),
    # and the seen surface and free space mirrored across a confident plane as SDF targets in
    # unseen space (priors/mirrored.py); each x its evidence's confidence (0 = off). Off: at 0.1
    # and 0.2 both cost the seed-0 cabinet F@5cm (docs/reconstruction.md, "Axis-aligned normals")
    axis_normals: float = 0.0
    mirrored: float = 0.0
    # the solid box (priors/solid_box.py): where the seen part is the corner of one axis-aligned
    # solid that explains the in-painted masks, the box's signed distance as targets in unseen
    # space, x its confidence (0 = off). On: the fidelity suite's three cabinets, F@5cm
    # 0.623 -> 0.884 (docs/reconstruction.md, "Solid box"); off by its evidence on chairs and shelves
    solid_box: float = 1.0
    # the chair template (priors/chair.py): where an object labelled a chair shows an upright board
    # on top and the box is not confident, a seat on four legs fitted to the masks, as SDF targets
    # in unseen space, x its confidence (0 = off)
    chair: float = 1.0
    # the shelf unit (priors/shelf.py): where an object labelled a shelf shows the top of an open
    # carcass and the box is not confident, side panels, back and boards at the seen pitch down to
    # the floor, as SDF targets in unseen space, x its confidence (0 = off)
    shelf: float = 1.0
    # the upholstered seat (priors/sofa.py): where an object labelled a sofa or an armchair shows a
    # seat below a back and the box and the chair are not confident, a base, arms, a back and legs
    # fitted to the seen surface and the masks, as SDF targets in unseen space, x its confidence (0 = off)
    sofa: float = 1.0
    # the turned solid (priors/turned.py): where the seen part is round about a vertical axis (a
    # pouf, a round ottoman, a lamp's base) and no box-made template is confident, the seen profile
    # turned round, as SDF targets in unseen space, x its confidence (0 = off)
    turned: float = 1.0


@dataclass
class PriorConfig:
    """How the priors find their evidence (their weights are `loss.symmetry*`, `loss.support`)."""

    symmetry_min_confidence: float = 0.85  # share of reflected points the views allow
    symmetry_min_support: float = 0.3  # share landing on a visible point (both halves seen)
    symmetry_tolerance_m: float = 0.03  # "lands on a visible point"
    symmetry_color_tolerance: float = 0.08  # median per-channel L1 of supported pairs' colours
    symmetry_samples: int = 512  # point pairs per iteration, half near the visible surface
    symmetry_noise: float = 0.03  # spread of those around the visible points (normalised units)
    support_max_gap_m: float = 0.35  # a visible bottom higher above the floor stands only where the masks reach it
    support_samples: int = 1024  # candidate points per iteration, contact and below the floor each
    # planes (priors/planes.py): the visible faces continued into the hidden pixels as depth and
    # normal targets, weighted by each plane's confidence x `planes_weight`; off for an object
    # with no confident plane, or none with the object behind it. On: +0.05 F@5cm on the demo
    # cabinet, off by that evidence on a chair and a bookshelf (docs/reconstruction.md, "Planes")
    planes: bool = True
    planes_weight: float = 0.1  # the low prior weight, on the depth and the normal term alike
    plane_tolerance_m: float = 0.015  # a visible point lies on a plane
    plane_angle_deg: float = 20.0  # and its normal agrees with the plane's
    plane_min_confidence: float = 0.6  # flatness x min(1, area / 0.09 m^2)
    plane_min_area_m2: float = 0.04
    plane_grow: float = 1.0  # how far a face continues past its visible extent, in its own sizes
    plane_max_unbacked: float = 0.05  # share of a plane's hidden hits with seen-empty space behind
    # axis-aligned normals (priors/axes.py): on where both the visible normals' share within
    # `axis_angle_deg` of an axis and that share among the side normals reach `axis_min_share`
    axis_angle_deg: float = 15.0
    axis_min_share: float = 0.5  # seed-0 cabinet 0.62, seed-24 pouf 0.16 (its sides)
    axis_snap_deg: float = 25.0  # a hidden gradient is pulled only when within this of an axis
    axis_band: float = 0.05  # |SDF| (normalised) of the unseen points the term looks at
    axis_samples: int = 512  # candidate points per iteration
    axis_cells: int = 32  # candidate grid per side of the bounding cube
    mirrored_samples: int = 512  # mirrored surface and free-space targets per iteration, each
    # share of the reflected visible points that must land in unseen space for the mirrored
    # targets to be on (the seed-24 pouf's plane maps its seen part onto itself: 0.17%)
    mirrored_min_share: float = 0.01
    # extraction: fused surface vertices projected onto the confident visible planes within
    # `plane_tolerance_m` (priors/flatten.py). Off: it lowered NC on the seed-0 cabinet
    flatten_seen: bool = False
    # the learned shape prior (train/shape_prior.py, docs/shape-prior.md): a small 3D network's
    # occupancy from the object's evidence grid, as SDF targets in unseen voxels only, weighted by
    # its confidence x `shape_prior_weight`. 'off', 'on' (the shipped weights) or a weights file;
    # off for an object whose hull is less than `shape_prior_min_unknown` unseen
    shape_prior: str = "off"
    shape_prior_weight: float = 0.1
    shape_prior_min_unknown: float = 0.1
    shape_prior_samples: int = 1024  # target points per iteration
    # the solid box (priors/solid_box.py): confident when the share of visible points within
    # `box_tolerance_m` of its faces, the mean IoU of its projection with the updated masks and
    # the share of its inside seen empty pass these
    box_tolerance_m: float = 0.03
    box_min_on_faces: float = 0.6
    box_min_silhouette_iou: float = 0.75  # seed-0 cabinet 0.92, seed-7 chair (its backrest's box) 0.67
    box_max_seen_empty: float = 0.05
    # the chair template is held to the box's tolerances but to this IoU: re-projected masks drop
    # thin legs (the fidelity suite's chairs: updated masks against amodal 0.68-0.84)
    chair_min_silhouette_iou: float = 0.6
    # the turned solid is held to the box's tolerances but to this share on its faces: a profile
    # free at every height fits a box seen across its corner to 0.65 (tests/test_turned.py); the
    # full suite's poufs 0.96-0.99
    turned_min_on_faces: float = 0.85
    box_samples: int = 1024  # target points per iteration
    box_cells: int = 48  # candidate grid per side of the bounding cube


@dataclass
class ScheduleConfig:
    iters: int = 50000
    stage1_iters: int = 20000  # coarse block alone until here (cascade only)
    lr: float = 2e-4
    warmup_iters: int = 5000
    decay: Literal["step", "cosine"] = "step"  # step: the paper's x0.5 every 20k; cosine: the release
    step_every: int = 20000
    step_gamma: float = 0.5
    cosine_min: float = 0.05
    anneal_end: int = 25000  # NeuS cos-annealing


@dataclass
class SemanticConfig:
    clip_path: str | None = None  # no CLIP model: the semantic loss is off
    start: int = 10000
    every: int = 5
    weight: float = 1.0
    scale: float = 0.25  # render resolution relative to the training images
    size: int = 224
    n_samples: int = 32


@dataclass
class ExtractConfig:
    """Mesh extraction (`train/extract.py`); the fused depth it keeps is the `fusion` section's."""

    resolution: int = 512  # marching-cubes samples along the bounding cube's side, about
    # at least (on the fusion's lattice: the nearest whole fraction of its voxel), and enough that
    # a voxel is at most this in the world: at 128 samples a 2.4 m bookshelf's cube had 1.85 cm
    # voxels, and its shelves' visible faces fell out of 2 cm (train/extract.py)
    voxel_m: float = 0.01
    # the mesh keeps the fused depth where the object's own depth saw the surface (fusion/blend.py)
    observed: bool = True
    # no surface where two of the scan's frames saw through (fusion/carve.py), beyond this margin
    # plus the sensor's noise; False keeps the field's level set there
    carve: bool = True
    carve_margin_m: float = 0.02
    keep_unseen: bool = False  # keep faces no training camera sees
    # faces no training camera sees stay where a confident solid box (priors/solid_box.py), chair
    # (chair.py) or shelf unit (shelf.py) vouches for them: inside it or within this distance outside it (metres; 0 = removed, as the paper does)
    box_unseen_m: float = 0.06
    # a confident solid box, chair or shelf unit (priors/solid_box.py, chair.py, shelf.py): its SDF
    # stands in for the field's before the fused depth is blended in (beyond a box's open faces the
    # field may add to it), so the hidden part is the solid's flat sides, seat and legs or boards,
    # not the field's guess
    solid_sdf: bool = True
    # where the fused surface lies within this of a confident solid box's face (and the box's within
    # it of the fused), the box's SDF: a cabinet's seen faces flat, not speckled by the sensor's
    # noise (fusion/blend.py, snap_to_solid; not the chair's or shelf's: train/extract.py,
    # SNAPPED_SOLIDS); 0 = off. At 2 cm the seed-1 cabinet's seen surface moved past the fidelity
    # bound (completion against gt/visible 0.60 cm, TSDF's 0.31 + 0.2); 1 cm: 0.50 (docs/reconstruction.md)
    snap_seen_m: float = 0.01
    # the fused surface's vertices smoothed by this many of Taubin's steps (mesh.smooth_vertices;
    # the completed ones pinned): a 1 cm fusion of depth with the sensor's noise turns its face
    # normals every which way (normal consistency of the seen part 0.66 on a bookshelf); 0 = off
    smooth_seen_iterations: int = 30


def _at_least(n: float) -> tuple[str, Any]:
    return f">= {n:g}", lambda v: v >= n


_POSITIVE = ("> 0", lambda v: v > 0)
_FRACTION = ("in [0, 1]", lambda v: 0 <= v <= 1)
_OPEN_FRACTION = ("in (0, 1]", lambda v: 0 < v <= 1)

#: The ranges the training, extraction and fusion settings need, by their keys in the settings tree
#: (`o2recon_core/config.py`; the inpaint and selection sections check their own).
TRAIN_RULES: tuple[tuple[str, str, Any], ...] = tuple((key, *rule) for key, rule in (
    ("field.sdf.coarse_freqs", _at_least(0)), ("field.sdf.fine_freqs", _at_least(0)),
    ("field.sdf.grid_levels", _at_least(1)), ("field.sdf.grid_min_res", _at_least(2)),
    ("field.sdf.grid_max_res", _at_least(2)), ("field.sdf.grid_features", _at_least(1)),
    ("field.sdf.hidden", _at_least(1)), ("field.sdf.coarse_layers", _at_least(1)),
    ("field.sdf.fine_layers", _at_least(1)), ("field.sdf.feature_dims", _at_least(1)),
    ("field.sdf.init_radius", _POSITIVE), ("field.sdf.plain_freqs", _at_least(0)),
    ("field.sdf.plain_hidden", _at_least(1)), ("field.sdf.plain_layers", _at_least(1)),
    ("field.color_hidden", _at_least(1)), ("field.color_layers", _at_least(1)), ("field.view_freqs", _at_least(0)),
    ("field.variance_init", _POSITIVE), ("field.fd_eps", _POSITIVE), ("field.grid_lr_scale", _POSITIVE),
    ("renderer.n_samples", _at_least(1)), ("renderer.n_importance", _at_least(0)),
    ("renderer.up_sample_steps", _at_least(0)), ("renderer.n_depth_samples", _at_least(0)),
    ("renderer.depth_band", _POSITIVE), ("renderer.radius", _POSITIVE),
    ("rays.rays_per_iter", _at_least(1)), ("rays.mask_fraction", _FRACTION),
    *((f"loss.{name}", _at_least(0)) for name in ("color", "silhouette", "eikonal", "depth", "sdf", "free_space",
                                                 "normal", "normal_warmup", "observed_sdf", "symmetry",
                                                 "symmetry_color", "support", "axis_normals", "mirrored",
                                                 "solid_box", "chair", "shelf", "sofa", "turned")),
    ("loss.truncation", _POSITIVE),
    ("priors.symmetry_min_confidence", _FRACTION), ("priors.symmetry_min_support", _FRACTION),
    ("priors.symmetry_tolerance_m", _POSITIVE), ("priors.symmetry_color_tolerance", _POSITIVE),
    ("priors.symmetry_samples", _at_least(1)), ("priors.symmetry_noise", _at_least(0)),
    ("priors.support_max_gap_m", _at_least(0)), ("priors.support_samples", _at_least(1)),
    ("priors.axis_angle_deg", _POSITIVE), ("priors.axis_min_share", _FRACTION), ("priors.axis_snap_deg", _POSITIVE),
    ("priors.axis_band", _POSITIVE), ("priors.axis_samples", _at_least(1)), ("priors.axis_cells", _at_least(2)),
    ("priors.mirrored_samples", _at_least(1)), ("priors.mirrored_min_share", _FRACTION),
    ("priors.shape_prior_weight", _at_least(0)), ("priors.shape_prior_min_unknown", _FRACTION),
    ("priors.shape_prior_samples", _at_least(1)),
    ("priors.box_tolerance_m", _POSITIVE), ("priors.box_min_on_faces", _FRACTION),
    ("priors.box_min_silhouette_iou", _FRACTION), ("priors.box_max_seen_empty", _FRACTION),
    ("priors.chair_min_silhouette_iou", _FRACTION), ("priors.turned_min_on_faces", _FRACTION),
    ("priors.box_samples", _at_least(1)), ("priors.box_cells", _at_least(2)),
    ("schedule.iters", _at_least(0)), ("schedule.stage1_iters", _at_least(0)), ("schedule.lr", _POSITIVE),
    ("schedule.warmup_iters", _at_least(0)), ("schedule.step_every", _at_least(1)),
    ("schedule.step_gamma", _OPEN_FRACTION), ("schedule.cosine_min", _FRACTION), ("schedule.anneal_end", _at_least(0)),
    ("semantic.start", _at_least(0)), ("semantic.every", _at_least(1)), ("semantic.weight", _at_least(0)),
    ("semantic.scale", _OPEN_FRACTION), ("semantic.size", _at_least(1)), ("semantic.n_samples", _at_least(1)),
    ("checkpoint_every", _at_least(0)), ("log_every", _at_least(1)), ("extract.resolution", _at_least(2)),
    ("extract.voxel_m", _POSITIVE), ("fusion.voxel_m", _POSITIVE), ("fusion.free_space_m", _at_least(0)),
    ("fusion.full_weight", _POSITIVE), ("extract.carve_margin_m", _at_least(0)),
    ("extract.box_unseen_m", _at_least(0)), ("extract.snap_seen_m", _at_least(0)),
    ("extract.smooth_seen_iterations", _at_least(0)),
))

