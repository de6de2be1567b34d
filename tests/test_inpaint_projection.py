"""Mask projection: z > 0, the free-space check, splat footprints and the depth trim after dilation."""

import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.inpaint.projection import (NO_DEPTH, clean_projected, source_points, splat_points,
                                             unsupported_by)

K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
TARGET = camera.look_at([0.0, -3.0, 1.0], [0.0, 0.0, 1.0])  # looks along +y; depth = y + 3


def patch(y: float, half: float = 0.2, n: int = 15) -> np.ndarray:
    """A square of points in the plane at world y, centred on the target's optical axis."""
    s = np.linspace(-half, half, n)
    x, z = np.meshgrid(s, 1.0 + s)
    return np.stack([x.ravel(), np.full(x.size, y), z.ravel()], axis=1)


def test_free_space_check_drops_points_the_target_sees_through_and_keeps_hidden_ones():
    points = patch(0.0)  # 3 m in front of the target camera
    size = np.full(len(points), 0.03)
    wall_behind = np.full((48, 64), 4.0, np.float32)  # the target sees a wall 1 m behind the object
    wall_front = np.full((48, 64), 2.0, np.float32)  # an occluder 1 m in front of it
    plain = splat_points(points, size, K, TARGET, None)
    assert plain.hit.sum() > 60  # plain projection marks the patch ...
    seen_through = splat_points(points, size, K, TARGET, wall_behind)
    assert not seen_through.hit.any()  # ... but the target saw empty space there: all dropped
    assert seen_through.rejected >= plain.hit.sum()
    hidden = splat_points(points, size, K, TARGET, wall_front)
    np.testing.assert_array_equal(hidden.hit, plain.hit)  # behind the occluder: exactly what to recover
    assert np.allclose(hidden.zbuf[hidden.hit], 3.0)
    invalid = splat_points(points, size, K, TARGET, np.zeros((48, 64), np.float32))
    np.testing.assert_array_equal(invalid.hit, plain.hit)  # no measurement, no evidence against


def test_free_space_check_tolerates_noise_at_the_surface():
    points = patch(0.0)
    near_surface = np.full((48, 64), 3.06, np.float32)  # 6 cm behind: within margin + sensor noise
    assert splat_points(points, np.full(len(points), 0.03), K, TARGET, near_surface).hit.any()


def test_points_behind_the_camera_are_dropped():
    behind = patch(-6.0)  # 3 m behind the target camera: would splat mirrored onto the image
    uv, z = camera.project(behind, K, TARGET)
    assert (z < 0).all() and ((uv[:, 0] >= 0) & (uv[:, 0] < 64)).any()
    result = splat_points(behind, np.full(len(behind), 0.03), K, TARGET, None)
    assert result.behind == len(behind) and not result.hit.any()


def test_splat_footprint_leaves_no_holes_when_the_target_is_closer():
    source = camera.look_at([0.0, -5.0, 1.0], [0.0, 0.0, 1.0])  # 5 m from the plane y = 0
    near = camera.look_at([0.0, -1.5, 1.0], [0.0, 0.0, 1.0])  # 1.5 m: the patch appears 3.3x larger
    depth = np.zeros((48, 64), np.float32)
    depth[18:30, 26:38] = 5.0
    points, size = source_points(depth, depth > 0, K, source)
    footprint = splat_points(points, size, K, near, None)
    single = splat_points(points, np.zeros(len(points)), K, near, None)  # one pixel per point
    vv, uu = np.nonzero(footprint.hit)
    box = footprint.hit[vv.min():vv.max() + 1, uu.min():uu.max() + 1]
    assert box.all() and box.size >= 36 * 36
    assert single.hit.sum() < 0.2 * footprint.hit.sum()  # the release's single-pixel splat is sparse


def test_clean_up_dilation_is_trimmed_where_the_target_sees_background_behind():
    hit = np.zeros((48, 64), bool)
    hit[14:34, 22:42] = True
    zbuf = np.where(hit, 3.0, NO_DEPTH).astype(np.float32)
    sensor = np.full((48, 64), 2.0, np.float32)  # left: occluder in front (object may hide behind)
    sensor[:, 42:] = 6.0  # right of the projected blob: a far wall seen behind the object
    visible = np.zeros_like(hit)
    args = (5, (5, 5, 3), (5, 5, 3))
    untrimmed = clean_projected(hit, zbuf, visible, None, *args)
    trimmed = clean_projected(hit, zbuf, visible, sensor, *args)
    assert untrimmed[:, 42:].any() and not trimmed[:, 42:].any()
    np.testing.assert_array_equal(trimmed[:, :42], untrimmed[:, :42])
    assert trimmed[24, 15]  # dilation over the occluder stays: it may be hidden object


def test_clean_up_subtracts_the_visible_mask_before_the_context_dilation():
    visible = np.zeros((48, 64), bool)
    visible[10:38, 10:40] = True
    hit = np.zeros_like(visible)
    hit[12:36, 12:38] = True  # a projection entirely inside the visible mask adds nothing
    no_depth = np.full((48, 64), NO_DEPTH, np.float32)
    assert not clean_projected(hit, no_depth, visible, None, 5, (3,), (3,)).any()
    hit[12:36, 38:46] = True  # one reaching past it adds the part outside plus a 1 px context band
    out = clean_projected(hit, no_depth, visible, None, 5, (3,), (3,))
    assert out[20, 44] and out[20, 39] and not out[20, 37] and not out[20, 48]


def test_surface_check_drops_points_lying_on_a_seen_surface_that_is_not_the_object():
    points = patch(0.0)
    size = np.full(len(points), 0.03)
    floor_like = np.full((48, 64), 3.01, np.float32)  # the target sees some surface right there
    not_object = np.ones((48, 64), bool)
    on_other = splat_points(points, size, K, TARGET, floor_like, other_surface=not_object)
    assert not on_other.hit.any() and on_other.rejected > 0
    on_object = splat_points(points, size, K, TARGET, floor_like, other_surface=~not_object)
    assert on_object.hit.sum() > 60  # the seen surface is the object itself: consistent
    hidden = splat_points(points, size, K, TARGET, np.full((48, 64), 2.0, np.float32), other_surface=not_object)
    assert hidden.hit.sum() > 60  # behind another surface: hidden, kept
    unflagged = splat_points(points, size, K, TARGET, floor_like, other_surface=not_object,
                             surface_points=np.zeros(len(points), bool))
    assert unflagged.hit.sum() == on_object.hit.sum()  # the check applies only to flagged points


def test_sketch_consensus_flags_only_points_the_other_frame_sees_outside_its_sketch():
    depth = np.full((48, 64), 3.0, np.float32)  # the source (TARGET) sees a plane at y = 0
    region = np.zeros((48, 64), bool)
    region[14:34, 12:52] = True  # sketched: x in about [-1, 1] m
    other = camera.look_at([1.0, -3.0, 1.0], [0.0, 0.0, 1.0])
    points, pix = camera.backproject_depth(depth, K, TARGET, region)
    uv, _ = camera.project(points, K, other)
    left = np.zeros((48, 64), bool)  # the other frame's sketch covers only the plane's x < 0 half
    for (u, v), x in zip(np.round(uv).astype(int), points[:, 0]):
        if x < 0 and 0 <= u < 64 and 0 <= v < 48:
            left[v, u] = True
    assert not unsupported_by(depth, region, K, TARGET, [(np.ones((48, 64), bool), other)]).any()
    flagged = unsupported_by(depth, region, K, TARGET, [(left, other)])
    x_of = np.zeros((48, 64))
    x_of[pix[:, 0], pix[:, 1]] = points[:, 0]
    assert flagged.any() and (flagged <= region).all()
    assert not flagged[region & (x_of < 0)].any()  # supported: kept
    assert flagged[region & (x_of > 0.05)].all()  # the other frame sees them, outside its sketch
    behind = camera.look_at([0.0, 3.0, 1.0], [0.0, 6.0, 1.0])  # the plane is behind this camera
    assert not unsupported_by(depth, region, K, TARGET, [(np.zeros((48, 64), bool), behind)]).any()


def test_projected_depth_is_smoothed_from_the_splat_staircase_and_kept_to_the_region():
    from o2recon_core.inpaint.projection import smooth_projected_depth

    H, W = 40, 60
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    plane = 2.0 + 0.01 * u + 0.005 * v
    zbuf = np.full((H, W), NO_DEPTH, np.float32)
    blocks = (v // 4) * 4, (u // 4) * 4  # one depth per 4x4 splat, as splatting leaves it
    zbuf[5:35, 5:55] = (2.0 + 0.01 * blocks[1] + 0.005 * blocks[0])[5:35, 5:55]
    region = np.zeros((H, W), bool)
    region[10:30, 10:50] = True
    out = smooth_projected_depth(zbuf, region, sigma_px=1.5)
    assert (out[~region] == 0).all() and (out[region] > 0).all()
    inner = region.copy()
    inner[:, :] = False
    inner[12:28, 12:48] = True
    raw_step = np.abs(np.diff(zbuf[20, 12:48])).max()
    smooth_step = np.abs(np.diff(out[20, 12:48])).max()
    assert smooth_step < 0.5 * raw_step  # the staircase's jumps are spread out
    assert np.abs(out[inner] - plane[inner]).max() < 0.03  # and it stays on the surface
    assert not smooth_projected_depth(np.full((H, W), NO_DEPTH, np.float32), region).any()
