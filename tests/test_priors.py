"""The shape priors (o2recon_core/priors/): mirror planes, support on the floor, their loss terms.

The views are ray-cast analytically: axis-aligned boxes standing on a z = 0 floor, seen by a
ring of cameras from one side, so what is symmetric, what is seen empty and where the floor is
are known exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import pytest
import torch

from o2recon_core.camera import Intrinsics, camera_rays, look_at, ray_z_scale
from o2recon_core.config import make_config
from o2recon_core.priors.observations import evidence
from o2recon_core.priors.support import build_support
from o2recon_core.priors.symmetry import MirrorPlane, detect_mirror_plane, plane_figure
from o2recon_core.progress import QUIET
from o2recon_core.train import losses as L
from o2recon_core.train.prior_terms import ShapePriors
from o2recon_core.views import ObjectViews

Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # (lo, hi) corners

#: A table 0.8 x 0.5 m, 0.7 m high, at (0.3, -0.2): symmetric about x = 0.3 and y = -0.2.
TABLE: list[Box] = [((-0.1, -0.45, 0.66), (0.7, 0.05, 0.7))] + [
    ((x - 0.03, y - 0.03, 0.0), (x + 0.03, y + 0.03, 0.66)) for x in (-0.05, 0.65) for y in (-0.4, 0.0)]
#: No mirror plane: a low slab with a tall post at one end and a block off one side.
ODD: list[Box] = [((-0.1, -0.45, 0.0), (0.7, 0.05, 0.2)), ((0.5, -0.45, 0.2), (0.7, -0.25, 0.9)),
                  ((-0.1, 0.05, 0.0), (0.2, 0.35, 0.45))]


def _hit_boxes(o: np.ndarray, d: np.ndarray, boxes: list[Box]) -> np.ndarray:
    """Ray parameter of the nearest box hit per ray (inf: none)."""
    best = np.full(len(o), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for lo, hi in boxes:
            t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
            near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
            hit = (near <= far) & (far > 0)
            best = np.where(hit & (near < best), np.maximum(near, 0), best)
    return best


def box_views(boxes: list[Box], n_views: int = 8, width: int = 64, height: int = 48,
              arc_deg: float = 140.0, occluders: tuple[Box, ...] = ()) -> ObjectViews:
    """Depth, masks and colours of `boxes` on a floor (z = 0) from a ring of cameras on one side,
    behind `occluders` (not the object): the visible masks are what the cameras see of the boxes,
    the updated masks their whole silhouettes (what a perfect in-painting gives)."""
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return solid_views(lambda o, d: _hit_boxes(o, d, boxes), lo, hi, n_views, width, height, arc_deg, occluders)


def solid_views(hit: Callable[[np.ndarray, np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray,
                n_views: int = 8, width: int = 64, height: int = 48, arc_deg: float = 140.0,
                occluders: tuple[Box, ...] = ()) -> ObjectViews:
    """`box_views` for any solid within [lo, hi] whose `hit(origins, directions)` gives each ray's
    nearest hit parameter (inf: none)."""
    K = Intrinsics(fx=width * 0.8, fy=width * 0.8, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    center = (lo + hi) / 2
    poses, depths, masks, amodal, colors = [], [], [], [], []
    for a in np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, n_views)) - np.pi / 2:
        pose = look_at(center + np.array([2.2 * np.cos(a), 2.2 * np.sin(a), 1.0]), center)
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        o, d = camera_rays(K, pose, u.ravel(), v.ravel())
        t_obj = hit(o, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_floor = np.where(d[:, 2] < 0, -o[:, 2] / d[:, 2], np.inf)
        t = np.minimum(np.minimum(t_obj, t_floor), _hit_boxes(o, d, list(occluders)))
        z = np.where(np.isfinite(t), t * ray_z_scale(d, pose), 0.0)
        obj = t_obj <= t
        poses.append(pose)
        depths.append(z.reshape(height, width).astype(np.float32))
        masks.append(obj.reshape(height, width))
        amodal.append(((t_obj <= t_floor) & np.isfinite(t_obj)).reshape(height, width))  # not the sky
        colors.append(np.where(obj[:, None], [200, 60, 40], [90, 90, 90]).reshape(height, width, 3).astype(np.uint8))
    m = np.stack(masks)
    return ObjectViews(object_id=1, label="table", scene_path="", frame_ids=list(range(n_views)), intrinsics=K,
                       poses=np.stack(poses), colors=np.stack(colors), depths=np.stack(depths), visible_masks=m,
                       updated_masks=np.stack(amodal), center=center, scale=float(np.linalg.norm(hi - lo) / 2))


def test_evidence_tells_seen_empty_from_hidden() -> None:
    views = box_views(TABLE)
    # above the table top (seen through), on the open floor (another surface), inside the top
    ev = evidence(views, np.array([[0.3, -0.2, 1.0], [0.3, -1.2, 0.01], [0.3, -0.2, 0.68]]))
    assert ev.empty.tolist() == [True, True, False]
    assert ev.in_mask[2] > 0


def test_a_symmetric_table_has_a_confident_plane_an_odd_shape_has_none(tmp_path) -> None:
    plane = detect_mirror_plane(box_views(TABLE), tolerance=0.03)
    assert plane is not None and plane.confident, plane
    assert abs(plane.normal[2]) < 1e-9  # vertical plane
    # one of the table's two planes: x = 0.3 or y = -0.2
    axis = int(np.argmax(np.abs(plane.normal[:2])))
    assert abs(plane.normal[axis]) > 0.99
    assert abs(plane.offset / plane.normal[axis] - (0.3, -0.2)[axis]) < 0.02
    assert plane.color_holds
    odd = detect_mirror_plane(box_views(ODD), tolerance=0.03)
    assert odd is not None and not odd.confident, odd
    assert odd.confidence < plane.confidence
    png = plane_figure(box_views(TABLE), plane, tmp_path / "plane.png", floor=0.0)
    assert png.stat().st_size > 1000


def test_the_plane_follows_the_scans_up_direction() -> None:
    """The same table with the world turned y-up: the plane found contains the new up."""
    views = box_views(TABLE)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # z-up -> y-up
    poses = views.poses.copy()
    poses[:, :3, :3] = R @ poses[:, :3, :3]
    poses[:, :3, 3] = poses[:, :3, 3] @ R.T
    turned = dataclasses.replace(views, poses=poses, center=R @ views.center, info={"up": [0.0, 1.0, 0.0]})
    plane = detect_mirror_plane(turned, tolerance=0.03)
    assert plane is not None and plane.confident
    assert abs(plane.normal[1]) < 1e-9


def test_the_plane_in_the_fields_rotated_frame_mirrors_the_same_points() -> None:
    """Reflecting in the world then normalising = normalising then reflecting in the plane's
    normalised form, with the canonical frame's rotation (views.rotation) in between."""
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    center, scale = np.array([0.4, -1.2, 0.5]), 0.8
    plane = MirrorPlane(np.array([0.6, 0.8, 0.0]), 0.3, support=1.0, conflict=0.0, color_error=0.0)
    normal, offset = plane.normalized(center, scale, rotation)
    pts = np.random.default_rng(0).normal(size=(50, 3))
    norm = lambda x: (x - center) @ rotation.T / scale  # noqa: E731
    xn = norm(pts)
    mirrored = xn - 2.0 * (xn @ normal - offset)[:, None] * normal
    np.testing.assert_allclose(mirrored, norm(plane.reflect(pts)), atol=1e-9)


def test_support_candidates_lie_where_the_floor_is_not_seen() -> None:
    views = dataclasses.replace(box_views(TABLE), info={"floor": 0.0})
    support, why = build_support(views, radius_norm=1.0)
    assert support is not None, why
    assert support.floor == 0.0 and support.floor_source == "views.info"
    assert np.allclose(support.contact[:, 2], 0.015)
    # all of them are either at the legs (seen, inside the masks) or in space the views do not see
    ev = evidence(views, support.contact)
    assert not ev.empty.any()
    # the open floor in front of the table (seen) has none
    front = (support.contact[:, 1] < -0.5)
    assert not front.any()
    assert len(set(support.quadrant.tolist())) == 4
    # an object floating 0.5 m above the floor does not stand on it
    lifted = [((lo[0], lo[1], lo[2] + 0.5), (hi[0], hi[1], hi[2] + 0.5)) for lo, hi in ODD]
    none, why = build_support(dataclasses.replace(box_views(lifted), info={"floor": 0.0}), radius_norm=1.0)
    assert none is None and "not standing" in why


#: A bookshelf 0.6 x 0.4 x 1.2 m on the floor, and a 0.8 m high wall around its front and sides
#: that hides its lower part from every camera (a sofa in front of a bookshelf).
BOOKSHELF: list[Box] = [((0.0, -0.3, 0.0), (0.6, 0.1, 1.2))]
LOW_WALL = (((-0.6, -0.8, 0.0), (1.2, -0.7, 0.8)), ((-0.6, -0.7, 0.0), (-0.5, 0.4, 0.8)),
            ((1.1, -0.7, 0.0), (1.2, 0.4, 0.8)))


def test_an_object_hidden_down_to_the_floor_stands_on_it_a_hidden_hanging_one_does_not() -> None:
    """Standing comes from the evidence, not from the visible bottom's height: the masks of a
    bookshelf hidden behind a low wall reach the floor; those of one hanging above it do not."""
    views = dataclasses.replace(box_views(BOOKSHELF, occluders=LOW_WALL, arc_deg=60), info={"floor": 0.0})
    support, why = build_support(views, radius_norm=1.0)
    assert support is not None, why
    assert support.gap_m > 0.35  # the visible bottom is high: the old rule refused it
    assert support.standing == "masks reach the floor" and support.floor_claimed > 0.5
    assert support.to_json()["standing"] == "masks reach the floor"
    hanging = [((0.0, -0.3, 0.9), (0.6, 0.1, 1.8))]
    views = dataclasses.replace(box_views(hanging, occluders=LOW_WALL, arc_deg=60), info={"floor": 0.0})
    none, why = build_support(views, radius_norm=1.0)
    assert none is None and "not standing" in why and "claim 0%" in why


def test_priors_report_and_terms(tmp_path) -> None:
    views = dataclasses.replace(box_views(TABLE), info={"floor": 0.0})
    cfg = make_config("fast", ["loss.symmetry=1", "loss.symmetry_color=0.5", "loss.support=1"])
    priors = ShapePriors.create(views, cfg, tmp_path, torch.device("cpu"), QUIET)
    assert priors.report["symmetry"]["status"] == "on" and priors.report["support"]["status"] == "on"
    assert (tmp_path / "priors" / "priors.json").is_file() and (tmp_path / "priors" / "symmetry.png").is_file()
    field = cfg.field.build()
    terms = priors.terms(field, cfg, torch.Generator().manual_seed(0))
    assert set(terms) == {"symmetry", "symmetry_color", "support"}
    sum(terms.values()).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in field.parameters())
    # symmetry and support are off by default; planes, the solid box, the chair, the shelf and the
    # turned solid on
    off = make_config("fast", ["priors.planes=false", "loss.solid_box=0", "loss.chair=0", "loss.shelf=0",
                               "loss.sofa=0", "loss.turned=0"])
    silent = ShapePriors.create(views, off, tmp_path / "off", torch.device("cpu"), QUIET)
    assert silent.report == {} and silent.terms(field, off, torch.Generator()) == {}


def test_symmetry_loss_moves_the_side_that_differs() -> None:
    a = torch.tensor([0.0, 0.05, 0.5])
    b = torch.tensor([0.1, 0.05, 0.9], requires_grad=True)
    loss = L.symmetry_loss(a, b, truncation=0.16)
    assert loss.item() == pytest.approx(0.05)  # the far-field pair (0.5, 0.9) does not count
    loss.backward()
    assert b.grad[0] > 0 and b.grad[2] == 0


def test_contact_and_below_floor_losses() -> None:
    s = torch.tensor([0.2, 0.1, -0.01, 0.3], requires_grad=True)
    group = torch.tensor([0, 0, 1, 1])
    loss = L.contact_loss(s, group, 4)
    assert loss.item() == pytest.approx(0.05)  # group 0's closest point is 0.1 outside; group 1 touches
    loss.backward()
    assert s.grad.tolist() == pytest.approx([0.0, 0.5, 0.0, 0.0])
    assert L.below_floor_loss(torch.tensor([0.05, 0.0]), torch.tensor([0.02, 0.02])).item() == pytest.approx(0.01)


def test_training_with_the_priors_resumes_exactly(tmp_path) -> None:
    """The priors' draws use the trainer's generator: stopping and resuming changes nothing."""
    from test_trainer import _state, tiny_config

    from o2recon_core.train.trainer import Trainer

    views = dataclasses.replace(box_views(TABLE, n_views=4, width=24, height=18), info={"floor": 0.0})
    on = {"loss.symmetry": 1.0, "loss.symmetry_color": 0.5, "loss.support": 1.0, "priors.symmetry_samples": 32,
          "priors.support_samples": 32}
    straight = Trainer(views, tiny_config(4, **on), tmp_path / "a")
    result = straight.train()
    assert {"symmetry", "symmetry_color", "support"} <= set(result.losses)
    Trainer(views, tiny_config(2, **on), tmp_path / "b").train()
    resumed = Trainer(views, tiny_config(4, **on), tmp_path / "b")
    resumed.train(resume=True)
    a, b = _state(straight), _state(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
