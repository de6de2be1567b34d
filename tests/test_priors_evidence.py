"""The evidence decisions of the axis-aligned normals, mirrored targets and seen-plane flattening
priors (o2recon_core/priors/axes.py, mirrored.py, flatten.py), and their terms in training.

Point clouds are analytic (a box's faces, a sphere); the views are ray-cast boxes
(`test_priors.box_views`), so where the hidden half lies, and what is seen empty, is known.
"""

from __future__ import annotations

import json

import numpy as np
import torch
from test_planes import _box_cloud, _cabinet_views, _sphere_cloud
from test_priors import TABLE, box_views

from o2recon_core.camera import backproject_depth
from o2recon_core.train.losses import axis_normal_loss
from o2recon_core.priors.axes import fit_axis_frame, fused_normals, fused_surface, yaw_axes
from o2recon_core.priors.flatten import flatten_on_planes
from o2recon_core.priors.mirrored import mirrored_loss, mirrored_targets
from o2recon_core.priors.planes import detect_planes, point_normals
from o2recon_core.priors.symmetry import MirrorPlane
from o2recon_core.config import make_config
from o2recon_core.train.trainer import Trainer


def _turned(points: np.ndarray, yaw_deg: float) -> np.ndarray:
    return points @ yaw_axes(yaw_deg)  # rows of yaw_axes are the turned axes: this turns by +yaw


def test_a_box_is_axis_aligned_a_sphere_is_not_and_the_yaw_is_found() -> None:
    rng = np.random.default_rng(0)
    box = fit_axis_frame(point_normals(_turned(_box_cloud(rng), 12.0)))
    assert box.confident and box.share > 0.8 and box.side_share > 0.75
    assert abs(box.yaw_deg - 12.0) <= 1.0
    ball = fit_axis_frame(point_normals(_sphere_cloud(rng, 0.4)))
    assert not ball.confident and ball.side_share < 0.4
    # a flat-topped round shape (a pouf): its top passes, its sides do not
    side = _sphere_cloud(rng, 0.3)
    side = side[side[:, 2] < 0.1]
    top = np.c_[rng.uniform(-0.28, 0.28, (6000, 2)), np.full(6000, 0.1)]
    top = top[np.hypot(top[:, 0], top[:, 1]) < 0.28]
    pouf = fit_axis_frame(point_normals(np.concatenate([side, top])))
    assert not pouf.confident and pouf.side_share < 0.4


def test_fused_normals_of_a_cabinet_pass_the_gate_a_balls_do_not() -> None:
    from recon_helpers import sphere_views

    cabinet = fit_axis_frame(fused_normals(fused_surface(_cabinet_views(), 0.01)))
    assert cabinet.confident
    ball = fit_axis_frame(fused_normals(fused_surface(sphere_views(n_views=6, width=96, height=72), 0.01)))
    assert not ball.confident


def test_axis_loss_pulls_only_gradients_near_an_axis() -> None:
    axes = torch.eye(3)
    tilt = lambda deg: torch.tensor([[np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg)), 0.0]],  # noqa: E731
                                    dtype=torch.float32, requires_grad=True)
    near, far = tilt(10.0), tilt(40.0)
    loss = axis_normal_loss(near, axes, 25.0)
    loss.backward()
    assert loss.item() > 0 and near.grad[0, 1] > 0  # descending it turns the gradient towards x
    assert axis_normal_loss(far, axes, 25.0).item() == 0.0  # a slanted face is left alone


def test_mirrored_loss_leaves_the_planes_tolerance_alone() -> None:
    surface = torch.tensor([0.01, -0.02, 0.08])
    free, margin = torch.tensor([0.05, -0.01]), torch.tensor([0.02, 0.02])
    loss = mirrored_loss(surface, free, margin, 0.03)
    assert abs(loss.item() - (0.05 / 3 + 0.03 / 2)) < 1e-6  # only the 8 cm miss and the inside free point
    assert mirrored_loss(surface[:2], free[:1], margin[:1], 0.03).item() == 0.0


def _table_hidden_right() -> tuple:
    """The symmetric table (about x = 0.3) with its +x half hidden in every visible mask."""
    views = box_views(TABLE, n_views=8, width=96, height=72)
    for i in range(len(views)):
        points, vu = backproject_depth(views.depths[i], views.intrinsics, views.poses[i], views.visible_masks[i])
        hidden = vu[points[:, 0] > 0.3]
        views.visible_masks[i, hidden[:, 0], hidden[:, 1]] = False
    plane = MirrorPlane(np.array([1.0, 0.0, 0.0]), 0.3, 1.0, 0.0, 0.0, confident=True)
    return views, plane


def _box_distance(points: np.ndarray) -> np.ndarray:
    """Signed distance of points to the union of the table's boxes (negative inside)."""
    out = np.full(len(points), np.inf)
    for lo, hi in TABLE:
        q = np.abs(points - (np.add(lo, hi) / 2)) - (np.subtract(hi, lo) / 2)
        out = np.minimum(out, np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))
    return out


class _SeenEmptyBeyond:
    """Scan evidence that saw through everything at x > 0.5."""

    def empty(self, points, margin=0.02):
        return np.asarray(points)[:, 0] > 0.5


def test_mirrored_targets_land_on_the_hidden_half_and_never_in_seen_through_space() -> None:
    views, plane = _table_hidden_right()
    targets = mirrored_targets(views, plane)
    # the depth itself sees the "hidden" half here, so most mirrored free space is seen empty there
    assert len(targets.surface) > 100 and len(targets.free) > 20
    assert np.all(targets.surface[:, 0] > 0.3 - 0.03)  # the left half, mirrored onto the hidden right
    assert np.percentile(np.abs(_box_distance(targets.surface)), 95) < 0.01  # on the table itself
    assert np.all(_box_distance(targets.free) > 0)  # free space stays outside it
    views.seen_through = _SeenEmptyBeyond()
    cut = mirrored_targets(views, plane)
    assert 0 < len(cut.surface) < len(targets.surface)
    assert not np.any(cut.surface[:, 0] > 0.5) and not np.any(cut.free[:, 0] > 0.5)


def test_plane_flattening_moves_seen_points_onto_the_plane_within_the_band_only() -> None:
    rng = np.random.default_rng(3)
    # a 60 x 40 cm face at y = 0 seen with 5 mm noise, a 4 cm bump on it, an edge face across it
    face = np.c_[rng.uniform(-0.3, 0.3, 20000), rng.normal(0, 0.005, 20000), rng.uniform(0, 0.4, 20000)]
    planes = detect_planes(face)
    assert planes and planes[0].confident
    bump = np.c_[rng.uniform(-0.05, 0.05, 200), np.full(200, 0.04), rng.uniform(0.1, 0.2, 200)]
    edge = np.c_[np.full(200, 0.3), rng.uniform(-0.01, 0.01, 200), rng.uniform(0, 0.4, 200)]
    vertices = np.concatenate([face[:2000], bump, edge])
    normals = np.concatenate([np.tile([0.0, 1.0, 0.0], (2200, 1)), np.tile([1.0, 0.0, 0.0], (200, 1))])
    seen = np.ones(len(vertices), bool)
    seen[:100] = False  # not on the fused surface: the field's, left alone
    done = flatten_on_planes(vertices, normals, seen, planes, np.zeros(3), np.eye(3), 0.015, 20.0)
    out = done.vertices
    n, d = planes[0].normal, planes[0].offset
    dist, after = np.abs(face[100:2000] @ n - d), np.abs(out[100:2000] @ n - d)
    full, part = dist < 0.0075, (dist >= 0.0075) & (dist < 0.015)
    assert full.sum() > 500 and part.sum() > 20
    assert np.all(after[full] < 1e-9)  # within half the band: onto the plane
    assert np.all((after[part] > 0) & (after[part] < dist[part]))  # then less and less: no step
    assert np.allclose(out[100:2000][:, [0, 2]], face[100:2000][:, [0, 2]], atol=1e-3)  # along the normal only
    np.testing.assert_array_equal(out[:100], vertices[:100])
    np.testing.assert_array_equal(out[2000:], vertices[2000:])  # the bump (4 cm out) and the edge face stay
    on = full | part
    assert done.moved == int(on.sum()) and done.planes_used == 1


def test_priors_report_the_new_evidence_and_train_with_it(tmp_path) -> None:
    views = _cabinet_views()
    cfg = make_config("fast", ["loss.axis_normals=0.1", "loss.mirrored=0.2", "schedule.iters=2", "fit_bounds=false"])
    trainer = Trainer(views, cfg, tmp_path)
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())
    assert report["axis_normals"]["status"] == "on" and report["axis_normals"]["confidence"] > 0.5
    assert report["axis_normals"]["candidates"] > 0
    assert "status" in report["mirrored"] and "symmetry" in report
    seen = set(trainer.step()) | set(trainer.step())
    assert "axis_normals" in seen
    # the plane of a box seen from the front maps what was seen onto itself: nothing to add
    few = report["mirrored"]
    assert few["status"] == "on" or (few["status"].startswith("off") and few["surface_share"] < 0.01)
    assert ("mirrored" in seen) == (few["status"] == "on")
    off = Trainer(views, make_config("fast", ["schedule.iters=1", "fit_bounds=false"]), tmp_path / "off")
    assert not {"axis_normals", "mirrored"} & set(off.step())


def test_extraction_flattens_the_seen_faces_when_asked(tmp_path) -> None:
    from o2recon_core.train.extract import extract_mesh

    views = _cabinet_views()
    Trainer(views, make_config("fast", ["schedule.iters=2", "fit_bounds=false", "priors.planes=false",
                                        "loss.solid_box=0", "loss.chair=0", "loss.shelf=0", "loss.sofa=0",
                                        "loss.turned=0"]),
            tmp_path).train()
    rough = ["extract.smooth_seen_iterations=0"]  # the flattening alone
    extract_mesh(tmp_path, tmp_path / "plain.ply", views=views, keep_unseen=True, overrides=rough)
    assert not (tmp_path / "priors" / "priors.json").is_file()
    extract_mesh(tmp_path, tmp_path / "flat.ply", views=views, keep_unseen=True,
                 overrides=rough + ["priors.flatten_seen=true"])
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())["flatten"]
    assert report["status"] == "on" and report["moved_vertices"] > 100 and report["confident_planes"] >= 1
    import trimesh

    plain, flat = (trimesh.load(tmp_path / name, process=False) for name in ("plain.ply", "flat.ply"))
    assert len(plain.vertices) == len(flat.vertices)
    shift = np.linalg.norm(flat.vertices - plain.vertices, axis=1)
    # moved vertices on pieces the floater rule drops afterwards are gone from both meshes
    assert 0 < shift.max() < 0.0151 and 0.95 * report["moved_vertices"] <= (shift > 0).sum() <= report["moved_vertices"]
