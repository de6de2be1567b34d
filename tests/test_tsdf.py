"""TSDF baseline: analytic sphere views (tests/recon_helpers.py) and a generated scene."""

from __future__ import annotations

import numpy as np
import pytest
from recon_helpers import CENTER, RADIUS, hide_positive_x, sphere_views

from o2recon_core.fusion.tsdf import fuse_object
from o2recon_core.cli import main
from o2recon_core.errors import O2ReconError
from o2recon_core.evaluate import load_points, sample_surface, score
from o2recon_core.objects import list_objects
from o2recon_core.scan import open_scene


@pytest.fixture(scope="module")
def views():
    """Updated masks show the whole sphere; visible masks lose its +x half, as behind an occluder."""
    return hide_positive_x(sphere_views(n_views=8, width=80, height=60))


def test_fused_sphere_lies_on_the_sphere_in_world_coordinates(views):
    mesh = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(radii - RADIUS).max() < 0.02  # within a voxel
    assert np.median(np.abs(radii - RADIUS)) < 0.005
    # the ring of cameras (pitched down 0.3) never sees the bottom: it stays open, not walled off
    assert not mesh.is_watertight
    assert mesh.vertices[:, 2].min() > CENTER[2] - RADIUS + 0.02


def test_colours_come_from_the_observed_pixels(views):
    mesh = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    normals = (mesh.vertices - CENTER) / RADIUS
    expected = (normals * 0.5 + 0.5) * 255  # sphere_views shades pixels by their normal
    err = np.abs(mesh.visual.vertex_colors[:, :3].astype(float) - expected)
    assert np.median(err) < 12


def test_visible_masks_leave_the_hidden_part_out(views):
    partial = fuse_object(views, voxel_size=0.02)
    full = fuse_object(views, voxel_size=0.02, use_updated_masks=True)
    assert len(partial.faces) < 0.8 * len(full.faces)
    rng = np.random.default_rng(0)
    gt = sample_surface(full, 20_000, rng)
    m_partial, m_full = score(sample_surface(partial, 20_000, rng), gt), score(sample_surface(full, 20_000, rng), gt)
    assert m_full["fscore"] > 0.95
    assert m_partial["precision"] > 0.95 and m_partial["recall"] < m_full["recall"] - 0.1


def test_no_depth_in_the_masks_is_a_clear_error(views):
    empty = sphere_views(n_views=2, width=16, height=12)
    empty.visible_masks[:] = False
    with pytest.raises(O2ReconError, match="no valid depth"):
        fuse_object(empty)


def _score_file(pred, gt) -> dict:
    return score(load_points(pred, seed=0, max_points=40_000), load_points(gt, seed=1, max_points=40_000))


def test_generated_scene_visible_objects_score_high_and_hidden_parts_stay_missing(small_scene, tmp_path, capsys):
    """Acceptance: through the CLI on a generated scene, an unoccluded object is reconstructed
    (F@5cm >= 0.9 against what the cameras saw) and an occluded one is clearly incomplete."""
    usable = sorted((o for o in list_objects(open_scene(small_scene)) if o.usable), key=lambda o: o.occlusion)
    clear, hidden = usable[0], usable[-1]  # the pipeline refuses objects too few frames show
    assert clear.occlusion < 0.1 and hidden.occlusion > 0.3

    results = {}
    for obj in (clear, hidden):
        out = tmp_path / f"{obj.id}.ply"
        assert main(["baseline-tsdf", str(small_scene), "--object", str(obj.id), "--out", str(out)]) == 0
        results[obj.id] = {kind: _score_file(out, small_scene / "gt" / kind / f"{obj.id}.ply")
                           for kind in ("visible", "complete")}
    assert capsys.readouterr().out.count("vertices") == 2
    assert results[clear.id]["visible"]["fscore"] >= 0.9
    occluded = results[hidden.id]
    assert occluded["visible"]["fscore"] >= 0.85
    assert occluded["complete"]["fscore"] < occluded["visible"]["fscore"] - 0.2
    assert occluded["complete"]["recall"] < 0.6
