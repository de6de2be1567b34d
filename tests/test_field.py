"""Encoding, SDF networks (sphere init, cascade residual and stage switch), gradients, colour."""

import math

import pytest
import torch

from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.encoding import PositionalEncoding
from o2recon_core.field.sdf import CascadedSDF, PlainSDF, sdf_and_gradient
from o2recon_core.train.config import make_config


def test_encoding_dims_and_values():
    assert PositionalEncoding(3).out_dims == 21 and PositionalEncoding(6).out_dims == 39
    x = torch.tensor([[0.5, -1.0, 2.0]])
    out = PositionalEncoding(2)(x)
    assert out.shape == (1, 15)
    expected = torch.cat([x, torch.sin(x), torch.cos(x), torch.sin(2 * x), torch.cos(2 * x)], dim=-1)
    torch.testing.assert_close(out, expected)
    assert PositionalEncoding(4, include_input=False)(x).shape == (1, 24)


@pytest.mark.parametrize("make", [CascadedSDF, PlainSDF])
def test_sphere_initialisation(make):
    """Geometric init is a sphere of radius 0.5 only statistically (exact at infinite width)."""
    torch.manual_seed(0)
    net = make()
    surface = torch.nn.functional.normalize(torch.randn(500, 3), dim=-1) * 0.5
    sdf, feat = net(surface)
    assert sdf.shape == (500,) and feat.shape == (500, 64)
    assert sdf.abs().mean() < 0.1
    assert net(torch.zeros(1, 3))[0].item() < -0.2
    assert (net(torch.nn.functional.normalize(torch.randn(500, 3), dim=-1))[0] > 0).float().mean() > 0.95


def _randomise_fine(net: CascadedSDF) -> None:
    torch.manual_seed(1)
    with torch.no_grad():
        net.fine[-1].weight.normal_(0, 0.1)
        net.fine[-1].bias.normal_(0, 0.1)


def test_cascade_stage_one_ignores_fine_block():
    net = CascadedSDF()
    x = torch.rand(64, 3) * 2 - 1
    before, _ = net(x)
    _randomise_fine(net)
    assert net.stage == 1
    torch.testing.assert_close(net(x)[0], before)
    sdf, feat = net(x)
    sdf.sum().backward()
    assert all(p.grad is None for p in net.fine.parameters())


def test_cascade_stage_two_is_coarse_plus_fine_residual():
    net = CascadedSDF()
    x = torch.rand(64, 3) * 2 - 1
    stage1, _ = net(x)
    net.set_stage(2)
    torch.testing.assert_close(net(x)[0], stage1)  # zero-initialised residual: no jump at the switch
    _randomise_fine(net)
    coarse = net.coarse(net.pe_low(x))
    residual = net.fine(torch.cat([net.pe_high(x), coarse[:, 1:]], dim=-1))
    sdf, feat = net(x)
    torch.testing.assert_close(sdf, coarse[:, 0] + residual[:, 0])
    torch.testing.assert_close(feat, coarse[:, 1:] + residual[:, 1:])
    assert not torch.allclose(sdf, stage1)
    assert net.state_dict()["fine_enabled"].item() is True


class _Smooth(torch.nn.Module):
    """s(x) = |x|^2 + sin(x0) * w, gradient 2x + (cos(x0) w, 0, 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(0.7))

    def forward(self, x):
        return (x * x).sum(-1) + torch.sin(x[:, 0]) * self.w, x[:, :2]


@pytest.mark.parametrize("method", ["autograd", "finite_difference"])
def test_gradient_methods_match_the_analytic_gradient(method):
    net = _Smooth()
    x = torch.rand(50, 3) * 2 - 1
    sdf, feat, grad = sdf_and_gradient(net, x, method, fd_eps=1e-3)
    expected = 2 * x + torch.stack([torch.cos(x[:, 0]) * 0.7, 0 * x[:, 0], 0 * x[:, 0]], dim=-1)
    torch.testing.assert_close(grad, expected.detach(), atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(sdf, net(x)[0])
    assert feat.shape == (50, 2)
    grad.sum().backward()  # both methods let the eikonal / normal losses reach the weights
    assert net.w.grad is not None and net.w.grad.abs() > 0


def test_color_network_range_and_field_query():
    col = ColorNetwork()
    x = torch.rand(10, 3)
    out = col(x, torch.nn.functional.normalize(torch.randn(10, 3), dim=-1), torch.randn(10, 3), torch.randn(10, 64))
    assert out.shape == (10, 3) and (out > 0).all() and (out < 1).all()
    field = make_config("fast").field.build()
    q = field.query(x, torch.nn.functional.normalize(torch.randn(10, 3), dim=-1))
    assert q.sdf.shape == (10,) and q.gradient.shape == (10, 3) and q.color.shape == (10, 3)
    assert math.isclose(float(field.variance.inv_s().detach()), math.exp(3.0), rel_tol=1e-5)
