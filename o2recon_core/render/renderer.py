"""`NeuSRenderer`: NeuS volume rendering of a `NeuSField` in normalised object coordinates.

Per ray: the bounding sphere's bounds, stratified samples (plus depth-guided ones where an
observed depth is given), NeuS's importance up-sampling (`sampler.py`), one field query at the
sections' mid-points, then NeuS weights and compositing (`compositor.py`). Rays that miss the
sphere are never evaluated and render as empty (opacity 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from o2recon_core.field.model import NeuSField
from o2recon_core.render import compositor, sampler


@dataclass
class RenderResult:
    """What `NeuSRenderer.render` returns for R rays, H of them hitting the bounding sphere,
    with S samples each. Per-ray values are 0 for the rays that miss."""

    color: torch.Tensor  #: (R, 3) weighted sum of the samples' colours (over black)
    depth: torch.Tensor  #: (R,) z-depth where a z_scale is given, else the expected ray distance
    normal: torch.Tensor  #: (R, 3) unit normal (the normalised `normal_sum`)
    normal_sum: torch.Tensor  #: (R, 3) weighted sum of the samples' unit SDF gradients
    opacity: torch.Tensor  #: (R,) sum of the weights
    hit_index: torch.Tensor  #: (H,) which rays the per-sample values below belong to
    sdf: torch.Tensor  #: (H, S) SDF at the samples
    t: torch.Tensor  #: (H, S) distance of the samples along their rays
    gradient: torch.Tensor  #: (H * S, 3) SDF gradient at the samples (for the eikonal loss)


@dataclass
class NeuSRenderer:
    """The sampling settings; `render` runs sampler and compositor with them."""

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
               generator: torch.Generator | None = None, create_graph: bool = True) -> RenderResult:
        """Render rays (R, 3) with unit `dirs`.

        `guide_t` (R,) is the observed surface's distance along each ray (normalised units) where
        `guide_valid` (R,); `z_scale` (R,) turns distance along the ray into z-depth
        (camera.ray_z_scale). `generator` draws the stratified jitter; `create_graph` keeps the
        SDF gradient differentiable (for the eikonal loss).
        """
        R, dev = origins.shape[0], origins.device
        near, far, hit = sampler.sphere_bounds(origins, dirs, self.radius)
        idx = torch.nonzero(hit).squeeze(-1)
        if idx.numel() == 0:
            empty = torch.zeros(0, 0, device=dev)
            return RenderResult(torch.zeros(R, 3, device=dev), torch.zeros(R, device=dev),
                                torch.zeros(R, 3, device=dev), torch.zeros(R, 3, device=dev),
                                torch.zeros(R, device=dev), idx, empty, empty, torch.zeros(0, 3, device=dev))
        o, d, near, far = origins[idx], dirs[idx], near[idx], far[idx]
        z = self._samples(field, o, d, near, far, None if guide_t is None else guide_t[idx],
                          None if guide_valid is None else guide_valid[idx], generator)
        H, S = z.shape
        t, dists = sampler.intervals(z, far)
        pts = (o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3)
        view = d[:, None].expand(H, S, 3).reshape(-1, 3)
        q = field.query(pts, view, create_graph=create_graph)
        sdf = q.sdf.reshape(H, S)
        inv_s = field.variance.inv_s()
        true_cos = (view * q.gradient).sum(-1).reshape(H, S)
        w = compositor.neus_weights(sdf, true_cos, dists, inv_s, cos_anneal_ratio)
        # the order of these operations fixes autograd's accumulation order, so the gradients too are
        # bit for bit those of the reference recorded in tests/data/renderer_reference.npz
        normal_sum = compositor.accumulate(w, F.normalize(q.gradient, dim=-1).reshape(H, S, 3))
        color = compositor.accumulate(w, q.color.reshape(H, S, 3))
        t_expected = compositor.expected_t(w, t)
        normal = F.normalize(normal_sum, dim=-1)
        acc = compositor.opacity(w)
        depth = t_expected * (z_scale[idx] if z_scale is not None else 1.0)

        def per_ray(values: torch.Tensor) -> torch.Tensor:
            return values.new_zeros((R, *values.shape[1:])).index_copy(0, idx, values)

        return RenderResult(per_ray(color), per_ray(depth), per_ray(normal), per_ray(normal_sum), per_ray(acc),
                            idx, sdf, t, q.gradient)

    def _samples(self, field: NeuSField, o: torch.Tensor, d: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                 guide_t: torch.Tensor | None, guide_valid: torch.Tensor | None,
                 generator: torch.Generator | None) -> torch.Tensor:
        """Sorted sample distances (H, S): stratified, depth-guided, then up-sampled."""
        z = sampler.stratified_samples(near, far, self.n_samples, self.perturb, generator)
        if self.n_depth_samples > 0:
            lo, hi = sampler.depth_guided_bounds(near, far, guide_t, guide_valid, self.depth_band)
            z = torch.cat([z, sampler.stratified_samples(lo, hi, self.n_depth_samples, self.perturb, generator)], -1)
        z = torch.sort(z, dim=-1).values
        if self.n_importance > 0 and self.up_sample_steps > 0:
            z = sampler.up_sample(field.sdf_only, o, d, z, self.n_importance, self.up_sample_steps)
        return z
