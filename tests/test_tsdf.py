"""TSDF baseline: analytic sphere views (tests/recon_helpers.py) and a generated scene."""

from __future__ import annotations

import numpy as np
import pytest
from recon_helpers import CENTER, RADIUS, sphere_views

from o2recon_core.baselines.tsdf import fuse_object
from o2recon_core.camera import backproject_depth
from o2recon_core.errors import O2ReconError
from o2recon_core.evaluate import sample_surface, score


@pytest.fixture(scope="module")
def views():
    """Updated masks show the whole sphere; visible masks lose its +x half, as behind an occluder."""
    v = sphere_views(n_views=8, width=80, height=60)
    for i in range(len(v)):
        points, vu = backproject_depth(v.depths[i], v.intrinsics, v.poses[i], v.updated_masks[i])
        hidden = vu[points[:, 0] > CENTER[0]]
        v.visible_masks[i, hidden[:, 0], hidden[:, 1]] = False
    return v


def test_fused_sphere_lies_on_the_sphere_in_world_coordinates(views):
    mesh = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(radii - RADIUS).max() < 0.02  # within a voxel
    assert np.median(np.abs(radii - RADIUS)) < 0.005
    # the ring of cameras (pitched down 0.3) never sees the bottom: it stays open, not walled off
    assert not mesh.is_watertight
    assert mesh.vertices[:, 2].min() > CENTER[2] - RADIUS + 0.02


def test_colours_come_from_the_observed_pixels(views):
    mesh = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    normals = (mesh.vertices - CENTER) / RADIUS
    expected = (normals * 0.5 + 0.5) * 255  # sphere_views shades pixels by their normal
    err = np.abs(mesh.visual.vertex_colors[:, :3].astype(float) - expected)
    assert np.median(err) < 12


def test_visible_masks_leave_the_hidden_part_out(views):
    partial = fuse_object(views, voxel_size=0.02)
    full = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    assert len(partial.faces) < 0.8 * len(full.faces)
    rng = np.random.default_rng(0)
    gt = sample_surface(full, 20_000, rng)
    m_partial, m_full = score(sample_surface(partial, 20_000, rng), gt), score(sample_surface(full, 20_000, rng), gt)
    assert m_full["fscore"] > 0.95
    assert m_partial["precision"] > 0.95 and m_partial["recall"] < m_full["recall"] - 0.1


def test_no_depth_in_the_masks_is_a_clear_error(views):
    empty = sphere_views(n_views=2, width=16, height=12)
    empty.visible_masks[:] = False
    with pytest.raises(O2ReconError, match="no valid depth"):
        fuse_object(empty)
