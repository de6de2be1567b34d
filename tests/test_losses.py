"""Each loss on hand-computed values."""

import math

import torch

from o2recon_core.train import losses as L


def test_color_loss_is_per_ray_l1_over_the_mask():
    pred = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.2, 0.2, 0.2]])
    target = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.0, 0.2, 0.4]])
    mask = torch.tensor([True, False, True])
    assert math.isclose(float(L.color_loss(pred, target, mask)), (1.5 + 0.4) / 2, rel_tol=1e-6)
    assert float(L.color_loss(pred, target, torch.zeros(3, dtype=torch.bool))) == 0.0


def test_silhouette_bce():
    op = torch.tensor([0.5, 0.9, 0.0])
    mask = torch.tensor([True, False, False])
    expected = (math.log(2) + -math.log(0.1) + -math.log(1 - 1e-3)) / 3
    assert math.isclose(float(L.silhouette_loss(op, mask)), expected, rel_tol=1e-4)


def test_eikonal_is_l1_of_the_norm_error():
    g = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.5, 0.0]])
    assert math.isclose(float(L.eikonal_loss(g)), (4.0 + 0.0 + 0.5) / 3, rel_tol=1e-6)


def test_depth_loss_only_on_valid_rays():
    pred = torch.tensor([1.0, 2.0, 3.0])
    target = torch.tensor([1.5, 0.0, 2.0])
    valid = torch.tensor([True, False, True])
    assert math.isclose(float(L.depth_loss(pred, target, valid)), 0.75, rel_tol=1e-6)


def test_normal_loss_angular():
    pred = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    prior = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    valid = torch.tensor([True, True, True, False])
    assert math.isclose(float(L.normal_loss(pred, prior, valid)), (0.0 + 1.0 + 2.0) / 3, rel_tol=1e-6)


def test_sdf_band_and_free_space_terms():
    t = torch.tensor([[0.5, 0.9, 1.0, 1.1, 1.5], [0.5, 0.9, 1.0, 1.1, 1.5]])
    sdf = torch.tensor([[0.1, 0.1, 0.05, -0.1, 0.3], [9.0, 9.0, 9.0, 9.0, 9.0]])
    surface = torch.tensor([1.0, 1.0])
    valid = torch.tensor([True, False])  # the second ray has no observed depth
    # band: targets 0.1, 0, -0.1 vs 0.1, 0.05, -0.1; behind the band (t=1.5) nothing is known
    assert math.isclose(float(L.sdf_band_loss(sdf, t, surface, valid, 0.16)), 0.05 / 3, rel_tol=1e-5)
    # front: only t=0.5 (0.5 in front) with sdf 0.1 < 0.16
    assert math.isclose(float(L.free_space_loss(sdf, t, surface, valid, 0.16)), 0.16 - 0.1, rel_tol=1e-5)
    both = torch.tensor([True, True])  # the second ray's sdf 9 >= truncation: no penalty, but counted
    assert math.isclose(float(L.free_space_loss(sdf, t, surface, both, 0.16)), 0.06 / 2, rel_tol=1e-5)


def test_linear_warmup():
    assert L.linear_warmup(0, 100) == 0.0 and L.linear_warmup(50, 100) == 0.5
    assert L.linear_warmup(500, 100) == 1.0 and L.linear_warmup(3, 0) == 1.0
