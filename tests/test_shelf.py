"""The shelf unit (`priors/shelf.py`): a bookshelf behind a sofa shows its upper compartments;
the template continues its panels to the floor and its boards at the seen pitch, empty between
them, and it is tried only on objects labelled shelves."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest
from test_priors import TABLE, box_views
from test_solid_box import assert_survives_json, assert_trainer_uses_template, fused_evidence

from o2recon_core.camera import backproject_depth
from o2recon_core.config import make_config
from o2recon_core.priors.shelf import Shelf, fit_shelf, is_shelf
from o2recon_core.train.prior_terms import box_settings

SETTINGS = box_settings(make_config("fast"))

#: An open bookshelf facing the cameras (at -y): 2 cm sides, a 1 cm back at +y, 2 cm boards every
#: 30 cm from 6 cm above the floor, the top one the top; 0.9 m wide, 0.3 m deep, 1.58 m tall.
PITCH, BOTTOM = 0.30, 0.06
BOARDS = [BOTTOM + k * PITCH for k in range(6)]
SHELF = ([((-0.45, -0.15, 0.0), (-0.43, 0.15, 1.58)), ((0.43, -0.15, 0.0), (0.45, 0.15, 1.58)),
          ((-0.43, 0.14, 0.0), (0.43, 0.15, 1.58))]
         + [((-0.43, -0.15, z), (0.43, 0.14, z + 0.02)) for z in BOARDS])
#: A sofa's back in front of it hides the lower half.
SOFA = ((-0.9, -1.0, 0.0), (0.9, -0.45, 0.85))


def _shelf_views():
    views = box_views(SHELF, n_views=10, width=160, height=120, arc_deg=60.0, occluders=(SOFA,))
    return replace(views, label="bookshelf")


def _fit(views):
    return fit_shelf(views, *fused_evidence(views), SETTINGS)


@lru_cache(maxsize=1)
def _fitted():
    """The bookshelf's views and its fit, shared by the tests that only read them (4 s a fit)."""
    views = _shelf_views()
    return views, _fit(views)


def test_a_bookshelf_behind_a_sofa_gets_its_lower_boards() -> None:
    views, shelf = _fitted()
    # the lowest two boards are hidden behind the sofa: no visible pixel sees them
    world = [backproject_depth(views.depths[i], views.intrinsics, views.poses[i], views.visible_masks[i])[0]
             for i in range(len(views))]
    assert np.concatenate(world)[:, 2].min() > BOARDS[1] + 0.02
    assert shelf is not None and shelf.confident, shelf.to_json()
    assert abs(shelf.pitch_m - PITCH) < 0.01, shelf.to_json()
    parts = np.sort(views.canonical_to_world(shelf.parts.reshape(-1, 3) @ shelf.axes).reshape(-1, 2, 3), axis=1)
    assert parts[:, 0, 2].min() < 0.01  # it stands on the floor
    boards = sorted(p[0, 2] for p in parts[3:3 + shelf.boards])
    assert len(boards) >= 5 and abs(boards[0] - BOTTOM) < 0.03, boards  # the lowest board, hidden
    assert abs(boards[-1] - BOARDS[-1]) < 0.01, boards  # the cameras saw over the top: a board closes it
    hidden = views.to_canonical(np.array([[0.0, 0.0, BOARDS[1] + 0.01],  # inside a hidden board
                                          [0.0, 0.0, BOARDS[1] + PITCH / 2],  # a hidden compartment
                                          [-0.44, 0.0, 0.5]]))  # the side panel, behind the sofa
    sdf = shelf.sdf(hidden)
    assert sdf[0] < 0 and sdf[1] > 0.08 and sdf[2] < 0, sdf


def test_only_shelves_get_the_template() -> None:
    assert is_shelf("bookshelf") and is_shelf("Kitchen Shelves") and is_shelf("bookcase")
    assert not is_shelf("cabinet") and not is_shelf("chair")
    # a table labelled a shelf has no carcass of a shelf's proportions, or none the evidence fits
    shelf = _fit(replace(box_views(TABLE, n_views=8, width=96, height=72), label="shelf"))
    assert shelf is None or not shelf.confident


def test_the_shelf_survives_its_json() -> None:
    assert_survives_json(_fitted()[1], Shelf, 0.9)


def test_trainer_reports_the_shelf_and_trains_with_it(tmp_path) -> None:
    report = assert_trainer_uses_template(_shelf_views(), "shelf", tmp_path)
    assert report["chair"]["status"].startswith("off: the label")


def test_extraction_takes_the_confident_shelfs_sdf(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import _confident_solid, _solid_sdf

    views, shelf = _fitted()
    trained = type("Trained", (), {"center": views.center, "rotation": views.rotation})()
    # the middle of a hidden compartment and of the hidden board below it
    grid = Grid(np.array([0.0, 0.0, BOARDS[1] + 0.01]), PITCH / 2, (1, 1, 2))

    def field() -> np.ndarray:  # a sack: the field says "inside" everywhere
        return -np.ones(grid.shape, np.float32)

    (tmp_path / "priors").mkdir()
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "off"},
                                                                 "shelf": {"status": "on", **shelf.to_json()}}))
    name, sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, field)
    assert name == "shelf" and sdf.ravel()[0] < 0 and sdf.ravel()[1] > 0.08, sdf.ravel()


def _fit_with_bottom_at(monkeypatch, height: float) -> Shelf:
    """The shared views' shelf when the solid box's bottom stops `height` above the floor (world
    metres), as the masks' growth does at the lowest board over a recessed plinth."""
    import o2recon_core.priors.shelf as shelf_module

    views = _fitted()[0]
    real = shelf_module.fit_solid_box

    def stopped(*args, **kwargs):
        box = real(*args, **kwargs)
        box.lo[2] = views.to_canonical(np.array([[0.0, 0.0, height]]))[0, 2]
        return box

    monkeypatch.setattr(shelf_module, "fit_solid_box", stopped)
    return _fit(views)


def test_a_bottom_stopped_at_the_lowest_board_stands_on_a_plinth(monkeypatch) -> None:
    views = _fitted()[0]
    shelf = _fit_with_bottom_at(monkeypatch, BOTTOM)  # 6 cm up: more than a board's reach
    parts = np.sort(views.canonical_to_world(shelf.parts.reshape(-1, 3) @ shelf.axes).reshape(-1, 2, 3), axis=1)
    assert parts[:, 0, 2].min() < 0.01, parts[:, 0, 2].min()  # down to the floor
    boards = sorted(p[0, 2] for p in parts[3:3 + shelf.boards])
    assert abs(boards[0] - BOTTOM) < 0.015 and abs(shelf.pitch_m - PITCH) < 0.01, (boards, shelf.pitch_m)
    kick = parts[3 + shelf.boards:]
    assert len(kick) == 1 and kick[0, 1, 2] == pytest.approx(boards[0], abs=1e-6)  # a plinth under it
    # a bottom further up than a plinth is not grounded
    high = _fit_with_bottom_at(monkeypatch, 0.2)
    lowest = views.canonical_to_world(high.parts.reshape(-1, 3) @ high.axes)[:, 2].min()
    assert lowest > 0.15, lowest


def test_a_back_panel_smeared_by_noise_at_four_metres_is_its_fullest_bin() -> None:
    """Seen through the compartments from 3-4 m, the back panel's fused points spread over
    several centimetres, and their extreme lies 9 cm behind it (seed 36): the solid box's face
    search finds no peak there and takes the extreme; the shelf's takes the fullest bin."""
    from o2recon_core.priors.shelf import BACK_SEARCH_M
    from o2recon_core.priors.solid_box import face_extent

    rng = np.random.default_rng(0)
    panel = rng.normal(-0.17, 0.025, 8000)  # the panel's face at -0.17, the rear towards -y
    boards = rng.uniform(-0.17, 0.15, 12000)  # the boards' tops and the books, in front of it
    depth = np.concatenate([panel, boards])
    assert face_extent(depth, -1) < -0.22  # the solid box's: the noise's extreme
    assert abs(face_extent(depth, -1, BACK_SEARCH_M, 0.0) + 0.17) < 0.01


def test_a_top_the_frames_cut_off_ends_at_the_next_board() -> None:
    """A 2.5 m bookcase is cut off by every frame above 2.1-2.3 m: nothing was seen above the cut,
    and the compartment the frames saw into is closed by the comb's next board."""
    tops = [BOTTOM + k * PITCH + 0.02 for k in range(9)]  # boards up to 2.46 m, the last the top
    tall = ([((-0.45, -0.15, 0.0), (-0.43, 0.15, tops[-1])), ((0.43, -0.15, 0.0), (0.45, 0.15, tops[-1])),
             ((-0.43, 0.14, 0.0), (0.43, 0.15, tops[-1]))]
            + [((-0.43, -0.15, z - 0.02), (0.43, 0.14, z)) for z in tops])
    views = replace(box_views(tall, n_views=10, width=160, height=120, arc_deg=60.0, occluders=(SOFA,)),
                    label="bookshelf")
    surface, normals, frame = fused_evidence(views)
    seen_top = views.canonical_to_world(surface)[:, 2].max()
    assert seen_top < tops[-1] - 0.1  # the frames cut it
    shelf = fit_shelf(views, surface, normals, frame, SETTINGS)
    assert shelf is not None and shelf.confident, shelf.to_json()
    parts = np.sort(views.canonical_to_world(shelf.parts.reshape(-1, 3) @ shelf.axes).reshape(-1, 2, 3), axis=1)
    top = parts[:, 1, 2].max()
    next_board = min(t for t in tops if t > seen_top - 0.03)
    assert abs(top - next_board) < 0.02, (seen_top, top, next_board)
    boards = parts[3:3 + shelf.boards]
    assert abs(boards[:, 1, 2].max() - top) < 1e-6  # a board closes it
