"""The priors as loss terms of the trainer: found once from the views, sampled every iteration.

`ShapePriors.create` runs the detectors (`priors/symmetry.py`, `support.py`, `planes.py`, `axes.py`,
`mirrored.py`, `solid_box.py`, `chair.py`, `shelf.py`, `sofa.py`, `turned.py`) on the trainer's
views (normalised to the bounding sphere), writes
`WORK/priors/priors.json` (what was found, the planes and their confidences, why a prior is off)
and `WORK/priors/symmetry.png`, and keeps in the field's frame only what the terms need (the
planes' hidden-pixel targets go to the ray sampler, `hidden`). `terms` returns the unweighted
terms of one iteration; its random draws use the trainer's torch generator, so resuming
reproduces them. The detectors know nothing of training; this module, part of `train/`, turns
what they find into loss terms.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from o2recon_core.config import Config
from o2recon_core.field.model import NeuSField
from o2recon_core.field.sdf import sdf_and_gradient
from o2recon_core.fileio import write_json
from o2recon_core.priors.axes import AxisFrame, fit_axis_frame, fused_normals, fused_surface
from o2recon_core.priors.chair import Chair, fit_chair, is_chair
from o2recon_core.priors.mirrored import mirrored_loss, mirrored_targets
from o2recon_core.priors.observations import unseen_grid, visible_cloud
from o2recon_core.priors.shelf import Shelf, fit_shelf, is_shelf
from o2recon_core.priors.planes import (HiddenTargets, PlaneSettings, canonical_cloud, detect_planes, hidden_targets,
                                        planar_share)
from o2recon_core.priors.sofa import Sofa, fit_sofa, is_sofa
from o2recon_core.priors.solid_box import BoxSettings, SolidBox, solid_targets, fit_solid_box
from o2recon_core.priors.support import build_support
from o2recon_core.priors.symmetry import MirrorPlane, detect_mirror_plane, plane_figure
from o2recon_core.priors.turned import Turned, fit_turned
from o2recon_core.progress import Reporter
from o2recon_core.train import losses as L
from o2recon_core.train.shape_prior import ShapeTargets, shape_targets
from o2recon_core.views import ObjectViews

PRIORS_DIR = "priors"
#: What a fitted solid may be: the box or one of the templates.
FittedSolid = SolidBox | Chair | Shelf | Sofa | Turned
#: Visible points kept as the anchors of the symmetry pairs.
ANCHOR_POINTS = 20_000


def _tensor(a: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)


def plane_settings(config: Config) -> PlaneSettings:
    """The planes detector's settings from `priors.*` (training's targets and extraction's flattening)."""
    p = config.priors
    return PlaneSettings(tolerance_m=p.plane_tolerance_m, angle_deg=p.plane_angle_deg,
                         min_area_m2=p.plane_min_area_m2, min_confidence=p.plane_min_confidence,
                         grow=p.plane_grow, max_unbacked=p.plane_max_unbacked, seed=config.seed)


def box_settings(config: Config) -> BoxSettings:
    """The solid box detector's settings from `priors.box_*`."""
    p = config.priors
    return BoxSettings(p.box_tolerance_m, p.box_min_on_faces, p.box_min_silhouette_iou, p.box_max_seen_empty,
                       config.seed)


def _plane_targets(views: ObjectViews, config: Config, report: dict[str, Any],
                   reporter: Reporter) -> HiddenTargets | None:
    """Detect the planes, continue the confident ones into the hidden pixels; report either way."""
    p = config.priors
    settings = plane_settings(config)
    cloud = canonical_cloud(views, seed=config.seed)
    planes = detect_planes(cloud, settings)
    confident = [q for q in planes if q.confident]
    targets = hidden_targets(views, planes, settings) if confident else None
    count = 0 if targets is None else targets.count
    hidden = int((views.updated_masks & ~views.visible_masks).sum())
    if not confident:
        status = "off: no plane with enough support and flatness"
    elif count == 0 and any(q.unbacked is not None for q in confident):
        status = "off: space behind every continued plane is seen empty (no solid's face)"
    elif count == 0:
        status = "off: no hidden pixel continues a confident plane"
    else:
        status = "on"
    report["planes"] = {"status": status, "frame": "canonical (views.rotation), metres about views.center",
                        "confident": len(confident), "continued": sum(q.continued for q in confident),
                        "hidden_pixels": hidden, "target_pixels": count,
                        "visible_share_on_confident_planes": round(planar_share(cloud, planes, p.plane_tolerance_m), 4),
                        "planes": [q.to_json() for q in planes]}
    reporter.log(f"planes: {len(planes)} found, {len(confident)} confident, "
                 f"{sum(q.continued for q in confident)} continued; {count} of {hidden} hidden pixels "
                 f"get a plane target: {status}")
    return targets if status == "on" else None


def _mirror_plane(views: ObjectViews, config: Config, folder: Path, report: dict[str, Any],
                  reporter: Reporter) -> MirrorPlane | None:
    """The best vertical mirror plane, reported (and drawn) under `symmetry`; None unless confident."""
    p, w = config.priors, config.loss
    plane = detect_mirror_plane(views, p.symmetry_tolerance_m, min_confidence=p.symmetry_min_confidence,
                                min_support=p.symmetry_min_support, color_tolerance=p.symmetry_color_tolerance,
                                seed=config.seed)
    if plane is None:
        report["symmetry"] = {"status": "off: no visible depth"}
        return None
    floor = views.info.get("floor")
    plane_figure(views, plane, folder / "symmetry.png", None if floor is None else float(floor))
    status = "on" if plane.confident else "off: no confident plane"
    report["symmetry"] = {"status": status, **plane.to_json(), "figure": str(folder / "symmetry.png")}
    reporter.log(f"symmetry: plane normal {np.round(plane.normal, 3).tolist()}, confidence "
                 f"{plane.confidence:.2f}, support {plane.support:.2f}: {status}"
                 + (" (colour too)" if plane.color_holds and w.symmetry_color > 0 else ""))
    return plane if plane.confident else None


def _mirrored(views: ObjectViews, config: Config, plane: MirrorPlane | None, report: dict[str, Any],
              reporter: Reporter, device: torch.device
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float, float] | None:
    """The confident plane's mirrored targets in the field's frame (surface, free, free margin,
    confidence); reported under `mirrored`."""
    if plane is None:
        report["mirrored"] = {"status": "off: no confident mirror plane"}
        reporter.log("mirrored targets: off (no confident mirror plane)")
        return None
    targets = mirrored_targets(views, plane, config.priors.symmetry_tolerance_m, config.seed)
    share = len(targets.surface) / max(1, targets.sources)
    status = ("on" if share >= config.priors.mirrored_min_share else
              f"off: {share:.2%} of the reflected points land in unseen space (the plane maps the seen part "
              "onto itself)")
    report["mirrored"] = {"status": status, "confidence": round(plane.confidence, 4), **targets.to_json()}
    reporter.log(f"mirrored targets: {len(targets.surface)} surface, {len(targets.free)} free space "
                 f"(of {targets.sources} visible points reflected): {status}")
    if status != "on":
        return None
    return (_tensor(views.to_normalized(targets.surface), device), _tensor(views.to_normalized(targets.free), device),
            _tensor(targets.free_margin / views.scale, device), plane.confidence,
            config.priors.symmetry_tolerance_m / views.scale)


def _axis_frame(views: ObjectViews, config: Config, normals: np.ndarray, report: dict[str, Any], reporter: Reporter,
                device: torch.device) -> tuple[torch.Tensor, torch.Tensor, float, float] | None:
    """Whether the `normals` of the fused visible surface are axis-aligned (reported under
    `axis_normals`) and, if so, the candidate points in unseen space (field's frame), the axes,
    the confidence and the grid cell."""
    p = config.priors
    if len(normals) == 0:
        report["axis_normals"] = {"status": "off: no visible depth"}
        return None
    frame = fit_axis_frame(normals, p.axis_angle_deg, p.axis_min_share)
    if not frame.confident:
        report["axis_normals"] = {"status": "off: the seen normals are not axis-aligned", **frame.to_json()}
        reporter.log(f"axis normals: share {frame.share:.2f}, sides {frame.side_share:.2f}: off")
        return None
    r = config.renderer.radius
    candidates = unseen_grid(views, r, p.axis_cells, config.seed, ANCHOR_POINTS)
    report["axis_normals"] = {"status": "on" if len(candidates) else "off: no unseen space", **frame.to_json(),
                              "candidates": len(candidates)}
    reporter.log(f"axis normals: share {frame.share:.2f}, sides {frame.side_share:.2f}, yaw {frame.yaw_deg:+.0f} "
                 f"deg; {len(candidates)} unseen candidate points: {'on' if len(candidates) else 'off'}")
    if not len(candidates):
        return None
    return _tensor(candidates, device), _tensor(frame.axes, device), frame.confidence, 2 * r / p.axis_cells


def _solid_targets(views: ObjectViews, config: Config, solid: FittedSolid, device: torch.device
                   ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """A confident solid's targets in the field's frame: unseen grid points, its SDF there
    (normalised, clipped) and its confidence; None where no unseen space is left."""
    points, targets = solid_targets(views, solid, config.renderer.radius, config.priors.box_cells,
                                    config.loss.truncation, config.seed)
    if len(points) == 0:
        return None
    return _tensor(points, device), _tensor(targets, device), solid.confidence


def _axis_frame_for_solids(config: Config, normals: np.ndarray) -> AxisFrame | None:
    """The axis frame the solids are fitted in, from the fused surface's `normals` (confident or
    not: the shelf takes its best yaw), or None without enough fused surface."""
    p = config.priors
    return fit_axis_frame(normals, p.axis_angle_deg, p.axis_min_share) if len(normals) else None


def _fitted_solid(key: str, solid: FittedSolid, off: str, details: str, views: ObjectViews, config: Config,
                  report: dict[str, Any], reporter: Reporter, device: torch.device
                  ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """A fitted solid reported under `key` (status `off` when not confident) and, when confident,
    its targets (`_solid_targets`)."""
    out = _solid_targets(views, config, solid, device) if solid.confident else None
    status = off if not solid.confident else ("on" if out is not None else "off: no unseen space")
    report[key] = {"status": status, **solid.to_json(), "target_points": 0 if out is None else len(out[0])}
    reporter.log(f"{key.replace('_', ' ')}: size {np.round(solid.hi - solid.lo, 2).tolist()} m{details}, on faces "
                 f"{solid.on_faces:.2f}, silhouette IoU {solid.silhouette_iou:.2f}, seen empty "
                 f"{solid.seen_empty:.2f}: {status}")
    return out


def _solid_box(views: ObjectViews, config: Config, surface: np.ndarray, frame: AxisFrame | None,
               report: dict[str, Any], reporter: Reporter, device: torch.device
               ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """The solid box (reported under `solid_box`) and, when confident, its targets (`_solid_targets`)."""
    if frame is None or not frame.confident:
        report["solid_box"] = {"status": "off: the seen normals are not axis-aligned"}
        reporter.log("solid box: off (the seen normals are not axis-aligned)")
        return None
    box: SolidBox | None = fit_solid_box(views, surface, frame, box_settings(config))
    if box is None:
        report["solid_box"] = {"status": "off: too little fused visible surface"}
        return None
    return _fitted_solid("solid_box", box, "off: the evidence does not fit one solid box", "", views, config, report,
                         reporter, device)


def _chair(views: ObjectViews, config: Config, surface: np.ndarray, frame: AxisFrame | None,
           report: dict[str, Any], reporter: Reporter, device: torch.device
           ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """The chair template (reported under `chair`) and, when confident, its targets (`_solid_targets`)."""
    if not is_chair(views.label):
        report["chair"] = {"status": f"off: the label {views.label!r} is not a chair"}
        return None
    if frame is None or not frame.confident:
        report["chair"] = {"status": "off: the seen normals are not axis-aligned"}
        reporter.log("chair: off (the seen normals are not axis-aligned)")
        return None
    settings = replace(box_settings(config), min_silhouette_iou=config.priors.chair_min_silhouette_iou)
    chair = fit_chair(views, surface, frame, settings)
    if chair is None:
        report["chair"] = {"status": "off: no upright board on top, no floor, or every template seen through"}
        reporter.log("chair: off (no upright board on top, no floor, or every template seen through)")
        return None
    return _fitted_solid("chair", chair, "off: the evidence does not fit a seat on legs",
                         f", seat at {chair.to_json()['seat_height_m']:.2f} m", views, config, report, reporter, device)


def _labelled_template(key: str, what: str, labelled: bool, fit: Callable[[], FittedSolid | None], why_none: str,
                       off: str, details: Callable[[Any], str], views: ObjectViews, config: Config,
                       report: dict[str, Any], reporter: Reporter, device: torch.device
                       ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """A template tried only on objects `labelled` as `what` (reported under `key`): `fit()`'s
    solid, None (`why_none`) or fitted (`_fitted_solid`, `off` when not confident)."""
    if not labelled:
        report[key] = {"status": f"off: the label {views.label!r} is not {what}"}
        return None
    solid = fit()
    if solid is None:
        report[key] = {"status": f"off: {why_none}"}
        reporter.log(f"{key}: off ({why_none})")
        return None
    return _fitted_solid(key, solid, off, details(solid), views, config, report, reporter, device)


def _shelf(views: ObjectViews, config: Config, surface: np.ndarray, normals: np.ndarray, frame: AxisFrame | None,
           report: dict[str, Any], reporter: Reporter, device: torch.device
           ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """The shelf unit (reported under `shelf`) and, when confident, its targets (`_solid_targets`).
    Its frame is the axis frame's best yaw even where the seen normals' shares fall short: a
    bookshelf's are noise at 3-4 m, its yaw is not (`priors/shelf.py`)."""
    return _labelled_template(
        "shelf", "a shelf", is_shelf(views.label),
        lambda: fit_shelf(views, surface, normals, frame, box_settings(config)) if frame is not None else None,
        "too little fused surface, no floor, or no carcass of a shelf's proportions",
        "off: the evidence does not fit a shelf unit",
        lambda shelf: f", {shelf.boards} boards at {shelf.pitch_m:.3f} m (comb {shelf.comb:.2f})",
        views, config, report, reporter, device)


def _sofa(views: ObjectViews, config: Config, surface: np.ndarray, normals: np.ndarray, frame: AxisFrame | None,
          report: dict[str, Any], reporter: Reporter, device: torch.device
          ) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """The upholstered seat (reported under `sofa`) and, when confident, its targets
    (`_solid_targets`). Like the shelf's, its frame is the axis frame's best yaw even where the
    seen normals' shares fall short (a cushioned sofa's)."""
    return _labelled_template(
        "sofa", "a sofa or an armchair", is_sofa(views.label),
        lambda: fit_sofa(views, surface, normals, frame, box_settings(config)) if frame is not None else None,
        "too little fused surface, no floor, or no seat seen below a back",
        "off: the evidence does not fit a seat between arms before a back",
        lambda sofa: f", seat at {sofa.to_json()['seat_height_m']:.2f} m", views, config, report, reporter, device)


def _turned(views: ObjectViews, config: Config, surface: np.ndarray, normals: np.ndarray, report: dict[str, Any],
            reporter: Reporter, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, float] | None:
    """The turned solid (reported under `turned`) and, when confident, its targets (`_solid_targets`)."""
    settings = replace(box_settings(config), min_on_faces=config.priors.turned_min_on_faces)
    turned = fit_turned(views, surface, normals, settings)
    if turned is None:
        report["turned"] = {"status": "off: too little fused surface or no axis"}
        reporter.log("turned solid: off (too little fused surface or no axis)")
        return None
    return _fitted_solid("turned", turned, "off: the seen part is not round about a vertical axis",
                         f", seen arc {turned.arc_deg:.0f} deg", views, config, report, reporter, device)


class ShapePriors:
    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.report: dict[str, Any] = {}
        self.plane: tuple[torch.Tensor, float] | None = None  # normalised frame: normal, offset
        self.anchors: torch.Tensor | None = None  # (A, 3) normalised visible points
        self.anchor_colors: torch.Tensor | None = None  # (A, 3) their observed colours
        self.color = False
        self.contact: tuple[torch.Tensor, torch.Tensor] | None = None  # points, quadrant
        self.below: tuple[torch.Tensor, torch.Tensor] | None = None  # points, depth (normalised)
        self.hidden: HiddenTargets | None = None  # the planes prior's targets, for the ray sampler
        self.shape: ShapeTargets | None = None  # the learned shape prior's targets (train/shape_prior.py)
        # surface, free, margin, confidence, tolerance (normalised)
        self.mirrored: tuple[torch.Tensor, torch.Tensor, torch.Tensor, float, float] | None = None
        self.axis: tuple[torch.Tensor, torch.Tensor, float, float] | None = None  # candidates, axes, conf, cell
        self.box: tuple[torch.Tensor, torch.Tensor, float] | None = None  # points, SDF, confidence
        self.chair: tuple[torch.Tensor, torch.Tensor, float] | None = None  # the same, for the chair template
        self.shelf: tuple[torch.Tensor, torch.Tensor, float] | None = None  # the same, for the shelf unit
        self.sofa: tuple[torch.Tensor, torch.Tensor, float] | None = None  # the same, for the upholstered seat
        self.turned: tuple[torch.Tensor, torch.Tensor, float] | None = None  # the same, for the turned solid

    @classmethod
    def create(cls, views: ObjectViews, config: Config, work: Path, device: torch.device,
               reporter: Reporter) -> "ShapePriors":
        priors = cls(device)
        w, p = config.loss, config.priors
        folder = Path(work) / PRIORS_DIR
        if w.symmetry > 0 or w.symmetry_color > 0 or w.mirrored > 0:
            plane = _mirror_plane(views, config, folder, priors.report, reporter)
            if plane is not None and (w.symmetry > 0 or w.symmetry_color > 0):
                normal, offset = plane.normalized(views.center, views.scale, views.rotation)
                priors.plane = (_tensor(normal, device), offset)
                pts, cols = visible_cloud(views, ANCHOR_POINTS, config.seed)
                priors.anchors = _tensor(views.to_normalized(pts), device)
                priors.anchor_colors = _tensor(cols, device)
                priors.color = plane.color_holds and w.symmetry_color > 0
            if w.mirrored > 0:
                priors.mirrored = _mirrored(views, config, plane, priors.report, reporter, device)
        solids = w.solid_box > 0 or w.chair > 0 or w.shelf > 0 or w.sofa > 0 or w.turned > 0
        if w.axis_normals > 0 or solids:
            surface = fused_surface(views, config.fusion.voxel_m, config.seed)
            normals = fused_normals(surface)  # 1 s on a full-size object: once for every prior
            if w.axis_normals > 0:
                priors.axis = _axis_frame(views, config, normals, priors.report, reporter, device)
            frame = _axis_frame_for_solids(config, normals) if solids else None
            if w.solid_box > 0:
                priors.box = _solid_box(views, config, surface, frame, priors.report, reporter, device)
            if w.chair > 0 and priors.box is None:  # a confident box is the better account
                priors.chair = _chair(views, config, surface, frame, priors.report, reporter, device)
            if w.shelf > 0 and priors.box is None:  # a closed bookcase is a box
                priors.shelf = _shelf(views, config, surface, normals, frame, priors.report, reporter, device)
            if w.sofa > 0 and priors.box is None and priors.chair is None:  # an armchair tries the chair first
                priors.sofa = _sofa(views, config, surface, normals, frame, priors.report, reporter, device)
            if w.turned > 0 and not any((priors.box, priors.chair, priors.shelf, priors.sofa)):
                priors.turned = _turned(views, config, surface, normals, priors.report, reporter, device)
        if w.support > 0:
            support, why = build_support(views, config.renderer.radius, p.support_max_gap_m, seed=config.seed)
            priors.report["support"] = {"status": why, **({} if support is None else support.to_json())}
            reporter.log(f"support: {why}" + ("" if support is None else
                                              f" (floor {support.floor:.3f} m, {len(support.contact)} contact "
                                              f"candidates in {len(np.unique(support.quadrant))} quadrants)"))
            if support is not None:
                priors.contact = (_tensor(views.to_normalized(support.contact), device),
                                  torch.as_tensor(support.quadrant, device=device))
                priors.below = (_tensor(views.to_normalized(support.below), device),
                                _tensor(support.below_depth / views.scale, device))
        if p.planes:
            priors.hidden = _plane_targets(views, config, priors.report, reporter)
        if p.shape_prior_weight > 0:
            priors.shape = shape_targets(views, p.shape_prior, p.shape_prior_min_unknown, w.truncation,
                                         config.renderer.radius, device, priors.report, reporter, seed=config.seed)
        if priors.report:
            write_json(folder / "priors.json", priors.report)
        return priors

    def _reflect(self, x: torch.Tensor) -> torch.Tensor:
        assert self.plane is not None
        n, d = self.plane
        return x - 2.0 * ((x @ n) - d)[:, None] * n

    def _pick(self, n: int, k: int, generator: torch.Generator) -> torch.Tensor:
        if n == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        return torch.randint(0, n, (min(n, k),), device=self.device, generator=generator)

    def terms(self, field: NeuSField, config: Config, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """This iteration's unweighted prior terms (only those that are on)."""
        out: dict[str, torch.Tensor] = {}
        p = config.priors
        if self.plane is not None and self.anchors is not None and config.loss.symmetry > 0:
            half = max(1, p.symmetry_samples // 2)
            idx = self._pick(len(self.anchors), half, generator)
            near = self.anchors[idx] + p.symmetry_noise * torch.randn(
                (len(idx), 3), device=self.device, generator=generator)
            radius = config.renderer.radius
            anywhere = (torch.rand((half, 3), device=self.device, generator=generator) * 2 - 1) * radius
            x = torch.cat([near, anywhere])
            s = field.sdf_only(torch.cat([x, self._reflect(x)]))
            s_x, s_r = s[:len(x)], s[len(x):]
            # near the visible surface the seen side is the template: only the mirrored side moves
            s_x = torch.cat([s_x[:len(near)].detach(), s_x[len(near):]])
            out["symmetry"] = L.symmetry_loss(s_x, s_r, config.loss.truncation)
        if self.color and self.anchors is not None and self.anchor_colors is not None:
            idx = self._pick(len(self.anchors), max(1, p.symmetry_samples // 4), generator)
            x = self._reflect(self.anchors[idx])
            # the geometry is the SDF terms' business: the normal (the colour branch's input) is a constant here
            _, _, grad = sdf_and_gradient(field.sdf, x, field.gradient_method, False, field.fd_eps)
            grad = grad.detach()
            color = field.color(x, -F.normalize(grad, dim=-1), grad, field.sdf(x)[1])
            out["symmetry_color"] = L.color_loss(color, self.anchor_colors[idx], torch.ones(len(idx), dtype=torch.bool,
                                                                                           device=self.device))
        if self.contact is not None and self.below is not None and config.loss.support > 0:
            points, quadrant = self.contact
            idx = self._pick(len(points), p.support_samples, generator)
            below, depth = self.below
            jdx = self._pick(len(below), p.support_samples, generator)
            s = field.sdf_only(torch.cat([points[idx], below[jdx]]))
            out["support"] = (L.contact_loss(s[:len(idx)], quadrant[idx], 4)
                              + L.below_floor_loss(s[len(idx):], depth[jdx]))
        if self.mirrored is not None and config.loss.mirrored > 0:
            surface, free, margin, confidence, tolerance = self.mirrored
            i = self._pick(len(surface), p.mirrored_samples, generator)
            j = self._pick(len(free), p.mirrored_samples, generator)
            s = field.sdf_only(torch.cat([surface[i], free[j]]))
            out["mirrored"] = confidence * mirrored_loss(s[:len(i)], s[len(i):], margin[j], tolerance)
        if self.axis is not None and config.loss.axis_normals > 0:
            candidates, axes, confidence, cell = self.axis
            idx = self._pick(len(candidates), p.axis_samples, generator)
            x = candidates[idx] + cell * (torch.rand((len(idx), 3), device=self.device, generator=generator) - 0.5)
            s, _, grad = sdf_and_gradient(field.sdf, x, field.gradient_method, True, field.fd_eps)
            near = s.detach().abs() < p.axis_band
            out["axis_normals"] = confidence * L.axis_normal_loss(grad[near], axes, p.axis_snap_deg)
        for name, solid in (("solid_box", self.box), ("chair", self.chair), ("shelf", self.shelf),
                            ("sofa", self.sofa), ("turned", self.turned)):
            if solid is not None and getattr(config.loss, name) > 0:
                points, target, confidence = solid
                idx = self._pick(len(points), p.box_samples, generator)
                out[name] = L.sdf_target_loss(field.sdf_only(points[idx]), target[idx], confidence,
                                              config.loss.truncation)
        return out
