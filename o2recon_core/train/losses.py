"""The reconstruction losses, one small function each (weights are applied by the trainer).

Which rays each term sees is the paper's choice, not the release's: colour, normal and
silhouette use the updated (in-painted) mask; depth and SDF terms only the original visible mask
with observed depth, because neither in-painted nor occluder depth is the object's. Free space
is the exception (`loss.free_space_all_rays`): whatever surface a pixel observed, the space in
front of it is empty, so the hidden part must lie behind its occluder.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `values` over `mask` (leading dims), 0 (still differentiable) when nothing is masked.
    A float `mask` weighs each value (a prior's confidence) and still divides by the count of
    non-zero weights, so lower weights make a weaker term, not a renormalised one."""
    m = mask.to(values.dtype)
    while m.dim() < values.dim():
        m = m[..., None]
    denom = (m.expand_as(values) > 0).sum().to(values.dtype).clamp_min(1.0)
    return (values * m).sum() / denom


def color_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-ray L1 norm of the colour error, averaged over the masked rays."""
    return masked_mean((pred - target).abs().sum(-1), mask)


def silhouette_loss(opacity: torch.Tensor, mask: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Binary cross-entropy between the summed weights and the (updated) object mask."""
    return F.binary_cross_entropy(opacity.clamp(eps, 1.0 - eps), mask.to(opacity.dtype))


def eikonal_loss(gradients: torch.Tensor) -> torch.Tensor:
    """``E |1 - ||grad s|| |`` over the samples: the paper's L1 form (NeuS squares it)."""
    if gradients.numel() == 0:
        return gradients.sum()
    return (gradients.norm(dim=-1) - 1.0).abs().mean()


def depth_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L1 between rendered and observed z-depth (both z-depth, never ray distance vs z)."""
    return masked_mean((pred - target).abs(), valid)


def normal_loss(pred: torch.Tensor, prior: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Angular term ``1 - n_rendered . n_prior`` on rays where the prior is valid."""
    cos = (F.normalize(pred, dim=-1) * F.normalize(prior, dim=-1)).sum(-1)
    return masked_mean(1.0 - cos, valid)


def sdf_band_loss(sdf: torch.Tensor, t: torch.Tensor, surface_t: torch.Tensor, valid: torch.Tensor,
                  truncation: float) -> torch.Tensor:
    """Near the observed surface the SDF is the projective distance (Neural RGB-D / Go-Surf).

    Per sample at distance `t` on a ray whose observed surface lies at `surface_t`: within the
    truncation band the SDF should equal ``surface_t - t`` (L1). Only for rays that see the
    object itself (the caller's `valid`).
    """
    if sdf.numel() == 0:
        return sdf.sum()
    target = surface_t[:, None] - t
    return masked_mean((sdf - target).abs(), valid[:, None] & (target.abs() <= truncation))


def free_space_loss(sdf: torch.Tensor, t: torch.Tensor, surface_t: torch.Tensor, valid: torch.Tensor,
                    truncation: float) -> torch.Tensor:
    """In front of an observed surface (farther than `truncation`) space is empty: SDF >= truncation
    (a hinge, the true SDF may be larger). Holds for any observed surface, the occluder's too."""
    if sdf.numel() == 0:
        return sdf.sum()
    front = valid[:, None] & (surface_t[:, None] - t > truncation)
    return masked_mean(F.relu(truncation - sdf), front)


def observed_sdf_loss(sdf: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """L1 between the field's SDF at samples and the fused distance there (`train/observed.py`),
    where the fusion observed the sample; unlike `sdf_band_loss` it holds off the drawing ray."""
    return masked_mean((sdf - target).abs(), valid)


def linear_warmup(iteration: int, warmup_iters: int) -> float:
    """Weight factor ramping linearly from 0 to 1 over `warmup_iters`."""
    return 1.0 if warmup_iters <= 0 else min(1.0, iteration / warmup_iters)


def symmetry_loss(sdf: torch.Tensor, sdf_mirrored: torch.Tensor, truncation: float) -> torch.Tensor:
    """``|s(p) - s(reflect(p))|`` (L1) over the pairs of which at least one point lies within the
    truncation band: a mirror plane asks the surface, not the far field, to match
    (`priors/symmetry.py`). Unclipped, so the side that must move always gets a gradient."""
    near = torch.minimum(sdf.detach().abs(), sdf_mirrored.detach().abs()) < truncation
    return masked_mean((sdf - sdf_mirrored).abs(), near)


def contact_loss(sdf: torch.Tensor, group: torch.Tensor, groups: int) -> torch.Tensor:
    """Per group of candidate points some point should lie inside the object (min SDF <= 0):
    mean over the groups that have points of relu(min). The gradient reaches only each group's
    closest point, so the part already nearest the floor is the one that is pulled down to it."""
    terms = [F.relu(sdf[group == g].min()) for g in range(groups) if bool((group == g).any())]
    return torch.stack(terms).mean() if terms else sdf.sum() * 0.0


def below_floor_loss(sdf: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Under the floor nothing of the object lies: SDF >= the depth under it (a hinge)."""
    return F.relu(depth - sdf).mean() if sdf.numel() else sdf.sum()


def axis_normal_loss(gradients: torch.Tensor, axes: torch.Tensor, snap_deg: float) -> torch.Tensor:
    """Mean ``1 - |cos|`` between the field's gradients (P, 3) and their nearest axis (rows of
    `axes`, the field's frame), over the gradients already within `snap_deg` of one; 0 (still
    differentiable) when none is."""
    cos = (F.normalize(gradients, dim=-1) @ axes.T).abs().max(dim=-1).values
    near = cos.detach() >= math.cos(math.radians(snap_deg))
    return masked_mean(1.0 - cos, near)


def sdf_target_loss(sdf: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | float,
                    truncation: float) -> torch.Tensor:
    """A prior's SDF targets in unseen space (the learned shape prior, the solid box): L1 within
    the truncation band; beyond it a hinge (at least the truncation outside, at most minus it
    inside: the true distance may be larger), weighted per point (a float mask: `masked_mean`)."""
    outside, inside = target >= truncation, target <= -truncation
    err = torch.where(outside, F.relu(truncation - sdf),
                      torch.where(inside, F.relu(sdf + truncation), (sdf - target).abs()))
    if not torch.is_tensor(weight):
        weight = torch.full_like(sdf, float(weight))
    return masked_mean(err, weight)

