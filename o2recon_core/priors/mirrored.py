"""Symmetry as evidence: what was seen, mirrored across a confident plane, becomes low-weight SDF
targets where it lands in unseen space.

The soft symmetry term (``loss.symmetry``) asks the field to equal itself across the plane
everywhere near the surface, seen side included, and did not pay (docs/reconstruction.md). Here
only the observations are mirrored, and only where nothing contradicts them:

- *surface*: the visible points, reflected. A reflection that lands within `tolerance` of a
  visible point adds nothing (that side was seen); one in space a frame saw through or outside
  the in-painted masks is contradicted; the rest become SDF = 0 targets.
- *free space*: points `FREE_OFFSETS_M` in front of the visible surface along each camera ray
  (the sensor saw through them), reflected. Where they land in unseen space, and not behind the
  object's own visible surface in any view (that could be the object's inside), they become
  "outside" targets: SDF >= half their offset (a hinge: the true distance may be larger).

Both are kept as world points once; `ShapePriors` samples them every iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from o2recon_core.camera import backproject_depth, project_to_pixels
from o2recon_core.priors.observations import unseen
from o2recon_core.priors.symmetry import MirrorPlane
from o2recon_core.views import ObjectViews

#: Distances in front of the visible surface, along the ray, of the free-space samples (metres).
FREE_OFFSETS_M = (0.03, 0.06)
#: Visible pixels per view sampled as sources (a fixed random subset).
PER_VIEW = 1500


@dataclass
class MirroredTargets:
    """World points: reflected surface (SDF = 0) and reflected free space (SDF >= margin)."""

    surface: np.ndarray  # (S, 3)
    free: np.ndarray  # (F, 3)
    free_margin: np.ndarray  # (F,) metres
    sources: int  # visible points reflected

    @property
    def count(self) -> int:
        return len(self.surface) + len(self.free)

    def to_json(self) -> dict:
        return {"surface_targets": int(len(self.surface)), "free_targets": int(len(self.free)),
                "reflected": int(self.sources),
                "surface_share": round(len(self.surface) / max(1, self.sources), 4)}


def _sources(views: ObjectViews, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visible points (P, 3), the free-space points in front of them (P * offsets, 3) and those
    points' offsets, per view a fixed random subset of its visible pixels."""
    rng = np.random.default_rng(seed)
    pts, free, offs = [], [], []
    for depth, pose, mask in zip(views.depths, views.poses, views.visible_masks):
        p, _ = backproject_depth(depth, views.intrinsics, pose, mask)
        if len(p) == 0:
            continue
        p = p[rng.choice(len(p), min(PER_VIEW, len(p)), replace=False)]
        ray = p - pose[:3, 3]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        pts.append(p)
        for off in FREE_OFFSETS_M:
            free.append(p - off * ray)
            offs.append(np.full(len(p), off))
    cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape)  # noqa: E731
    return cat(pts, (0, 3)), cat(free, (0, 3)), cat(offs, (0,))


def behind_visible_surface(views: ObjectViews, points: np.ndarray, margin: float) -> np.ndarray:
    """(P,) bool: in some view the point lies more than `margin` behind the object's own visible
    depth (it may be the object's inside)."""
    out = np.zeros(len(points), bool)
    for depth, pose, mask in zip(views.depths, views.poses, views.visible_masks):
        idx, pu, pv, z = project_to_pixels(points, views.intrinsics, pose)
        d = depth[pv, pu]
        out[idx[mask[pv, pu] & np.isfinite(d) & (d > 0) & (z > d + margin)]] = True
    return out


def mirrored_targets(views: ObjectViews, plane: MirrorPlane, tolerance: float = 0.03,
                     seed: int = 0) -> MirroredTargets:
    """The plane's reflections of the visible surface and of the free space in front of it that
    land in unseen space (see the module's doc)."""
    points, free, offsets = _sources(views, seed)
    if len(points) == 0:
        return MirroredTargets(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0)
    tree = cKDTree(points)
    surface = plane.reflect(points)
    surface = surface[unseen(views, surface, tree, tolerance)]
    free_r = plane.reflect(free)
    keep = unseen(views, free_r, tree, tolerance) & ~behind_visible_surface(views, free_r, tolerance)
    return MirroredTargets(surface, free_r[keep], 0.5 * offsets[keep], len(points))


def mirrored_loss(sdf_surface: torch.Tensor, sdf_free: torch.Tensor, free_margin: torch.Tensor,
                  tolerance: float) -> torch.Tensor:
    """``relu(|sdf| - tolerance)`` at the mirrored surface points (a reflection is only as exact
    as its plane: on the seed-0 cabinet they lay a median 2.6 cm from the true side, so inside the
    plane's tolerance they do not pull) plus the hinge ``relu(margin - sdf)`` at the mirrored
    free-space points (each a mean; an empty set adds 0)."""
    terms = [F.relu(sdf_surface.abs() - tolerance).mean()] if sdf_surface.numel() else []
    if sdf_free.numel():
        terms.append(F.relu(free_margin - sdf_free).mean())
    return torch.stack(terms).sum() if terms else sdf_surface.sum() + sdf_free.sum()
