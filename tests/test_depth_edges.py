"""Flying pixels: the sensor model makes them at depth edges, the depth-edge filter removes them,
keeps thin real structure, and fusion makes no surface of them (issue 23, item 7)."""

from __future__ import annotations

import numpy as np
import pytest

from scipy.spatial import cKDTree

from o2recon_core.camera import Intrinsics, camera_rays, look_at, ray_z_scale
from o2recon_core.evaluate import sample_surface
from o2recon_core.fusion.tsdf import fuse_object
from o2recon_core.scan.depth_edges import drop_depth_edges, unreliable_depth
from o2recon_core.synth.noise import DepthNoise
from o2recon_core.views import ObjectViews

NEAR, FAR = 1.5, 3.0
EDGE = 320  # the step's first near column
#: Only the edge model: no disparity noise, no random holes.
EDGES_ONLY = DepthNoise(sigma_disparity_px=0.0, subpixel=1e-6, dropout_prob=0.0, blobs_per_frame=0.0,
                        projector_shadow=False)


def _step(h: int = 200, w: int = 640) -> np.ndarray:
    """A near surface right of column EDGE in front of a far wall, on a ScanNet-wide image."""
    z = np.full((h, w), FAR)
    z[:, EDGE:] = NEAR
    return z


def _between(z: np.ndarray) -> np.ndarray:
    """Depth clearly between the two surfaces: a flying pixel."""
    return (z > NEAR * 1.04) & (z < FAR * 0.96)


def test_flying_pixels_appear_at_edges_1_to_2_px_wide_and_not_on_flat_interiors():
    z = _step()
    noisy = EDGES_ONLY.apply(z, np.ones_like(z), np.random.default_rng(0))
    flying, dropped = _between(noisy), noisy == 0
    cols = np.flatnonzero(flying.any(axis=0) | dropped.any(axis=0))
    assert cols.min() >= EDGE - 2 and cols.max() <= EDGE + 1  # within 2 px of the jump
    assert flying[:, [EDGE - 1, EDGE]].mean() > 0.3 and dropped[:, [EDGE - 1, EDGE]].mean() > 0.3
    assert 0.1 < (flying | dropped)[:, [EDGE - 2, EDGE + 1]].mean() < 0.9  # the second pixel: sometimes
    interior = np.ones(z.shape, bool)
    interior[:, EDGE - 2:EDGE + 2] = False
    np.testing.assert_array_equal(noisy[interior], z[interior])
    # a slanted plane has no jump anywhere: no flying pixel, nothing dropped
    plane = np.linspace(1.0, 1.4, 640)[None].repeat(200, axis=0)
    np.testing.assert_allclose(EDGES_ONLY.apply(plane, np.ones_like(plane), np.random.default_rng(1)), plane,
                               atol=1e-5)


def test_the_projector_shadow_drops_a_band_as_wide_as_the_disparity_step():
    z = _step()
    fx = 577.87
    noisy = DepthNoise(dropout_prob=0.0, blobs_per_frame=0.0).apply(z, np.ones_like(z), np.random.default_rng(0), fx)
    band = fx * 0.075 * (1 / NEAR - 1 / FAR)  # 14.4 px left of the near surface
    assert (noisy[:, EDGE - int(band) + 1:EDGE - 2] == 0).all()
    assert (noisy[:, :EDGE - int(band) - 2] > 0).all() and (noisy[:, EDGE + 2:] > 0).all()
    # the same geometry at a quarter of the focal length: a quarter of the width
    assert DepthNoise().shadow(z, fx / 4)[0].sum() == pytest.approx(band / 4, abs=1)


def test_the_filter_removes_the_flying_pixels_of_a_step_edge():
    z = _step()
    noisy = DepthNoise(projector_shadow=False, dropout_prob=0.0, blobs_per_frame=0.0).apply(
        z, np.ones_like(z), np.random.default_rng(2))
    assert _between(noisy).sum() > 150
    kept = drop_depth_edges(noisy, 0.04)
    # all but the rare pair of flying pixels 3 px from the near side that agree with each other
    assert _between(kept).sum() <= 0.05 * _between(noisy).sum()
    interior = np.ones(z.shape, bool)
    interior[:, EDGE - 5:EDGE + 3] = False
    assert (kept[interior] > 0).mean() > 0.999  # sensor noise on a flat wall is no edge
    assert not unreliable_depth(noisy, 0.0).any()  # 0 turns the filter off


def test_the_filter_drops_the_far_side_within_two_pixels_and_keeps_the_near_side():
    depth = np.full((6, 9), 3.0, np.float32)
    depth[:, :4] = 1.0  # a near object on the left
    depth[2, 4] = 2.0  # a flying pixel between the two surfaces
    depth[4, 1] = 0.0  # a hole
    flagged = unreliable_depth(depth, 0.04, radius=2)
    assert flagged[:, 4:6].all()  # the flying pixel, and background within 2 px of the object
    assert not flagged[:, :4].any()  # the near side (the object's silhouette) and the hole's neighbours stay
    assert not flagged[:, 7:].any()  # column 6: within 2 px of the flying pixel, behind it
    lone = np.zeros((5, 5), np.float32)
    lone[2, 2] = 2.0
    assert unreliable_depth(lone, 0.04)[2, 2]  # no neighbour at its depth: a stray pixel


@pytest.mark.parametrize("width", [2, 3])
def test_the_filter_keeps_a_thin_slat_in_front_of_a_far_wall(width: int):
    z = np.full((40, 40), FAR)
    z[5:35, 20:20 + width] = 1.2  # a slat 2-3 px wide
    noise = DepthNoise(projector_shadow=False, dropout_prob=0.0, blobs_per_frame=0.0, edge_second_px_prob=0.0)
    rng = np.random.default_rng(3)
    noisy = np.where(z < 2, z + rng.normal(0, 0.004, z.shape), noise.apply(z, np.ones_like(z), rng))
    kept = drop_depth_edges(noisy.astype(np.float32), 0.04)
    assert (kept[5:35, 20:20 + width] > 0).all()  # every slat pixel, its ends included


def _fence_views(flying: bool, n_views: int = 5, w: int = 640, h: int = 480) -> tuple[ObjectViews, np.ndarray]:
    """Vertical slats 3 cm wide with 5 cm gaps in the plane y = 0 (x in [-0.2, 0.2], z in
    [0, 0.4]; about 14 px wide), a wall at y = 1.2, seen from y = -1.2 at several angles; with
    `flying`, every edge pixel of the sensor model flies. Returns the views and the slats' x."""
    K = Intrinsics(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2, w, h)
    slats = np.array([[-0.2 + i * 0.08, -0.2 + i * 0.08 + 0.03] for i in range(6)])
    noise = DepthNoise(sigma_disparity_px=0.0, subpixel=1e-6, dropout_prob=0.0, blobs_per_frame=0.0,
                       projector_shadow=False, edge_drop_prob=0.0)
    poses, depths, masks = [], [], []
    for k in range(n_views):
        eye = np.array([-0.5 + k * 0.25, -1.2, 0.3])
        pose = look_at(eye, np.array([0.0, 0.0, 0.2]))
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        o, d = camera_rays(K, pose, u.ravel(), v.ravel())
        t_fence = -o[:, 1] / d[:, 1]
        p = o + t_fence[:, None] * d
        on_slat = ((p[:, 0, None] >= slats[:, 0]) & (p[:, 0, None] <= slats[:, 1])).any(axis=1)
        on_slat &= (p[:, 2] >= 0.0) & (p[:, 2] <= 0.4)
        t = np.where(on_slat, t_fence, (1.2 - o[:, 1]) / d[:, 1])
        z = (t * ray_z_scale(d, pose)).reshape(h, w)
        noisy = noise.apply(z, np.ones_like(z), np.random.default_rng(k), K.fx) if flying else z
        poses.append(pose)
        depths.append(noisy.astype(np.float32))
        masks.append(on_slat.reshape(h, w))
    m = np.stack(masks)
    views = ObjectViews(object_id=1, label="fence", scene_path="", frame_ids=list(range(n_views)), intrinsics=K,
                        poses=np.stack(poses), colors=np.full((n_views, h, w, 3), 128, np.uint8),
                        depths=np.stack(depths), visible_masks=m, updated_masks=m.copy(),
                        center=np.array([0.0, 0.0, 0.2]), scale=0.3)
    return views, slats


def test_fused_flying_pixels_make_no_surface_behind_the_slats():
    views, slats = _fence_views(flying=True)
    raw = fuse_object(views, voxel_size=0.01)
    views.depths = np.stack([drop_depth_edges(d, 0.04) for d in views.depths])  # as objects.py loads them
    filtered = fuse_object(views, voxel_size=0.01)
    clean = fuse_object(_fence_views(flying=False)[0], voxel_size=0.01)

    def behind_in_gaps(mesh) -> int:
        p = mesh.vertices
        in_gap = ~((p[:, 0, None] >= slats[:, 0] - 0.01) & (p[:, 0, None] <= slats[:, 1] + 0.01)).any(axis=1)
        in_gap &= (p[:, 0] > slats[0, 1]) & (p[:, 0] < slats[-1, 0]) & (p[:, 2] > 0.02) & (p[:, 2] < 0.38)
        return int((in_gap & (p[:, 1] > 0.01)).sum())

    def slats_covered(mesh) -> float:
        """Share of the slats' faces within 1 cm of the mesh."""
        x, z = np.meshgrid(np.concatenate([np.linspace(a, b, 7) for a, b in slats]), np.linspace(0.01, 0.39, 40))
        faces = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
        dist, _ = cKDTree(sample_surface(mesh, 50_000, np.random.default_rng(0))).query(faces)
        return float((dist < 0.01).mean())

    assert behind_in_gaps(clean) == 0 and behind_in_gaps(raw) > 100  # the flying pixels would be surface
    assert behind_in_gaps(filtered) == 0
    assert slats_covered(clean) > 0.95 and slats_covered(filtered) > 0.9  # the slats themselves stay

