"""The planes prior (o2recon_core/priors/planes.py): faces found in the visible points, continued
into the hidden pixels as depth and normal targets, reported in priors.json, trained on.

Point clouds are sampled analytically (a box's faces, a sphere); the views are ray-cast boxes
behind an occluder (`test_priors.box_views`), so where the hidden front lies is known exactly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_priors import box_views

from o2recon_core.camera import camera_rays
from o2recon_core.config import make_config
from o2recon_core.errors import ConfigError
from o2recon_core.priors.planes import canonical_cloud, detect_planes, hidden_targets, target_points
from o2recon_core.progress import QUIET
from o2recon_core.train.prior_terms import ShapePriors
from o2recon_core.train.trainer import Trainer

#: A cabinet 0.6 x 0.5 x 0.9 m on the floor, and a low box in front of it hiding its lower front.
CABINET = [((-0.3, -0.25, 0.0), (0.3, 0.25, 0.9))]
SOFA = ((-0.7, -1.0, 0.0), (0.7, -0.7, 0.5))


def _box_cloud(rng: np.random.Generator, size=(0.6, 0.5, 0.9), n=18_000, noise=0.004) -> np.ndarray:
    faces = []
    for axis in range(3):
        for sign in (-1, 1):
            p = (rng.random((n // 6, 3)) - 0.5) * np.array(size)
            p[:, axis] = sign * size[axis] / 2
            faces.append(p)
    p = np.concatenate(faces)
    return p + rng.normal(0, noise, p.shape)


def _sphere_cloud(rng: np.random.Generator, radius: float, n=18_000, noise=0.004) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True) * radius + rng.normal(0, noise, (n, 3))


def test_planes_of_a_box_are_its_six_faces_with_high_confidence() -> None:
    planes = detect_planes(_box_cloud(np.random.default_rng(0)))
    confident = [p for p in planes if p.confident]
    assert len(confident) == 6
    half = np.array([0.3, 0.25, 0.45])
    found = set()
    for p in confident:
        axis = int(np.argmax(np.abs(p.normal)))
        assert abs(p.normal[axis]) > 0.995
        assert abs(abs(p.offset) - half[axis]) < 0.005  # on the face, not beside it
        assert p.confidence > 0.9
        found.add((axis, np.sign(p.offset * p.normal[axis])))
    assert len(found) == 6


@pytest.mark.parametrize("radius", [0.3, 0.5])
def test_a_sphere_has_no_confident_plane(radius: float) -> None:
    planes = detect_planes(_sphere_cloud(np.random.default_rng(1), radius))
    assert planes, "the detector should still report the patches it tried"
    assert not any(p.confident for p in planes)
    assert max(p.confidence for p in planes) < 0.4


def _cabinet_views():
    return box_views(CABINET, n_views=6, width=160, height=120, arc_deg=100.0, occluders=(SOFA,))


def test_hidden_targets_land_on_the_continued_front() -> None:
    views = _cabinet_views()
    planes = detect_planes(canonical_cloud(views))
    front = [p for p in planes if p.confident and abs(p.normal[1]) > 0.99 and abs(abs(p.offset) - 0.25) < 0.01]
    assert front, "the cabinet's visible front is a confident plane"
    targets = hidden_targets(views, planes)
    assert targets.count > 0
    w = views.intrinsics.width
    on_front = 0
    for i in range(len(views)):
        if len(targets.flat[i]) == 0:
            continue
        vv, uu = np.divmod(targets.flat[i], w)
        o, d = camera_rays(views.intrinsics, views.poses[i], uu, vv)
        z_per_t = d @ views.poses[i][:3, 2]
        world = o + d * (targets.depth[i] / z_per_t)[:, None]
        # every target lies on the cabinet's surface (one of its faces continued), none in the air
        lo, hi = np.array(CABINET[0][0]), np.array(CABINET[0][1])
        gap = np.maximum(np.maximum(lo - world, world - hi), 0).max(axis=1)
        face = np.minimum(np.abs(world - lo), np.abs(world - hi)).min(axis=1)
        assert np.all(gap < 0.025) and np.all(face < 0.01)  # a pixel here is ~2 cm on the cabinet
        # the hidden lower front: y = -0.25 under the sofa's top, normals facing -y (the cameras)
        lower = (np.abs(world[:, 1] + 0.25) < 0.01) & (np.abs(world[:, 0]) < 0.28) & (world[:, 2] < 0.45)
        assert np.all(targets.normal[i][lower] @ np.array([0.0, -1.0, 0.0]) > 0.99)
        assert np.all(targets.weight[i] > 0.5)
        on_front += int(lower.sum())
        # most of this view's hidden front gets a target
        hidden = views.updated_masks[i] & ~views.visible_masks[i]
        hv, hu = np.nonzero(hidden)
        ho, hd = camera_rays(views.intrinsics, views.poses[i], hu, hv)
        t = (-0.25 - ho[:, 1]) / hd[:, 1]
        hit = ho + t[:, None] * hd
        hidden_front = (np.abs(hit[:, 0]) < 0.28) & (hit[:, 2] > 0.02) & (hit[:, 2] < 0.43)
        got = np.isin(hv[hidden_front] * w + hu[hidden_front], targets.flat[i])
        assert got.mean() > 0.8
    assert on_front > 100


def test_priors_json_reports_planes_and_config_overrides(tmp_path) -> None:
    views = _cabinet_views()
    cfg = make_config("fast", ["priors.planes=true", "priors.planes_weight=0.05", "priors.plane_grow=0.5"])
    assert cfg.priors.planes and cfg.priors.planes_weight == 0.05 and cfg.priors.plane_grow == 0.5
    assert make_config("fast").priors.planes and not make_config("fast", ["priors.planes=false"]).priors.planes
    with pytest.raises(ConfigError):
        make_config("fast", ["priors.planes=maybe"])
    priors = ShapePriors.create(views, cfg, tmp_path, torch_device(), QUIET)
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())["planes"]
    assert report["status"] == "on" and priors.hidden is not None
    assert report["confident"] >= 1 and report["target_pixels"] == priors.hidden.count > 0
    assert report["visible_share_on_confident_planes"] > 0.8  # a box is its faces
    best = report["planes"][0]
    assert {"normal", "offset_m", "support", "area_m2", "bend_m", "confidence", "confident"} <= set(best)


def test_no_confident_plane_turns_the_prior_off(tmp_path) -> None:
    # a ball: its points make patches, none flat enough
    from recon_helpers import sphere_views

    views = sphere_views(n_views=6, width=96, height=72)
    priors = ShapePriors.create(views, make_config("fast", ["priors.planes=true"]), tmp_path, torch_device(), QUIET)
    report = json.loads((tmp_path / "priors" / "priors.json").read_text())["planes"]
    assert report["status"].startswith("off") and priors.hidden is None


def test_trainer_fits_the_plane_targets(tmp_path) -> None:
    views = _cabinet_views()
    cfg = make_config("fast", ["priors.planes=true", "schedule.iters=3", "fit_bounds=false"])
    trainer = Trainer(views, cfg, tmp_path)
    seen = set()
    for _ in range(3):
        seen |= set(trainer.step())
    assert {"plane_depth", "plane_normal"} <= seen
    off = Trainer(views, make_config("fast", ["priors.planes=false", "schedule.iters=1", "fit_bounds=false"]),
                  tmp_path / "off")
    assert "plane_depth" not in off.step()


def torch_device():
    import torch

    return torch.device("cpu")


class _SeenEmptyBehindFront:
    """Scan evidence that saw through everything behind the cabinet's front (as the side views
    of a chair see through the space under its seat, behind its backrest continued down)."""

    def empty(self, points, margin=0.02):
        return np.asarray(points)[:, 1] > -0.24


def test_a_plane_with_seen_empty_space_behind_it_is_not_continued() -> None:
    views = _cabinet_views()
    planes = detect_planes(canonical_cloud(views))
    solid = hidden_targets(views, planes)
    fronts = [p for p in planes if p.confident and abs(p.normal[1]) > 0.99]
    assert fronts and all(p.continued and p.unbacked < 0.02 for p in fronts)
    views.seen_through = _SeenEmptyBehindFront()
    hollow = hidden_targets(views, detect_planes(canonical_cloud(views)))
    assert hollow.count < solid.count
    for i in range(len(views)):  # nothing is left on the front
        world = target_points(views, hollow, i)
        assert not np.any((np.abs(world[:, 1] + 0.25) < 0.01) & (np.abs(world[:, 0]) < 0.28))
