"""The turned solid (`priors/turned.py`): a round ottoman whose far side no camera sees is its
seen profile turned round its axis; a box is not made round."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import lru_cache

import numpy as np
from test_priors import TABLE, box_views, solid_views
from test_solid_box import assert_survives_json, assert_trainer_uses_template

from o2recon_core.config import make_config
from o2recon_core.priors.axes import fused_normals, fused_surface
from o2recon_core.priors.turned import Turned, fit_turned
from o2recon_core.train.prior_terms import box_settings

_CONFIG = make_config("fast")
SETTINGS = replace(box_settings(_CONFIG), min_on_faces=_CONFIG.priors.turned_min_on_faces)

#: A round ottoman: radius 0.3 m, 0.42 m tall, its axis at (0.1, 0.05).
CENTRE, RADIUS, HEIGHT = np.array([0.1, 0.05]), 0.3, 0.42
#: A low box in front of it hides its lower front-left.
STOOL = ((-0.45, -0.75, 0.0), (0.1, -0.45, 0.25))


def _hit_cylinder(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit of the capped cylinder (inf: none)."""
    p = o[:, :2] - CENTRE
    a = (d[:, :2] ** 2).sum(axis=1)
    b = 2 * (p * d[:, :2]).sum(axis=1)
    c = (p ** 2).sum(axis=1) - RADIUS ** 2
    disc = b * b - 4 * a * c
    best = np.full(len(o), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        side = (-b - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2 * a)
        z = o[:, 2] + side * d[:, 2]
        ok = (disc >= 0) & (side > 0) & (z >= 0) & (z <= HEIGHT)
        best = np.where(ok, side, best)
        top = (HEIGHT - o[:, 2]) / d[:, 2]
        at = o[:, :2] + top[:, None] * d[:, :2] - CENTRE
        ok = (top > 0) & ((at ** 2).sum(axis=1) <= RADIUS ** 2) & (top < best)
    return np.where(ok, top, best)


def _ottoman_views():
    lo = np.array([CENTRE[0] - RADIUS, CENTRE[1] - RADIUS, 0.0])
    hi = np.array([CENTRE[0] + RADIUS, CENTRE[1] + RADIUS, HEIGHT])
    views = solid_views(_hit_cylinder, lo, hi, n_views=10, width=128, height=96, arc_deg=60.0, occluders=(STOOL,))
    return replace(views, label="ottoman")


def _fit(views):
    surface = fused_surface(views, 0.01)
    return fit_turned(views, surface, fused_normals(surface), SETTINGS)


@lru_cache(maxsize=1)
def _fitted():
    views = _ottoman_views()
    return views, _fit(views)


def test_a_round_ottoman_is_its_seen_profile_turned_round() -> None:
    views, turned = _fitted()
    assert turned is not None and turned.confident, turned.to_json()
    assert 120 <= turned.arc_deg <= 260, turned.arc_deg  # the cameras saw one side of it
    centre = views.canonical_to_world(np.array([[*turned.centre, 0.0]]))[0, :2]
    assert np.linalg.norm(centre - CENTRE) < 0.015, centre
    assert abs(float(np.median(turned.r)) - RADIUS) < 0.015, turned.r
    bottom, top = views.canonical_to_world(np.array([[0, 0, turned.z[0]], [0, 0, turned.z[-1]]]))[:, 2]
    assert abs(bottom) < 0.01 and abs(top - HEIGHT) < 0.02, (bottom, top)
    # its far side, which no camera saw: inside just within the radius, outside just beyond it
    far = views.to_canonical(np.array([[CENTRE[0], CENTRE[1] + RADIUS - 0.03, 0.2],
                                       [CENTRE[0], CENTRE[1] + RADIUS + 0.03, 0.2],
                                       [CENTRE[0], CENTRE[1], HEIGHT + 0.04]]))
    sdf = turned.sdf(far)
    assert sdf[0] < -0.015 and sdf[1] > 0.015 and sdf[2] > 0.02, sdf


def test_boxes_are_not_made_round() -> None:
    for boxes in (TABLE, [((-0.3, -0.2, 0.0), (0.3, 0.2, 0.9))]):
        turned = _fit(replace(box_views(boxes, n_views=8, width=96, height=72), label="ottoman"))
        assert turned is None or not turned.confident, turned.to_json()


def test_the_turned_solid_survives_its_json() -> None:
    assert_survives_json(_fitted()[1], Turned, 0.5)


def test_trainer_reports_the_turned_solid_and_trains_with_it(tmp_path) -> None:
    report = assert_trainer_uses_template(_ottoman_views(), "turned", tmp_path)
    assert report["chair"]["status"].startswith("off: the label")


def test_extraction_takes_the_confident_turned_solids_sdf(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import _confident_solid, _solid_sdf

    views, turned = _fitted()
    trained = type("Trained", (), {"center": views.center, "rotation": views.rotation})()
    # on its unseen far side: just inside the radius, and 10 cm beyond it
    grid = Grid(np.array([CENTRE[0], CENTRE[1] + RADIUS - 0.05, 0.2]), 0.15, (1, 2, 1))

    def field() -> np.ndarray:  # a sack: the field says "inside" everywhere
        return -np.ones(grid.shape, np.float32)

    (tmp_path / "priors").mkdir()
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "off"},
                                                                 "turned": {"status": "on", **turned.to_json()}}))
    name, sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, field)
    assert name == "turned solid" and sdf.ravel()[0] < 0 and sdf.ravel()[1] > 0.05, sdf.ravel()


def test_a_bottom_no_camera_sees_grows_down_to_the_floor() -> None:
    """A wall in front hides the ottoman's lower 10 cm from every camera (as a pouf's rolled-in
    bottom is hidden under its bulge): the seen side ends well above the floor, and the solid
    grows down while the masks claim the slab below it."""
    wall = ((-1.0, -0.5, 0.0), (1.2, -0.4, 0.38))
    lo = np.array([CENTRE[0] - RADIUS, CENTRE[1] - RADIUS, 0.0])
    hi = np.array([CENTRE[0] + RADIUS, CENTRE[1] + RADIUS, HEIGHT])
    views = replace(solid_views(_hit_cylinder, lo, hi, n_views=10, width=128, height=96, arc_deg=60.0,
                                occluders=(wall,)), label="ottoman")
    seen = fused_surface(views, 0.01)
    assert views.canonical_to_world(seen)[:, 2].min() > 0.08
    turned = _fit(views)
    assert turned is not None and turned.confident, turned.to_json()
    bottom = views.canonical_to_world(np.array([[0, 0, turned.z[0]]]))[0, 2]
    assert abs(bottom) < 0.01, bottom
