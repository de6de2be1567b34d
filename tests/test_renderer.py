"""NeuS rendering of an analytic sphere: z-depth, normals, opacity, up-sampling, depth guidance;
and bit-for-bit agreement with outputs recorded before the renderer was split into sampler and
compositor."""

from pathlib import Path

import numpy as np
import pytest
import torch

from o2recon_core.camera import Intrinsics, camera_rays, look_at, ray_z_scale
from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.model import NeuSField, SingleVariance
from o2recon_core.render import NeuSRenderer
from o2recon_core.render.sampler import sample_pdf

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
    torch.testing.assert_close(out.depth[core], (t * zs)[core], atol=0.01, rtol=0)
    assert ((out.normal[core] * normal[core]).sum(-1) > 0.99).all()
    assert (out.opacity[core] > 0.97).all()
    assert (out.opacity[~hit] < 0.05).all()
    assert out.sdf.shape == out.t.shape and out.gradient.shape[0] == out.sdf.numel()


def test_rays_missing_the_bounding_sphere_are_empty_and_skipped():
    renderer = NeuSRenderer(n_samples=8, n_importance=0, up_sample_steps=0, perturb=False)
    o = torch.tensor([[0.0, -3.0, 0.0], [0.0, -3.0, 2.0]])
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    out = renderer.render(sphere_field(), o, d)
    assert out.hit_index.tolist() == [0]
    assert out.opacity[1] == 0 and out.opacity[0] > 0.97
    assert out.t.shape == (1, 8)


def test_depth_guidance_beats_sparse_uniform_sampling():
    o, d, zs, t, hit, _ = camera_batch()
    sparse = NeuSRenderer(n_samples=6, n_importance=0, up_sample_steps=0, perturb=False)
    guided = NeuSRenderer(n_samples=2, n_importance=0, up_sample_steps=0, n_depth_samples=4, depth_band=0.05,
                          perturb=False)
    err = {}
    for name, r in (("sparse", sparse), ("guided", guided)):
        out = r.render(sphere_field(), o, d, z_scale=zs, guide_t=t, guide_valid=hit)
        err[name] = (out.depth[hit] - (t * zs)[hit]).abs().mean()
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
    torch.testing.assert_close(a.t, b.t)


class WavySDF(torch.nn.Module):
    """A bumpy sphere with learnable parameters; elementwise operations only, so the recorded
    values do not depend on the CPU's matrix kernels."""

    feature_dims = 3

    def __init__(self) -> None:
        super().__init__()
        self.radius = torch.nn.Parameter(torch.tensor(0.45))
        self.bump = torch.nn.Parameter(torch.tensor([0.05, -0.03, 0.04]))

    def forward(self, x):
        return x.norm(dim=-1) - self.radius + (self.bump * x * x).sum(-1), x * self.bump


class TintColor(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.tint = torch.nn.Parameter(torch.tensor([0.3, -0.2, 0.5]))

    def forward(self, x, view_dirs, gradients, features):
        return torch.sigmoid(x * self.tint + view_dirs * 0.5 + features + gradients * 0.1)


def reference_rays():
    """6 x 5 rays from a wide camera (the outer ones miss the unit sphere), with the distance
    to a sphere of radius 0.45 as the depth guide."""
    pose = look_at(np.array([0.2, -1.6, 0.4]), np.zeros(3))
    K = Intrinsics(3.0, 3.0, 2.5, 2.0, 6, 5)
    u, v = np.meshgrid(np.arange(6), np.arange(5))
    o, d = camera_rays(K, pose, u.ravel(), v.ravel())
    b = (o * d).sum(1)
    disc = b * b - ((o * o).sum(1) - 0.45 ** 2)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return f(o), f(d), f(ray_z_scale(d, pose)), f(-b - np.sqrt(np.clip(disc, 0, None))), torch.as_tensor(disc > 0)


REFERENCE = Path(__file__).parent / "data" / "renderer_reference.npz"
RESULT_FIELDS = ("color", "depth", "normal", "normal_sum", "opacity", "hit_index", "sdf", "t", "gradient")


@pytest.mark.parametrize("name, renderer, guided, ratio", [
    ("guided", NeuSRenderer(n_samples=8, n_importance=8, up_sample_steps=2, n_depth_samples=4, depth_band=0.1,
                            perturb=True), True, 0.4),
    ("plain", NeuSRenderer(n_samples=6, n_importance=0, up_sample_steps=0, perturb=False), False, 1.0),
])
def test_outputs_and_gradients_match_the_recorded_reference_bit_for_bit(name, renderer, guided, ratio):
    """The reference was recorded with the renderer of commit d4af832 (one function sampling and
    compositing), before it was split into `render.sampler` and `render.compositor`."""
    field = NeuSField(WavySDF(), TintColor(), SingleVariance(0.3))
    o, d, zs, t, hit = reference_rays()
    guide = {"guide_t": t, "guide_valid": hit, "z_scale": zs} if guided else {}
    out = renderer.render(field, o, d, cos_anneal_ratio=ratio, generator=torch.Generator().manual_seed(7), **guide)
    (out.color.sum() + out.depth.sum() + out.normal_sum.sum() + out.opacity.sum()
     + out.gradient.norm(dim=-1).sum()).backward()
    ref = np.load(REFERENCE)
    for key in RESULT_FIELDS:
        np.testing.assert_array_equal(getattr(out, key).detach().numpy(), ref[f"{name}/{key}"], err_msg=key)
    for key, p in field.named_parameters():
        np.testing.assert_array_equal(p.grad.numpy(), ref[f"{name}/grad/{key}"], err_msg=key)
