"""How samples become pixels: NeuS's opacity from the SDF, and compositing along each ray.

NeuS (Wang et al. 2021, eq. 13): the section i of a ray, of length delta_i around a mid-point
with SDF f_i, is opaque by alpha_i = (Phi(f_i^-) - Phi(f_i^+)) / Phi(f_i^-), where Phi is the
logistic CDF of sharpness s and f_i^-/+ = f_i -/+ cos_i * delta_i / 2 are the SDF estimated at
the section's ends. A sample's weight is alpha_i times the transmittance prod_{j<i} (1 - alpha_j);
colour, distance and normals are weighted sums. Shapes: R rays, S samples each.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def neus_alpha(sdf: torch.Tensor, cos: torch.Tensor, dists: torch.Tensor,
               inv_s: torch.Tensor | float) -> torch.Tensor:
    """Opacity (R, S) of the sections of length `dists` around mid-points of SDF `sdf`, the SDF
    changing by `cos` per unit length; not clipped (small constants keep empty space finite)."""
    prev_cdf = torch.sigmoid((sdf - cos * dists * 0.5) * inv_s)
    next_cdf = torch.sigmoid((sdf + cos * dists * 0.5) * inv_s)
    return (prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)


def transmittance_weights(alpha: torch.Tensor) -> torch.Tensor:
    """Weights (R, S): each sample's opacity times the light that reaches it."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], dim=-1), dim=-1)[:, :-1]
    return alpha * trans


def cos_anneal(true_cos: torch.Tensor, ratio: float) -> torch.Tensor:
    """NeuS's cos annealing: the SDF's rate of change along the ray, from a "relaxed" cosine at
    `ratio` 0 (so early training is not trapped) to the true one, only ever decreasing, at 1."""
    return -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - ratio) + F.relu(-true_cos) * ratio)


def neus_weights(sdf: torch.Tensor, true_cos: torch.Tensor, dists: torch.Tensor, inv_s: torch.Tensor,
                 cos_anneal_ratio: float) -> torch.Tensor:
    """Sample weights (R, S) from the learned field: its SDF at the mid-points, the cosine between
    ray and SDF gradient there (`true_cos`), the section lengths and the learned sharpness."""
    alpha = neus_alpha(sdf, cos_anneal(true_cos, cos_anneal_ratio), dists, inv_s).clip(0.0, 1.0)
    return transmittance_weights(alpha)


def accumulate(weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Weighted sum (R, C) of per-sample `values` (R, S, C): colour over black, normal sums."""
    return (weights[..., None] * values).sum(1)


def expected_t(weights: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Expected distance (R,) along each ray (not normalised by opacity)."""
    return (weights * t).sum(1)


def opacity(weights: torch.Tensor) -> torch.Tensor:
    """Accumulated opacity (R,): 1 where the ray ends on a surface, 0 through empty space."""
    return weights.sum(1)
