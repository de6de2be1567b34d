"""NeuS volume rendering of a `NeuSField` in normalised object coordinates.

Samples live inside the bounding sphere (radius ~1: the object was normalised into the unit
sphere), from the ray-sphere intersection; rays that miss it render as empty (opacity 0) and are
never evaluated. Per ray: stratified uniform samples, optionally samples concentrated around the
observed depth (vMAP / Go-Surf: where the sensor saw this object's surface, most of the volume is
known to be empty), then NeuS's hierarchical importance up-sampling with doubling sharpness.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from o2recon_core.field.model import NeuSField


@dataclass
class NeuSRenderer:
    n_samples: int = 64  # stratified uniform samples per ray
    n_importance: int = 64  # up-sampled in total over `up_sample_steps` rounds
    up_sample_steps: int = 4
    n_depth_samples: int = 0  # around the guide depth, where one is given
    depth_band: float = 0.1  # half-width of the depth-guided interval (normalised units)
    radius: float = 1.0  # bounding sphere
    perturb: bool = True  # stratified jitter while training

    def render(self, field: NeuSField, origins: torch.Tensor, dirs: torch.Tensor, *,
               cos_anneal_ratio: float = 1.0, guide_t: torch.Tensor | None = None,
               guide_valid: torch.Tensor | None = None, z_scale: torch.Tensor | None = None,
               generator: torch.Generator | None = None, create_graph: bool = True) -> dict[str, torch.Tensor]:
        """Render rays (R, 3) with unit `dirs`.

        `guide_t` is the observed surface's distance along each ray (normalised units) where
        `guide_valid`; `z_scale` turns distance along the ray into z-depth (camera.ray_z_scale).
        Returns per ray `color` (R, 3), `depth` (R,) (z-depth if `z_scale` is given, else ray
        distance), `normal` (R, 3) unit, `normal_sum` (R, 3) the weighted sum before normalising,
        `weight` (R,) opacity; and for the hit rays `hit_index`
        (H,), per sample `sdf` (H, S), `t` (H, S) and `gradient` (H*S, 3).
        """
        R, dev = origins.shape[0], origins.device
        near, far, hit = self._sphere_bounds(origins, dirs)
        out = {
            "color": torch.zeros(R, 3, device=dev), "depth": torch.zeros(R, device=dev),
            "normal": torch.zeros(R, 3, device=dev), "normal_sum": torch.zeros(R, 3, device=dev),
            "weight": torch.zeros(R, device=dev),
        }
        idx = torch.nonzero(hit).squeeze(-1)
        out["hit_index"] = idx
        if idx.numel() == 0:
            empty = torch.zeros(0, 0, device=dev)
            out.update(sdf=empty, t=empty, gradient=torch.zeros(0, 3, device=dev))
            return out
        o, d, near, far = origins[idx], dirs[idx], near[idx], far[idx]
        z = self._initial_samples(near, far, None if guide_t is None else guide_t[idx],
                                  None if guide_valid is None else guide_valid[idx], generator)
        if self.n_importance > 0 and self.up_sample_steps > 0:
            z = self._up_sample(field, o, d, z)
        rendered = self._render_core(field, o, d, z, far, cos_anneal_ratio, create_graph)
        depth = rendered["t_expected"] * (z_scale[idx] if z_scale is not None else 1.0)
        out["color"] = out["color"].index_copy(0, idx, rendered["color"])
        out["depth"] = out["depth"].index_copy(0, idx, depth)
        out["normal"] = out["normal"].index_copy(0, idx, rendered["normal"])
        out["normal_sum"] = out["normal_sum"].index_copy(0, idx, rendered["normal_sum"])
        out["weight"] = out["weight"].index_copy(0, idx, rendered["weight"])
        out.update(sdf=rendered["sdf"], t=rendered["t"], gradient=rendered["gradient"])
        return out

    def _sphere_bounds(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b = (o * d).sum(-1)
        disc = b * b - ((o * o).sum(-1) - self.radius ** 2)
        sq = disc.clamp_min(0.0).sqrt()
        near = (-b - sq).clamp_min(0.0)
        far = -b + sq
        return near, far, (disc > 0) & (far > 1e-4)

    def _stratified(self, lo: torch.Tensor, hi: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
        i = torch.arange(n, device=lo.device, dtype=lo.dtype)
        if self.perturb:
            u = torch.rand(lo.shape[0], n, device=lo.device, dtype=lo.dtype, generator=generator)
        else:
            u = torch.full((lo.shape[0], n), 0.5, device=lo.device, dtype=lo.dtype)
        return lo[:, None] + (hi - lo)[:, None] * (i + u) / n

    def _initial_samples(self, near: torch.Tensor, far: torch.Tensor, guide_t: torch.Tensor | None,
                         guide_valid: torch.Tensor | None, generator: torch.Generator | None) -> torch.Tensor:
        z = self._stratified(near, far, self.n_samples, generator)
        if self.n_depth_samples > 0:
            lo, hi = near, far
            if guide_t is not None and guide_valid is not None:
                g_lo = torch.maximum(near, guide_t - self.depth_band)
                g_hi = torch.minimum(far, guide_t + self.depth_band)
                use = guide_valid & (g_hi > g_lo)
                lo, hi = torch.where(use, g_lo, near), torch.where(use, g_hi, far)
            z = torch.cat([z, self._stratified(lo, hi, self.n_depth_samples, generator)], dim=-1)
        return torch.sort(z, dim=-1).values

    @torch.no_grad()
    def _up_sample(self, field: NeuSField, o: torch.Tensor, d: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """NeuS's hierarchical sampling: each round places samples by the weights of a NeuS
        density with a fixed, doubling sharpness (64 * 2^i), independent of the learned one."""
        R = z.shape[0]
        per_step = self.n_importance // self.up_sample_steps
        sdf = field.sdf_only((o[:, None] + d[:, None] * z[..., None]).reshape(-1, 3)).reshape(R, -1)
        for i in range(self.up_sample_steps):
            new_z = _importance_samples(z, sdf, 64.0 * 2 ** i, per_step)
            new_sdf = field.sdf_only((o[:, None] + d[:, None] * new_z[..., None]).reshape(-1, 3)).reshape(R, -1)
            z, order = torch.sort(torch.cat([z, new_z], dim=-1), dim=-1)
            sdf = torch.gather(torch.cat([sdf, new_sdf], dim=-1), 1, order)
        return z

    def _render_core(self, field: NeuSField, o: torch.Tensor, d: torch.Tensor, z: torch.Tensor,
                     far: torch.Tensor, cos_anneal_ratio: float, create_graph: bool) -> dict[str, torch.Tensor]:
        R, S = z.shape
        dists = torch.cat([z[:, 1:] - z[:, :-1], (far[:, None] - z[:, -1:]).clamp_min(1e-4)], dim=-1)
        t = z + 0.5 * dists
        pts = (o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3)
        view = d[:, None].expand(R, S, 3).reshape(-1, 3)
        q = field.query(pts, view, create_graph=create_graph)
        sdf = q.sdf.reshape(R, S)
        inv_s = field.variance.inv_s()
        true_cos = (view * q.gradient).sum(-1).reshape(R, S)
        # NeuS's cos annealing: start with a "relaxed" cosine so early training is not trapped
        iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal_ratio) + F.relu(-true_cos) * cos_anneal_ratio)
        prev_cdf = torch.sigmoid((sdf - iter_cos * dists * 0.5) * inv_s)
        next_cdf = torch.sigmoid((sdf + iter_cos * dists * 0.5) * inv_s)
        alpha = ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clip(0.0, 1.0)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-7], dim=-1), dim=-1)[:, :-1]
        w = alpha * trans
        normal_sum = (w[..., None] * F.normalize(q.gradient, dim=-1).reshape(R, S, 3)).sum(1)
        return {
            "color": (w[..., None] * q.color.reshape(R, S, 3)).sum(1),
            "t_expected": (w * t).sum(1),
            "normal": F.normalize(normal_sum, dim=-1), "normal_sum": normal_sum,
            "weight": w.sum(1),
            "sdf": sdf, "t": t, "gradient": q.gradient,
        }


def _importance_samples(z: torch.Tensor, sdf: torch.Tensor, inv_s: float, n: int) -> torch.Tensor:
    """New sample positions (R, n) drawn deterministically from NeuS weights at sharpness inv_s."""
    R = z.shape[0]
    prev_sdf, next_sdf = sdf[:, :-1], sdf[:, 1:]
    dist = z[:, 1:] - z[:, :-1]
    mid_sdf = 0.5 * (prev_sdf + next_sdf)
    cos = (next_sdf - prev_sdf) / (dist + 1e-5)
    cos = torch.minimum(torch.cat([torch.zeros_like(cos[:, :1]), cos[:, :-1]], dim=-1), cos).clip(-1e3, 0.0)
    prev_cdf = torch.sigmoid((mid_sdf - cos * dist * 0.5) * inv_s)
    next_cdf = torch.sigmoid((mid_sdf + cos * dist * 0.5) * inv_s)
    alpha = (prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)
    w = alpha * torch.cumprod(torch.cat([torch.ones(R, 1, device=z.device, dtype=z.dtype), 1.0 - alpha + 1e-7], -1), -1)[:, :-1]
    return sample_pdf(z, w, n)


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int) -> torch.Tensor:
    """Inverse-CDF sampling of the piecewise-constant pdf `weights` (R, B-1) over `bins` (R, B)."""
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
