"""Free-space evidence from every frame of the scan, and extraction's carving with it."""

from __future__ import annotations

import numpy as np
from recon_helpers import CENTER, RADIUS, sphere_views

from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.fusion.carve import carve_seen_through
from o2recon_core.mesh import make_grid, marching_cubes_volume
from o2recon_core.scan.seen_through import (NEAREST_PX, SeenThrough, gather_seen_through, nearest_depth_pooled,
                                            pooled_intrinsics)

K = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
WALL = 3.0


def wall_with_a_bar(bar_columns: slice = slice(20, 22)) -> np.ndarray:
    """A wall 3 m away with a 2-pixel-wide bar 1 m away: a chair leg seen from across a room."""
    depth = np.full((K.height, K.width), WALL, np.float32)
    depth[:, bar_columns] = 1.0
    return depth


def evidence(depths: list[np.ndarray], poses: list[np.ndarray]) -> SeenThrough:
    frames = dict(enumerate(depths))
    return gather_seen_through(list(frames), frames.__getitem__, dict(enumerate(poses)), K)


def point_at(u: float, v: float, z: float, pose: np.ndarray = np.eye(4)) -> np.ndarray:
    cam = np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, 1.0])
    return (pose @ cam)[:3]


def test_pooling_keeps_the_nearest_depth_around_every_pixel():
    depth = wall_with_a_bar()
    depth[5, 40] = 0.0  # a dropout is no evidence: the neighbours decide
    for pool in (1, 2, 4):
        pooled = nearest_depth_pooled(depth, pool)
        assert pooled.shape == (len(range(pool // 2, K.height, pool)), len(range(pool // 2, K.width, pool)))
        st = SeenThrough([0], np.eye(4)[None], pooled[None], pooled_intrinsics(K, pool))
        # on the bar's face, and up to NEAREST_PX pixels beside it: the bar decides, not the wall
        for u in range(20 - NEAREST_PX, 22 + NEAREST_PX):
            assert st.votes(point_at(u, 24, 1.0)[None], margin=0.02)[0] == 0, (pool, u)
        # well beside it, 1 m from the camera, the camera saw through to the wall
        assert st.votes(point_at(45, 24, 1.0)[None], margin=0.02)[0] == 1
        assert st.votes(point_at(45, 24, WALL + 0.5)[None], margin=0.02)[0] == 0  # behind the wall: hidden


def test_two_frames_must_see_through_a_point_and_zero_depth_says_nothing():
    poses = [np.eye(4), look_at([0.2, 0.0, 0.0], [0.2, 0.0, 5.0])]
    free_point = np.array([[0.1, 0.0, 1.5]])
    st = evidence([np.full((K.height, K.width), WALL, np.float32)] * 2, poses)
    assert st.votes(free_point)[0] == 2 and st.empty(free_point)[0]
    blind = np.zeros((K.height, K.width), np.float32)
    st = evidence([np.full((K.height, K.width), WALL, np.float32), blind], poses)
    assert st.votes(free_point)[0] == 1 and not st.empty(free_point)[0]
    assert st.empty(free_point, min_frames=1)[0]


def test_evidence_is_capped_at_evenly_spaced_frames():
    depths = {f: np.full((K.height, K.width), WALL, np.float32) for f in range(0, 50, 2)}
    st = gather_seen_through(sorted(depths), depths.__getitem__, {f: np.eye(4) for f in depths}, K, max_frames=5)
    assert st.frame_ids == [0, 12, 24, 36, 48] and st.depths.shape[0] == 5


def test_carving_cuts_a_bulge_back_to_the_seen_surface_and_keeps_what_was_seen():
    """A field that bulges 8 cm past a ball the cameras saw (in front of a wall) is cut back to
    the ball: the carved level set lies within the tolerance and a voxel of the true surface."""
    views = sphere_views(n_views=8, width=96, height=72)
    views.depths[~views.updated_masks] = 2.5
    ids = list(range(len(views)))
    st = gather_seen_through(ids, lambda f: views.depths[f], dict(enumerate(views.poses)), views.intrinsics)
    # every point of the ball's surface is hidden behind its own front or lies on it: never carved
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert not st.empty(CENTER + RADIUS * d, margin=0.02).any()
    bulge = RADIUS + 0.08
    grid = make_grid(CENTER - 0.5, CENTER + 0.5, 64)  # world
    pts = grid.points().reshape(grid.shape + (3,))
    sdf = (np.linalg.norm(pts - CENTER, axis=-1) - bulge).astype(np.float32)
    carved, share = carve_seen_through(sdf, grid, st, margin_m=0.02)
    assert 0 < share < 0.5
    chunked = carve_seen_through(sdf, grid, st, margin_m=0.02, chunk=777)
    np.testing.assert_array_equal(chunked[0], carved)
    assert chunked[1] == share
    assert (carved >= sdf).all()  # carving only ever removes
    mesh = marching_cubes_volume(carved, grid.origin, grid.voxel_size)
    r = np.linalg.norm(np.asarray(mesh.vertices) - CENTER, axis=1)
    sides = np.asarray(mesh.vertices)[:, 2] - CENTER[2] > -0.1  # what the ring of cameras (looking down) sees
    assert np.percentile(r[sides], 95) < RADIUS + 0.02 + 0.01 + grid.voxel_size
    assert np.percentile(r[sides], 5) > RADIUS - grid.voxel_size
    uncarved = marching_cubes_volume(sdf, grid.origin, grid.voxel_size)
    assert np.median(np.linalg.norm(np.asarray(uncarved.vertices) - CENTER, axis=1)) > bulge - grid.voxel_size
