"""The object's TSDF volume as a queryable SDF: lookups, training targets and the extraction blend."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from recon_helpers import CENTER, RADIUS, hide_positive_x, sphere_views

from o2recon_core.camera import look_at
from o2recon_core.config import Config
from o2recon_core.fusion.blend import keep_observed, snap_to_solid, vertex_observation
from o2recon_core.fusion.tsdf import fuse_views
from o2recon_core.mesh import marching_cubes_volume
from o2recon_core.train.extract import extraction_grid
from o2recon_core.train.observed import ObservedSDF

FULL = Config().fusion.full_weight


@pytest.fixture(scope="module")
def half_seen():
    """A ball whose +x half no camera's visible mask shows (as behind an occluder), in front of
    a background 2.5 m from every camera."""
    v = sphere_views(n_views=8, width=96, height=72)
    v.depths[~v.updated_masks] = 2.5
    return hide_positive_x(v)


def test_the_volume_samples_the_signed_distance_to_what_was_seen(half_seen):
    vol = fuse_views(half_seen, voxel_size=0.01)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    d[:, 0] = -np.abs(d[:, 0])  # the seen half
    d[:, 2] = np.clip(d[:, 2], -0.3, None)  # the ring of cameras looks down: skip the bottom
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for offset in (-0.015, 0.0, 0.015):
        sdf, weight, share = vol.sample(CENTER + d * (RADIUS + offset))
        ok = share > 0.999
        assert ok.mean() > 0.8 and (weight[ok] >= 1).all()
        # projective distances: exact on the surface, larger than Euclidean off it (oblique rays)
        if offset == 0:
            assert np.median(np.abs(sdf[ok])) < 0.004
        else:
            assert 0.9 < np.median(sdf[ok] / offset) < 2.0
    _, weight, share = vol.sample(CENTER + np.array([[RADIUS, 0, 0], [0, 0, 0]]) + [[0.0, 0, 0], [5, 5, 5]])
    assert share[1] == 0 and weight[1] == 0  # far away: never observed


def test_fusion_in_chunks_of_voxels_is_the_same_volume(half_seen):
    whole = fuse_views(half_seen, voxel_size=0.01, free_space_m=0.1)
    chunked = fuse_views(half_seen, voxel_size=0.01, free_space_m=0.1, chunk=9_999)  # bounds memory only
    for name in ("tsdf", "weight", "color_sum", "color_weight", "free"):
        np.testing.assert_array_equal(getattr(chunked, name), getattr(whole, name))
    assert whole.weight.max() >= 3


@pytest.mark.parametrize("turned", [False, True])
def test_training_targets_are_the_volume_in_the_fields_frame(half_seen, turned):
    vol = fuse_views(half_seen, voxel_size=0.01)
    center, scale = CENTER + [0.02, -0.01, 0.03], 0.7  # any normalisation
    rotation = look_at([0, 0, 0], [0.4, 1.0, 0.3])[:3, :3].T if turned else np.eye(3)  # any object frame
    obs = ObservedSDF(vol, center, scale, "cpu", rotation)
    rng = np.random.default_rng(1)
    world = CENTER + rng.uniform(-1.1, 1.1, size=(2000, 3)) * RADIUS
    target, valid = obs(torch.as_tensor((world - center) @ rotation.T / scale, dtype=torch.float32))
    sdf, _, share = vol.sample(world)
    expect = (share > 0.999) & (np.abs(sdf) < 0.999 * vol.truncation)
    assert expect.sum() > 100
    agree = valid.numpy() == expect
    assert agree.mean() > 0.99  # only float32 rounding at the band's edges may differ
    both = valid.numpy() & expect
    np.testing.assert_allclose(target.numpy()[both] * scale, sdf[both], atol=1e-4)


def test_extraction_keeps_what_was_seen_and_completes_the_rest_without_a_double_surface(half_seen):
    vol = fuse_views(half_seen, voxel_size=0.01, free_space_m=0.1)
    grid = extraction_grid(CENTER, 0.5, 0.01, vol.grid)  # world, on the fusion's lattice
    pts = grid.points()
    # a field that is 4 cm too big all round: the completion a smooth field gives
    field = (np.linalg.norm(pts - CENTER, axis=1) - (RADIUS + 0.04)).reshape(grid.shape)
    blended, share = keep_observed(field, grid, vol, FULL)
    assert 0 < share < 0.5
    chunked = keep_observed(field, grid, vol, FULL, chunk=9_999)  # chunks are bounded memory only
    np.testing.assert_array_equal(chunked[0], blended)
    assert chunked[1] == share
    mesh = marching_cubes_volume(blended, grid.origin, grid.voxel_size)
    world = np.asarray(mesh.vertices)
    r = np.linalg.norm(world - CENTER, axis=1)
    dirs = (world - CENTER) / r[:, None]
    _, weight, share = vol.sample(CENTER + dirs * RADIUS)
    seen = (weight >= 3) & (share == 1)  # directions where enough frames saw the true surface
    hidden = world[:, 0] > CENTER[0] + 0.1
    assert seen.sum() > 100 and hidden.sum() > 100
    fused = np.asarray(vol.mesh().vertices)  # the baseline: what fusion alone makes of the views
    fused_err = np.median(np.abs(np.linalg.norm(fused - CENTER, axis=1) - RADIUS))
    assert np.median(np.abs(r[seen] - RADIUS)) < fused_err + 0.002  # the sensor's surface, not the field's
    # on the fusion's lattice the trusted part of the surface is the fusion's own, vertex for vertex
    _, w, sh = vol.sample(fused)
    trusted = fused[(w >= 3) & (sh == 1) & (fused[:, 0] < CENTER[0] - 0.05)]
    gap, _ = cKDTree(world).query(trusted)
    assert len(trusted) > 100 and np.mean(gap < 1e-6) > 0.9  # the rest: grazing rays truncate
    assert np.median(np.abs(r[hidden] - RADIUS - 0.04)) < 0.004  # the field's completion
    assert (np.abs(r[seen] - RADIUS - 0.04) < 0.01).mean() < 0.002  # no second (field) surface there
    assert len(mesh.split(only_watertight=False)) == 1  # one surface: the fused patch and the completion joined
    # colours: the frames' own where seen, the field's (here black) elsewhere
    col, _ = vertex_observation(np.zeros((len(world), 3)), world, vol, FULL)
    assert col[seen].mean() > 0.2 and np.abs(col[hidden]).max() < 1e-6


def test_a_solids_face_replaces_the_fused_surface_only_where_they_agree() -> None:
    z = np.linspace(-0.1, 0.1, 21)  # 1 cm samples across a face at z = 0
    solid = z.astype(np.float32)
    noisy = (z - 0.008).astype(np.float32)  # the fused face, 8 mm off: within the band
    handle = (z - 0.05).astype(np.float32)  # a detail 5 cm out of the face: beyond it
    seen_empty = np.full_like(solid, 0.05)  # space the sensor saw through: a truncation
    out, share = snap_to_solid(np.stack([noisy, handle, seen_empty]), np.stack([solid] * 3), 0.02)
    crossing = [float(np.interp(0.0, row, z)) for row in out[:2]]
    assert abs(crossing[0]) < 1e-6 and abs(crossing[1] - 0.05) < 1e-6  # the face is the solid's; the handle stays
    assert out[2].min() > 0 and 0 < share < 1  # nothing grows where the sensor saw nothing
