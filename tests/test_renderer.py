"""NeuS rendering of an analytic sphere: z-depth, normals, opacity, up-sampling, depth guidance."""

import numpy as np
import pytest
import torch

from o2recon_core.camera import Intrinsics, camera_rays, look_at, ray_z_scale
from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.model import NeuSField, SingleVariance
from o2recon_core.field.renderer import NeuSRenderer, sample_pdf

R_SPHERE = 0.5


class AnalyticSphere(torch.nn.Module):
    feature_dims = 4

    def forward(self, x):
        return x.norm(dim=-1) - R_SPHERE, torch.zeros(x.shape[0], self.feature_dims)


def sphere_field() -> NeuSField:
    return NeuSField(AnalyticSphere(), ColorNetwork(feature_dims=4, hidden=8), SingleVariance(0.8))


def camera_batch(n: int = 9):
    """A camera at distance 2 looking at the origin; rays across the whole image."""
    pose = look_at(np.array([0.0, -2.0, 0.3]), np.zeros(3))
    K = Intrinsics(20.0, 20.0, (n - 1) / 2, (n - 1) / 2, n, n)
    u, v = np.meshgrid(np.arange(n), np.arange(n))
    o, d = camera_rays(K, pose, u.ravel(), v.ravel())
    # analytic first hit
    b = (o * d).sum(1)
    disc = b * b - ((o * o).sum(1) - R_SPHERE ** 2)
    hit = disc > 0
    t = np.where(hit, -b - np.sqrt(np.clip(disc, 0, None)), 0.0)
    normal = (o + t[:, None] * d) / R_SPHERE
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return f(o), f(d), f(ray_z_scale(d, pose)), f(t), torch.as_tensor(hit), f(normal)


@pytest.mark.parametrize("renderer", [
    NeuSRenderer(n_samples=32, n_importance=32, up_sample_steps=2, perturb=False),
    NeuSRenderer(n_samples=4, n_importance=0, up_sample_steps=0, n_depth_samples=12, depth_band=0.1, perturb=False),
])
def test_sphere_depth_normal_and_opacity(renderer):
    o, d, zs, t, hit, normal = camera_batch()
    # clearly hitting rays: away from the silhouette, where the sharpness blurs the edge
    core = hit & ((normal * -d).sum(-1) > 0.5)
    out = renderer.render(sphere_field(), o, d, z_scale=zs, guide_t=t, guide_valid=hit)
    assert core.sum() >= 9
    torch.testing.assert_close(out["depth"][core], (t * zs)[core], atol=0.01, rtol=0)
    assert ((out["normal"][core] * normal[core]).sum(-1) > 0.99).all()
    assert (out["weight"][core] > 0.97).all()
    assert (out["weight"][~hit] < 0.05).all()
    assert out["sdf"].shape == out["t"].shape and out["gradient"].shape[0] == out["sdf"].numel()


def test_rays_missing_the_bounding_sphere_are_empty_and_skipped():
    renderer = NeuSRenderer(n_samples=8, n_importance=0, up_sample_steps=0, perturb=False)
    o = torch.tensor([[0.0, -3.0, 0.0], [0.0, -3.0, 2.0]])
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    out = renderer.render(sphere_field(), o, d)
    assert out["hit_index"].tolist() == [0]
    assert out["weight"][1] == 0 and out["weight"][0] > 0.97
    assert out["t"].shape == (1, 8)


def test_depth_guidance_beats_sparse_uniform_sampling():
    o, d, zs, t, hit, _ = camera_batch()
    sparse = NeuSRenderer(n_samples=6, n_importance=0, up_sample_steps=0, perturb=False)
    guided = NeuSRenderer(n_samples=2, n_importance=0, up_sample_steps=0, n_depth_samples=4, depth_band=0.05,
                          perturb=False)
    err = {}
    for name, r in (("sparse", sparse), ("guided", guided)):
        out = r.render(sphere_field(), o, d, z_scale=zs, guide_t=t, guide_valid=hit)
        err[name] = (out["depth"][hit] - (t * zs)[hit]).abs().mean()
    assert err["guided"] < 0.5 * err["sparse"]


def test_sample_pdf_follows_the_weights():
    bins = torch.linspace(0, 1, 11)[None]
    weights = torch.zeros(1, 10)
    weights[0, 7] = 1.0
    s = sample_pdf(bins, weights, 16)
    assert s.shape == (1, 16) and ((s >= 0.7) & (s <= 0.8)).float().mean() > 0.9


def test_perturbed_sampling_is_reproducible_with_a_generator():
    o, d, zs, t, hit, _ = camera_batch(5)
    r = NeuSRenderer(n_samples=8, n_importance=4, up_sample_steps=1)
    a = r.render(sphere_field(), o, d, generator=torch.Generator().manual_seed(3))
    b = r.render(sphere_field(), o, d, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a["t"], b["t"])
