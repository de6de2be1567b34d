"""The chair template (`priors/chair.py`): a chair seen over a table shows only its backrest; the
template puts its seat and legs where the masks and the seen-empty space say, empty between the
legs, and it is tried only on objects labelled chairs, with a board on top."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from test_priors import TABLE, box_views
from test_solid_box import assert_survives_json, assert_trainer_uses_template, surface_and_frame

from o2recon_core.config import make_config
from o2recon_core.priors.axes import fit_axis_frame, fused_normals, fused_surface
from o2recon_core.priors.chair import Chair, fit_chair, is_chair
from o2recon_core.priors.solid_box import BoxSettings
from o2recon_core.train.prior_terms import box_settings

BASE = box_settings(make_config("fast"))
SETTINGS = BoxSettings(BASE.tolerance_m, BASE.min_on_faces, make_config("fast").priors.chair_min_silhouette_iou,
                       BASE.max_seen_empty)

#: A chair facing the cameras (at -y): backrest at the back (+y), seat 0.45 m up, four 4 cm legs.
CHAIR = [((-0.22, 0.19, 0.45), (0.22, 0.23, 0.92)), ((-0.22, -0.23, 0.40), (0.22, 0.23, 0.45))] + [
    ((x, y, 0.0), (x + 0.04, y + 0.04, 0.40)) for x in (-0.22, 0.18) for y in (-0.23, 0.19)]
#: A desk in front of it: its top hides the seat and the legs, the backrest shows above it.
DESK = ((-0.8, -1.0, 0.72), (0.8, -0.35, 0.76))


def _chair_views():
    views = box_views(CHAIR, n_views=8, width=160, height=120, arc_deg=60.0, occluders=(DESK,))
    return replace(views, label="chair")


def _fit(views):
    return fit_chair(views, *surface_and_frame(views), SETTINGS)


def test_a_chair_behind_a_desk_gets_its_seat_and_legs() -> None:
    views = _chair_views()
    # only the top of the backrest is seen
    seen = np.concatenate([views.depths[i][views.visible_masks[i]] for i in range(len(views))])
    assert len(seen) > 0
    chair = _fit(views)
    assert chair is not None and chair.confident, chair.to_json()
    parts = views.canonical_to_world(chair.parts.reshape(-1, 3) @ chair.axes).reshape(-1, 2, 3)
    seat = np.sort(parts[1], axis=0)
    assert abs(seat[1, 2] - 0.45) < 0.06, seat  # the seat's top
    assert seat[0, 1] < -0.1 and seat[1, 1] > 0.15, seat  # it reaches from the backrest towards the cameras
    assert np.sort(parts[2:], axis=1)[:, 0, 2].max() < 0.02  # the legs stand on the floor
    # inside the seat, and between the legs under it, the template says what the chair is
    inside = views.to_canonical(np.array([[0.0, 0.0, 0.425]]))
    between = views.to_canonical(np.array([[0.0, 0.0, 0.2]]))
    assert chair.sdf(inside)[0] < 0 and chair.sdf(between)[0] > 0.1


def test_only_chairs_with_a_board_on_top_get_the_template() -> None:
    assert is_chair("chair") and is_chair("Office Chair") and not is_chair("table")
    views = replace(box_views(TABLE, n_views=8, width=96, height=72), label="chair")
    surface = fused_surface(views, 0.01)
    assert fit_chair(views, surface, fit_axis_frame(fused_normals(surface), 15.0, 0.5), SETTINGS) is None


def test_the_chair_survives_its_json() -> None:
    assert_survives_json(_fit(_chair_views()), Chair, 0.5)


def test_trainer_reports_the_chair_and_trains_with_it(tmp_path) -> None:
    assert_trainer_uses_template(_chair_views(), "chair", tmp_path)


def test_extraction_takes_the_confident_chairs_sdf(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import _confident_solid, _solid_sdf

    views = _chair_views()
    chair = _fit(views)
    trained = type("Trained", (), {"center": views.center, "rotation": views.rotation})()
    grid = Grid(np.array([0.0, 0.0, 0.025]), 0.2, (1, 1, 3))  # 2.5 cm (between legs), 22.5 cm, 42.5 cm (the seat)

    def field() -> np.ndarray:  # a skirt: the field says "inside" everywhere
        return -np.ones(grid.shape, np.float32)

    assert _solid_sdf(grid, _confident_solid(tmp_path), trained, field) is None  # nothing trained: the field's own SDF
    (tmp_path / "priors").mkdir()
    entry = {"status": "on", **chair.to_json()}
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "off"}, "chair": entry}))
    name, sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, field)
    assert name == "chair" and sdf.ravel()[0] > 0.1 and sdf.ravel()[1] > 0.1 and sdf.ravel()[2] < 0
    entry["status"] = "off: the evidence does not fit a seat on legs"
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"chair": entry}))
    assert _solid_sdf(grid, _confident_solid(tmp_path), trained, field) is None
