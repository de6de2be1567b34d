"""The upholstered seat (`priors/sofa.py`): a sofa seen from the front shows its seat, its arms
and the front of its back; the template closes its back's rear, which no camera sees, and stands
it on its legs. Tried only on objects labelled sofas or armchairs."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import lru_cache

import numpy as np
from test_priors import TABLE, box_views
from test_solid_box import assert_survives_json, assert_trainer_uses_template, fused_evidence

from o2recon_core.config import make_config
from o2recon_core.priors.sofa import REACH_GAP_M, REACH_POINTS, Sofa, _reach, fit_sofa, is_sofa
from o2recon_core.train.prior_terms import box_settings

SETTINGS = box_settings(make_config("fast"))

#: A sofa facing the cameras (at -y): 1.8 m wide, 0.9 m deep on 8 cm legs, the seat at 0.44 m,
#: 20 cm arms up to 0.62 m, a 20 cm back up to 0.85 m.
SEAT, ARM_TOP, TOP, BASE, REAR = 0.44, 0.62, 0.85, 0.08, 0.45
SOFA = [((-0.9, -0.45, BASE), (0.9, REAR, SEAT)),  # base and seat cushions
        ((-0.9, -0.45, BASE), (-0.7, REAR, ARM_TOP)), ((0.7, -0.45, BASE), (0.9, REAR, ARM_TOP)),  # arms
        ((-0.9, REAR - 0.2, BASE), (0.9, REAR, TOP))]  # back
SOFA += [((x - 0.025, y - 0.025, 0.0), (x + 0.025, y + 0.025, BASE + 0.001))
         for x in (-0.82, 0.82) for y in (-0.37, 0.37)]
#: A tall cabinet in front of the right arm hides most of it; a low table in front hides the
#: seat's front and the gap under it.
CABINET = ((0.6, -1.0, 0.0), (1.1, -0.7, 1.0))
TABLE_TOP = ((-1.0, -1.0, 0.0), (1.0, -0.6, 0.42))


def _sofa_views(occluder=CABINET):
    views = box_views(SOFA, n_views=10, width=160, height=120, arc_deg=60.0, occluders=(occluder,))
    return replace(views, label="sofa", info={"floor": 0.0})


def _fit(views):
    return fit_sofa(views, *fused_evidence(views), SETTINGS)


@lru_cache(maxsize=1)
def _fitted():
    views = _sofa_views()
    return views, _fit(views)


def _world_parts(views, sofa: Sofa) -> np.ndarray:
    return np.sort(views.canonical_to_world(sofa.parts.reshape(-1, 3) @ sofa.axes).reshape(-1, 2, 3), axis=1)


def test_a_sofa_seen_from_the_front_gets_its_back_and_legs() -> None:
    views, sofa = _fitted()
    assert sofa is not None and sofa.confident, sofa.to_json()
    parts = dict(zip(sofa.part_names, _world_parts(views, sofa)))  # one of each name, legs aside
    assert sofa.part_names.count("arm") == 2 and sofa.part_names.count("leg") == 4, sofa.part_names
    assert abs(parts["base"][1, 2] - SEAT) < 0.02, parts["base"]
    assert abs(parts["base"][0, 2] - BASE) < 0.02, parts["base"]
    assert abs(parts["back"][1, 1] - REAR) < 0.03 and abs(parts["back"][1, 2] - TOP) < 0.02, parts["back"]
    legs = _world_parts(views, sofa)[[n == "leg" for n in sofa.part_names]]
    assert np.allclose(legs[:, 0, 2], 0.0, atol=0.01)  # on the floor
    probe = views.to_canonical(np.array([[0.0, REAR - 0.05, 0.6],  # inside the back, never seen
                                         [0.0, REAR + 0.08, 0.6],  # behind the back
                                         [0.0, -0.1, SEAT + 0.15]]))  # above the seat, seen empty
    sdf = sofa.sdf(probe)
    assert sdf[0] < 0 and sdf[1] > 0.03 and sdf[2] > 0.1, sdf


def test_the_back_reaches_as_far_as_its_few_grazing_points_not_a_stray_patch_behind() -> None:
    """A rounded back's top is seen in a sparse fringe past the bulk's 99th percentile: the rear
    starts at that fringe's reach; a patch behind a gap (mask spill on a shelf behind) is left out,
    and a reach of fewer than `REACH_POINTS` points is none."""
    rng = np.random.default_rng(0)
    bulk = rng.uniform(0.0, 0.7, 3000)
    fringe = np.linspace(0.7, 0.85, 2 * REACH_POINTS)  # the top of the back, seen at a grazing angle
    shelf = np.full(50, 0.85 + 2 * REACH_GAP_M + 0.1)  # beyond a gap: not the sofa
    start = float(np.percentile(np.concatenate([bulk, fringe]), 99))
    assert start < 0.7 and _reach(np.concatenate([bulk, fringe, shelf]), start) == fringe[-REACH_POINTS] > 0.77
    assert _reach(np.concatenate([bulk, np.full(REACH_POINTS - 1, 0.8)]), 0.7) == 0.7


def test_a_sofa_whose_front_is_hidden_stands_on_the_floor() -> None:
    views = _sofa_views(TABLE_TOP)
    sofa = _fit(views)
    assert sofa is not None and sofa.confident, sofa.to_json()
    # nothing was seen under it: no legs are guessed, its base reaches the floor
    assert "leg" not in sofa.part_names and abs(_world_parts(views, sofa)[0, 0, 2]) < 0.01


def test_only_sofas_and_armchairs_get_the_template() -> None:
    assert is_sofa("sofa") and is_sofa("Sectional Couch") and is_sofa("armchair") and is_sofa("loveseat")
    assert not is_sofa("chair") and not is_sofa("table") and not is_sofa("bookshelf")
    # a table labelled a sofa: no seat below a back, or none the evidence fits
    views = replace(box_views(TABLE, n_views=8, width=96, height=72), label="sofa", info={"floor": 0.0})
    sofa = _fit(views)
    assert sofa is None or not sofa.confident, sofa.to_json()


def test_the_sofa_survives_its_json() -> None:
    sofa = _fitted()[1]
    assert_survives_json(sofa, Sofa, 1.0)
    assert Sofa.from_json(json.loads(json.dumps(sofa.to_json()))).part_names == sofa.part_names


def test_trainer_reports_the_sofa_and_trains_with_it(tmp_path) -> None:
    report = assert_trainer_uses_template(_sofa_views(), "sofa", tmp_path)
    assert report["chair"]["status"].startswith("off: the label") and "turned" not in report


def test_extraction_takes_the_confident_sofas_sdf(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import _confident_solid, _solid_sdf

    views, sofa = _fitted()
    trained = type("Trained", (), {"center": views.center, "rotation": views.rotation})()
    # inside the back's unseen rear, and 5 cm above its top
    grid = Grid(np.array([0.0, REAR - 0.05, 0.6]), 0.3, (1, 1, 2))
    (tmp_path / "priors").mkdir()
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "off"},
                                                                 "sofa": {"status": "on", **sofa.to_json()}}))
    name, sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, lambda: np.ones(grid.shape, np.float32))
    assert name == "sofa" and sdf.ravel()[0] < 0 and sdf.ravel()[1] > 0.03, sdf.ravel()


def test_far_from_the_solid_extraction_takes_a_lower_bound_of_the_right_sign(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import SOLID_SDF_BAND_M, _confident_solid, _solid_sdf

    views, sofa = _fitted()
    trained = type("Trained", (), {"center": views.center, "rotation": views.rotation})()
    grid = Grid(np.array([-2.0, -2.0, -0.5]), 0.1, (41, 41, 21))
    (tmp_path / "priors").mkdir()
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"sofa": {"status": "on", **sofa.to_json()}}))
    sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, lambda: np.ones(grid.shape, np.float32))[1].reshape(-1)
    written = Sofa.from_json(json.loads(json.dumps(sofa.to_json())))  # to the 0.1 mm priors.json keeps
    exact = written.sdf((grid.points(0, grid.size) - views.center) @ views.rotation.T)
    near = exact < SOLID_SDF_BAND_M
    assert near.any() and (~near).any()
    assert np.allclose(sdf[near], exact[near], atol=1e-5)
    assert np.all(sdf[~near] > 0) and np.all(sdf[~near] <= exact[~near] + 1e-5)


def test_a_side_seen_only_at_grazing_angles_grows_to_its_fringe_and_no_further() -> None:
    """A rolled arm's outer face is seen in a sparse fringe past the bulk's percentile: the side
    grows to the fringe's reach, where the masks claim the slab. The cabinet hides the right arm:
    there the masks claim the slab past it too, and the side stays where the seen surface ends."""
    views, full = _fitted()
    surface, normals, frame = fused_evidence(views)
    x = views.canonical_to_world(surface)[:, 0]
    fringe = x < -0.84  # the left arm's outer 6 cm: a handful of grazing points left
    keep = ~fringe | (np.random.default_rng(0).random(len(x)) < 30 / max(1, fringe.sum()))
    sofa = fit_sofa(views, surface[keep], normals[keep], frame, SETTINGS)
    assert np.percentile(x[keep], 1) > -0.85  # the percentile falls inside the rolled arm
    left, right = _world_parts(views, sofa)[:, 0, 0].min(), _world_parts(views, full)[:, 1, 0].max()
    assert sofa.confident and abs(left + 0.9) < 0.02, left
    assert abs(right - 0.9) < 0.02, right
