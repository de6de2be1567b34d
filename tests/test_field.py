"""Encoding, feature grid, SDF networks (sphere init, cascade residual and stage switch, what a grid
fine level can fit that the MLP one cannot), gradients, colour."""

import math

import pytest
import torch

from o2recon_core.config import config_from_dict, config_to_dict, make_config
from o2recon_core.errors import ConfigError
from o2recon_core.field.color import ColorNetwork
from o2recon_core.field.encoding import PositionalEncoding
from o2recon_core.field.grid import FeatureGrid, level_resolutions, param_groups
from o2recon_core.field.sdf import CascadedSDF, PlainSDF, sdf_and_gradient


def test_encoding_dims_and_values():
    assert PositionalEncoding(3).out_dims == 21 and PositionalEncoding(6).out_dims == 39
    x = torch.tensor([[0.5, -1.0, 2.0]])
    out = PositionalEncoding(2)(x)
    assert out.shape == (1, 15)
    expected = torch.cat([x, torch.sin(x), torch.cos(x), torch.sin(2 * x), torch.cos(2 * x)], dim=-1)
    torch.testing.assert_close(out, expected)
    assert PositionalEncoding(4, include_input=False)(x).shape == (1, 24)


def test_grid_interpolates_a_linear_function_exactly():
    grid = FeatureGrid(n_levels=3, min_res=4, max_res=9, features=2)
    assert grid.resolutions == [4, 6, 9] and grid.out_dims == 6
    a = torch.tensor([[0.3, -1.2, 0.7], [2.0, 0.5, -0.25]])  # (features, 3)
    b = torch.tensor([0.1, -0.4])
    with torch.no_grad():
        rows = []
        for r in grid.resolutions:
            v = torch.linspace(-1, 1, r)
            vertices = torch.stack(torch.meshgrid(v, v, v, indexing="ij"), dim=-1).reshape(-1, 3)
            rows.append(vertices @ a.T + b)
        grid.table.copy_(torch.cat(rows))
    x = torch.rand(200, 3) * 2 - 1
    x[:3] = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, 0.0]])  # the cube's corners and faces
    torch.testing.assert_close(grid(x), (x @ a.T + b).repeat(1, 3))
    far = torch.tensor([[3.0, -2.0, 0.5]])  # outside the cube: clamped to its surface
    torch.testing.assert_close(grid(far), grid(far.clamp(-1, 1)))


def test_grid_gradients_pass_a_numerical_check():
    """First and second derivatives w.r.t. points and table: the eikonal loss's double backward."""
    torch.manual_seed(0)
    grid = FeatureGrid(n_levels=2, min_res=2, max_res=3, features=2, init_std=1.0).double()
    x = (torch.rand(4, 3, dtype=torch.float64) * 1.8 - 0.9).requires_grad_(True)
    table = grid.table.detach().clone().requires_grad_(True)

    def f(x, table):
        return torch.func.functional_call(grid, {"table": table}, (x,))

    assert torch.autograd.gradcheck(f, (x, table))
    assert torch.autograd.gradgradcheck(f, (x, table))


def test_param_groups_give_grids_their_own_learning_rate_scale():
    mlp = CascadedSDF()
    assert param_groups(mlp, 10.0) == [({"params": list(mlp.parameters())}, 1.0)]
    net = CascadedSDF(fine_encoding=FeatureGrid(2, 4, 8))
    (rest, one), (grids, ten) = param_groups(net, 10.0)
    assert (one, ten) == (1.0, 10.0) and grids == {"params": [net.fine_encoding.table], "fused": True}
    assert len(rest["params"]) + 1 == len(list(net.parameters()))


def test_grid_fine_level_from_settings():
    cfg = make_config("fast", ["field.sdf.fine=grid", "field.sdf.grid_levels=2", "field.sdf.grid_max_res=32",
                               "field.grid_lr_scale=20"])
    assert config_from_dict(config_to_dict(cfg)) == cfg
    encoding = cfg.field.build().sdf.fine_encoding
    assert isinstance(encoding, FeatureGrid) and encoding.resolutions == [16, 32]
    assert isinstance(make_config("fast").field.build().sdf.fine_encoding, PositionalEncoding)
    with pytest.raises(ConfigError):
        make_config("fast", ["field.sdf.fine=hash"])
    with pytest.raises(ConfigError, match="cascade"):
        make_config("fast", ["field.sdf.fine=grid", "field.sdf.cascade=false"]).field.build()
    assert level_resolutions(6, 16, 128) == [16, 24, 37, 56, 84, 128]


def _grid_cascade(**kw) -> CascadedSDF:
    """A cascade with a grid fine level and the same coarse block as `CascadedSDF()` after the same seed."""
    with torch.random.fork_rng():
        grid = FeatureGrid(3, 8, 32)
    return CascadedSDF(fine_encoding=grid, **kw)


@pytest.mark.parametrize("make", [CascadedSDF, _grid_cascade, PlainSDF])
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


@pytest.mark.parametrize("make", [CascadedSDF, _grid_cascade])
def test_cascade_stage_two_is_coarse_plus_fine_residual(make):
    net = make()
    x = torch.rand(64, 3) * 2 - 1
    stage1, _ = net(x)
    net.set_stage(2)
    torch.testing.assert_close(net(x)[0], stage1)  # zero-initialised residual: no jump at the switch
    _randomise_fine(net)
    coarse = net.coarse(net.pe_low(x))
    residual = net.fine(torch.cat([net.fine_encoding(x), coarse[:, 1:]], dim=-1))
    sdf, feat = net(x)
    torch.testing.assert_close(sdf, coarse[:, 0] + residual[:, 0])
    torch.testing.assert_close(feat, coarse[:, 1:] + residual[:, 1:])
    assert not torch.allclose(sdf, stage1)
    assert net.state_dict()["fine_enabled"].item() is True


def _box_sdf(x: torch.Tensor, center: tuple[float, ...], half: tuple[float, ...]) -> torch.Tensor:
    q = (x - torch.tensor(center)).abs() - torch.tensor(half)
    return q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)


SLOTS = (-0.3, 0.0, 0.3)  # x of three 0.05 wide slots through a 0.2 thick slab: 3 cm on a 60 cm-radius chair


def _slotted_slab(x: torch.Tensor) -> torch.Tensor:
    slots = torch.stack([_box_sdf(x, (c, 0, 0), (0.025, 0.7, 0.2)) for c in SLOTS]).min(0).values
    return torch.maximum(_box_sdf(x, (0, 0, 0), (0.6, 0.6, 0.1)), -slots)


def _slab_points(n: int, generator: torch.Generator) -> torch.Tensor:
    return (torch.rand(n, 3, generator=generator) * 1.4 - 0.7) * torch.tensor([1.0, 1.0, 0.3])


def _fit_slotted_slab(net: CascadedSDF) -> tuple[float, float]:
    """150 Adam steps on the SDF of the slab; mean error near it, mean SDF on the slots' mid-planes."""
    net.set_stage(2)
    opt = torch.optim.Adam([{**group, "lr": 1e-3 * scale} for group, scale in param_groups(net, 10.0)])
    g = torch.Generator().manual_seed(1)
    for _ in range(150):
        x = _slab_points(256, g)
        loss = (net(x)[0] - _slotted_slab(x)).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    x = _slab_points(4096, torch.Generator().manual_seed(2))
    mid = torch.stack(torch.meshgrid(torch.tensor(SLOTS), torch.linspace(-0.5, 0.5, 21),
                                     torch.linspace(-0.08, 0.08, 5), indexing="ij"), dim=-1).reshape(-1, 3)
    with torch.no_grad():
        return float((net(x)[0] - _slotted_slab(x)).abs().mean()), float(net(mid)[0].mean())


def test_grid_fine_level_fits_slots_the_mlp_fine_level_closes():
    """The 6-band fine block cannot open 0.05 wide slots (its mid-planes stay inside, target +0.025);
    the grid fine level (2 levels, 24^3 and 48^3) does, with half the error, in the same steps."""
    torch.manual_seed(0)
    mlp_err, mlp_mid = _fit_slotted_slab(CascadedSDF(hidden=32, feature_dims=8))
    torch.manual_seed(0)
    grid_err, grid_mid = _fit_slotted_slab(CascadedSDF(fine_encoding=FeatureGrid(2, 24, 48), hidden=32,
                                                       feature_dims=8))
    assert grid_err < 0.7 * mlp_err
    assert grid_mid > 0 > mlp_mid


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
