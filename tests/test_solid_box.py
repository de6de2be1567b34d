"""The solid box prior (`priors/solid_box.py`): a cabinet hidden behind a sofa is closed as its
box, a table (open under its top) and a sphere are not boxes, and targets stay in unseen space."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_planes import CABINET
from test_priors import TABLE, box_views

from o2recon_core.config import make_config
from o2recon_core.priors.axes import fit_axis_frame, fused_normals, fused_surface
from o2recon_core.priors.observations import visible_cloud
from o2recon_core.priors.solid_box import MIN_SIDE_M, face_extent, solid_targets, fit_solid_box
from o2recon_core.progress import QUIET
from o2recon_core.train.prior_terms import box_settings
from o2recon_core.train.trainer import Trainer

SETTINGS = box_settings(make_config("fast"))


#: A long sideboard in front of the cabinet, higher than the sofa of test_planes: the cabinet
#: shows only its upper half, sides included, so the box's bottom must grow to the floor.
SIDEBOARD = ((-1.5, -0.6, 0.0), (1.5, -0.4, 0.75))


def _cabinet_views():
    return box_views(CABINET, n_views=6, width=160, height=120, arc_deg=60.0, occluders=(SIDEBOARD,))


def fused_evidence(views):
    """The fused visible surface, its normals and its axis frame (confident or not: the
    templates take its best yaw), as training finds them."""
    surface = fused_surface(views, 0.01)
    normals = fused_normals(surface)
    return surface, normals, fit_axis_frame(normals, 15.0, 0.5)


def surface_and_frame(views):
    """The fused visible surface and its confident axis frame, as training finds them."""
    surface, _, frame = fused_evidence(views)
    assert frame.confident
    return surface, frame


def assert_survives_json(solid, kind, reach: float) -> None:
    """`kind.from_json(solid.to_json())` (through JSON text) has the same SDF within `reach` of the centre."""
    again = kind.from_json(json.loads(json.dumps(solid.to_json())))
    points = np.random.default_rng(0).uniform(-reach, reach, (200, 3))
    assert np.allclose(again.sdf(points), solid.sdf(points), atol=1e-3)


def assert_trainer_uses_template(views, key: str, tmp_path) -> dict:
    """Training on `views` reports the template prior `key` on, with targets, instead of the box,
    and its term is in a step's losses; `loss.KEY=0` leaves it out. Returns the priors report."""
    cfg = make_config("fast", ["schedule.iters=2", "fit_bounds=false", "priors.box_cells=24"])
    trainer = Trainer(views, cfg, tmp_path)
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())
    assert report["solid_box"]["status"] != "on" and report[key]["status"] == "on", report[key]
    assert report[key]["target_points"] > 0
    assert key in trainer.step()
    off = Trainer(views, make_config("fast", [f"loss.{key}=0", "schedule.iters=1", "fit_bounds=false"]), tmp_path / "off")
    assert key not in off.step()
    return report


def _box(views):
    return fit_solid_box(views, *surface_and_frame(views), SETTINGS)


def _box_in_work_folder(tmp_path):
    """The cabinet's views, its confident box written to `tmp_path`'s priors report as training
    writes it, and the trained normalisation extraction reads (the views' own frame)."""
    views = _cabinet_views()
    box = _box(views)
    (tmp_path / "priors").mkdir()
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "on", **box.to_json()}}))
    return views, box, type("Trained", (), {"center": views.center, "rotation": views.rotation})()


def test_a_cabinet_behind_a_sofa_is_closed_as_its_own_box() -> None:
    views = _cabinet_views()
    box = _box(views)
    assert box is not None and box.confident, box.to_json()
    assert box.on_faces > 0.9 and box.silhouette_iou > 0.85 and box.seen_empty < 0.01
    # the box in the world is the cabinet's, down to the floor behind the sofa
    corners = views.canonical_to_world(box.corners())
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    assert np.allclose(lo, CABINET[0][0], atol=0.04) and np.allclose(hi, CABINET[0][1], atol=0.04), (lo, hi)
    assert box.grown_m[4] > 0.3  # the bottom grew down behind the sideboard (nothing under 0.46 m is seen)


def test_a_face_is_found_behind_its_handles_and_its_noise() -> None:
    rng = np.random.default_rng(0)
    front = rng.normal(-0.25, 0.006, 20_000)  # a face seen head-on, fused noise
    handles = rng.uniform(-0.32, -0.26, 400)  # 2% of the points stick out up to 7 cm
    side = rng.uniform(-0.25, 0.25, 8_000)  # the perpendicular faces run on to the back edge
    values = np.concatenate([front, handles, side])
    assert abs(face_extent(values, -1) + 0.25) < 0.005
    # the back edge is no face: the extent stays at the points' end
    assert abs(face_extent(values, 1) - 0.25) < 0.01


def test_a_board_is_not_a_solid_box() -> None:
    # a backrest-like slab, 3 cm thick, seen from the front
    views = box_views([((-0.25, -0.015, 0.45), (0.25, 0.015, 0.95))], n_views=6, width=96, height=72, arc_deg=60.0)
    surface = fused_surface(views, 0.01)
    box = fit_solid_box(views, surface, fit_axis_frame(fused_normals(surface), 15.0, 0.5), SETTINGS)
    assert box is not None and (box.hi - box.lo).min() < MIN_SIDE_M and not box.confident


def test_a_table_is_not_a_solid_box() -> None:
    views = box_views(TABLE, n_views=8, width=96, height=72)
    surface = fused_surface(views, 0.01)
    box = fit_solid_box(views, surface, fit_axis_frame(fused_normals(surface), 15.0, 0.5), SETTINGS)
    assert box is not None and not box.confident, box.to_json()


def test_box_sdf_is_negative_inside_and_the_distance_outside() -> None:
    views = _cabinet_views()
    box = _box(views)
    centre = views.to_canonical(np.array([[0.0, 0.0, 0.45]]))
    outside = views.to_canonical(np.array([[0.0, 0.0, 1.4]]))  # half a metre over the top
    assert box.sdf(centre)[0] < -0.2
    assert abs(box.sdf(outside)[0] - 0.5) < 0.04


def test_targets_lie_only_in_unseen_space(tmp_path) -> None:
    views = _cabinet_views()
    box = _box(views)
    points, target = solid_targets(views, box, 1.0, 24, 0.16)
    assert len(points) > 100 and np.all(np.abs(target) <= 0.16 + 1e-9)
    world = views.to_world(points)
    seen, _ = visible_cloud(views, 40_000)
    assert cKDTree(seen).query(world)[0].min() > 0.03  # never on what was seen
    # the hidden lower half behind the sideboard gets "inside" targets
    lower = (np.abs(world[:, 0]) < 0.2) & (np.abs(world[:, 1]) < 0.15) & (world[:, 2] > 0.05) & (world[:, 2] < 0.4)
    assert lower.any() and np.all(target[lower] < 0)
    # and under the floor, where everything projects into the cabinet's masks, "outside" ones
    below = (np.abs(world[:, 0]) < 0.2) & (np.abs(world[:, 1]) < 0.15) & (world[:, 2] < -0.03)
    assert below.any() and np.all(target[below] > 0)
    # the back, turned away from every camera, is open: the box there is only a lower bound
    assert box.open_faces == [False, False, False, True, False, False]
    assert not np.any((world[:, 1] > 0.3) & (target > 0))


def test_trainer_reports_the_box_and_trains_with_it(tmp_path) -> None:
    views = _cabinet_views()
    cfg = make_config("fast", ["loss.solid_box=1", "schedule.iters=2", "fit_bounds=false", "priors.box_cells=24"])
    trainer = Trainer(views, cfg, tmp_path)
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())["solid_box"]
    assert report["status"] == "on" and report["target_points"] > 0 and report["confidence"] > 0.6
    assert "solid_box" in trainer.step()
    off = Trainer(views, make_config("fast", ["loss.solid_box=0", "schedule.iters=1", "fit_bounds=false"]),
                  tmp_path / "off")
    assert "solid_box" not in off.step()


def test_extraction_spares_the_unseen_faces_the_box_vouches_for(tmp_path) -> None:
    import trimesh

    from o2recon_core import mesh as meshlib
    from o2recon_core.train.extract import _confident_solid, _solid_faces

    views, box, trained = _box_in_work_folder(tmp_path)
    near = trimesh.creation.box(extents=(0.6, 0.5, 0.9)).apply_translation((0.0, 0.0, 0.45))  # the cabinet
    far = trimesh.creation.box(extents=(0.2, 0.2, 0.2)).apply_translation((1.0, 1.0, 0.5))  # a stray blob
    both = trimesh.util.concatenate([near, far])
    spare = _solid_faces(both, _confident_solid(tmp_path), trained, 0.06, QUIET)
    assert spare is not None and spare[:len(near.faces)].all() and not spare[len(near.faces):].any()
    # no camera sees the cabinet's back (y = +0.25) nor the blob's (y = 1.1); the box keeps the first only
    kept = meshlib.remove_unseen_faces(both, views.poses, views.intrinsics, spare=spare)
    culled = meshlib.remove_unseen_faces(both, views.poses, views.intrinsics)

    def backs(m: trimesh.Trimesh, y: float) -> int:
        centres = m.triangles_center
        return int(((m.face_normals[:, 1] > 0.99) & (np.abs(centres[:, 1] - y) < 1e-6)).sum())

    assert backs(kept, 0.25) > 0 and backs(culled, 0.25) == 0
    assert backs(kept, 1.1) == 0
    assert _solid_faces(both, _confident_solid(tmp_path), trained, 0.0, QUIET) is None  # extract.box_unseen_m = 0: as the paper


def test_extraction_takes_the_boxs_sdf_and_the_field_beyond_its_open_back(tmp_path) -> None:
    from o2recon_core.mesh import Grid
    from o2recon_core.train.extract import _confident_solid, _solid_sdf

    views, box, trained = _box_in_work_folder(tmp_path)
    # along y through the cabinet's middle: 20 cm in front of it, inside, 5 cm behind its open back
    grid = Grid(np.array([0.0, -0.45, 0.45]), 0.375, (1, 3, 1))

    def field() -> np.ndarray:  # the field says the object goes on behind the back
        return np.array([0.2, 0.1, -0.05], np.float32).reshape(grid.shape)

    name, sdf = _solid_sdf(grid, _confident_solid(tmp_path), trained, field)
    front, inside, behind = sdf.ravel()
    assert name == "solid box" and front > 0.15 and inside < -0.12 and behind == pytest.approx(-0.05)


def test_smoothing_leaves_the_vertices_on_the_snapped_boxs_faces(tmp_path) -> None:
    from o2recon_core.train.extract import _confident_solid, _on_snapped_faces

    views, box, trained = _box_in_work_folder(tmp_path)
    # on the box's front face (towards the cameras, -y), 3 cm in front of it, and in its middle
    front = float(box.lo[1])
    points = views.canonical_to_world(np.array([[0.0, front, 0.15], [0.0, front - 0.03, 0.15], [0.0, 0.0, 0.0]]))
    assert _on_snapped_faces(points, _confident_solid(tmp_path), trained, 0.01).tolist() == [True, False, False]
    assert not _on_snapped_faces(points, _confident_solid(tmp_path), trained, 0.0).any()  # no snap: nothing pinned
    (tmp_path / "priors" / "priors.json").write_text(json.dumps({"solid_box": {"status": "off"}}))
    assert not _on_snapped_faces(points, _confident_solid(tmp_path), trained, 0.01).any()


@pytest.mark.parametrize("band_m, expected_m", [(0.0, 0.5), (0.04, 0.5), (0.12, 0.0)])
def test_a_face_grows_across_a_thin_band_seen_into_at_its_edge(monkeypatch, band_m, expected_m) -> None:
    """Just past an occluder's edge the cameras that look over it see into an open shelf, so the
    first slabs under the fused bottom are partly seen empty; the bottom grows across that band
    (up to `EDGE_BAND_M`) where the masks claim the slabs beyond, and not across a wider one."""
    import types

    from o2recon_core.priors import solid_box

    def evidence(views, world):
        return types.SimpleNamespace(claimed=np.ones(len(world), bool))

    def seen_empty(views, world, ev=None):  # seen into from the top down to `band_m` under the bottom
        return np.full(len(world), world[0, 2] > -band_m + 1e-9)

    monkeypatch.setattr(solid_box, "evidence", evidence)
    monkeypatch.setattr(solid_box, "seen_empty", seen_empty)
    views = types.SimpleNamespace(canonical_to_world=lambda points: points)
    lo, hi = np.array([-0.4, -0.2, 0.0]), np.array([0.4, 0.2, 1.0])
    grown = solid_box.grow_face(views, np.eye(3), lo, hi, 2, -1, limit=0.5)
    assert grown == pytest.approx(expected_m)
