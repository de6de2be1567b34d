"""Where along each ray the field is evaluated: the sampling half of NeuS rendering.

Positions are distances `z` along unit rays, (R, S) sorted per ray, inside the bounding sphere
(radius ~1: the object was normalised into the unit sphere). The strategies: stratified uniform
samples between two bounds, bounds around an observed depth (vMAP / Go-Surf: where the sensor
saw this object's surface, most of the volume is known to be empty), and NeuS's hierarchical
importance up-sampling, which needs the SDF at the samples and so takes a function for it.
"""

from __future__ import annotations

from typing import Callable

import torch

from o2recon_core.render.compositor import neus_alpha, transmittance_weights

#: Points (P, 3) -> SDF (P,); the up-sampling only needs the geometry.
SDFFunction = Callable[[torch.Tensor], torch.Tensor]


def sphere_bounds(origins: torch.Tensor, dirs: torch.Tensor,
                  radius: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Near and far distances (R,) of the rays' intersection with the sphere, and which rays hit
    it (R,) bool; near is clamped at the origin for rays that start inside."""
    b = (origins * dirs).sum(-1)
    disc = b * b - ((origins * origins).sum(-1) - radius ** 2)
    sq = disc.clamp_min(0.0).sqrt()
    near = (-b - sq).clamp_min(0.0)
    far = -b + sq
    return near, far, (disc > 0) & (far > 1e-4)


def stratified_samples(lo: torch.Tensor, hi: torch.Tensor, n: int, perturb: bool,
                       generator: torch.Generator | None) -> torch.Tensor:
    """`n` samples (R, n) in [lo, hi] (R,): one per equal bin, jittered in it when `perturb`
    (training), else at its centre."""
    i = torch.arange(n, device=lo.device, dtype=lo.dtype)
    if perturb:
        u = torch.rand(lo.shape[0], n, device=lo.device, dtype=lo.dtype, generator=generator)
    else:
        u = torch.full((lo.shape[0], n), 0.5, device=lo.device, dtype=lo.dtype)
    return lo[:, None] + (hi - lo)[:, None] * (i + u) / n


def depth_guided_bounds(near: torch.Tensor, far: torch.Tensor, guide_t: torch.Tensor | None,
                        guide_valid: torch.Tensor | None, band: float) -> tuple[torch.Tensor, torch.Tensor]:
    """[guide_t - band, guide_t + band] within [near, far] where the guide is valid; the whole
    [near, far] elsewhere (and everywhere without a guide)."""
    if guide_t is None or guide_valid is None:
        return near, far
    g_lo = torch.maximum(near, guide_t - band)
    g_hi = torch.minimum(far, guide_t + band)
    use = guide_valid & (g_hi > g_lo)
    return torch.where(use, g_lo, near), torch.where(use, g_hi, far)


@torch.no_grad()
def up_sample(sdf_fn: SDFFunction, origins: torch.Tensor, dirs: torch.Tensor, z: torch.Tensor,
              n_importance: int, steps: int) -> torch.Tensor:
    """NeuS's hierarchical sampling: `steps` rounds, each adding n_importance // steps samples
    placed by the weights of a NeuS density with a fixed, doubling sharpness (64 * 2^i),
    independent of the learned one. Returns all samples, sorted."""
    R = z.shape[0]
    per_step = n_importance // steps

    def sdf_at(zs: torch.Tensor) -> torch.Tensor:
        return sdf_fn((origins[:, None] + dirs[:, None] * zs[..., None]).reshape(-1, 3)).reshape(R, -1)

    sdf = sdf_at(z)
    for i in range(steps):
        new_z = importance_samples(z, sdf, 64.0 * 2 ** i, per_step)
        if i == steps - 1:  # the last round's samples need no SDF: nothing places samples after them
            return torch.sort(torch.cat([z, new_z], dim=-1), dim=-1).values
        z, order = torch.sort(torch.cat([z, new_z], dim=-1), dim=-1)
        sdf = torch.gather(torch.cat([sdf, sdf_at(new_z)], dim=-1), 1, order)
    return z


def importance_samples(z: torch.Tensor, sdf: torch.Tensor, inv_s: float, n: int) -> torch.Tensor:
    """New positions (R, n) drawn deterministically from NeuS weights at sharpness `inv_s`, the
    SDF's slope estimated from neighbouring samples (never facing away: clipped at 0)."""
    prev_sdf, next_sdf = sdf[:, :-1], sdf[:, 1:]
    dist = z[:, 1:] - z[:, :-1]
    mid_sdf = 0.5 * (prev_sdf + next_sdf)
    cos = (next_sdf - prev_sdf) / (dist + 1e-5)
    cos = torch.minimum(torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], dim=-1), cos).clip(-1e3, 0.0)
    return sample_pdf(z, transmittance_weights(neus_alpha(mid_sdf, cos, dist, inv_s)), n)


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int) -> torch.Tensor:
    """Inverse-CDF sampling of the piecewise-constant pdf `weights` (R, B-1) over `bins` (R, B),
    at `n` evenly spaced quantiles (deterministic)."""
    w = weights + 1e-5
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)
    u = torch.linspace(0.5 / n, 1.0 - 0.5 / n, n, device=bins.device, dtype=bins.dtype).expand(bins.shape[0], n)
    inds = torch.searchsorted(cdf, u.contiguous(), right=True)
    below = (inds - 1).clamp_min(0)
    above = inds.clamp_max(cdf.shape[-1] - 1)
    cdf0, cdf1 = torch.gather(cdf, 1, below), torch.gather(cdf, 1, above)
    b0, b1 = torch.gather(bins, 1, below), torch.gather(bins, 1, above)
    denom = torch.where(cdf1 - cdf0 < 1e-5, torch.ones_like(cdf0), cdf1 - cdf0)
    return b0 + (u - cdf0) / denom * (b1 - b0)


def intervals(z: torch.Tensor, far: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The sections the samples `z` (R, S) cut the rays into, up to `far` (R,): their mid-points
    (R, S), where the field is evaluated, and their lengths (R, S)."""
    dists = torch.cat([z[:, 1:] - z[:, :-1], (far[:, None] - z[:, -1:]).clamp_min(1e-4)], dim=-1)
    return z + 0.5 * dists, dists
