"""evaluate.py: known answers for the paper's metrics, normal consistency, the seen/hidden split,
file loading and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from o2recon_core.cli import main
from o2recon_core.errors import O2ReconError
from o2recon_core.evaluate import (evaluate_paths, load_points, load_samples, nearest_neighbours, sample_mesh,
                                   sample_surface, score, score_split, summary_line)


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    folder = tmp_path_factory.mktemp("spheres")
    r = 0.06
    for name, radius in (("a", r), ("a_copy", r), ("big", r + 0.03)):
        trimesh.creation.icosphere(subdivisions=4, radius=radius).export(folder / f"{name}.ply")
    return folder


def test_identical_meshes_score_perfectly(spheres):
    m = evaluate_paths(spheres / "a.ply", spheres / "a_copy.ply")
    assert m["fscore"] == 1.0 and m["precision"] == 1.0 and m["recall"] == 1.0
    assert m["accuracy_cm"] < 0.1 and m["completion_cm"] < 0.1 and m["chamfer_cm"] < 0.1
    assert m["accuracy_cm"] > 0  # two independent samplings, not the same points
    assert m["n_pred"] >= 10_000 and m["n_gt"] >= 10_000
    assert set(m["at"]) == {"2", "5", "10"}
    assert 0.99 < m["normal_consistency"] <= 1.0  # neighbours on adjacent facets of the icosphere differ a little
    assert m["normals"] == {"pred": "mesh faces", "gt": "mesh faces"}
    json.dumps(m)


def test_sphere_against_one_3cm_larger(spheres):
    m = evaluate_paths(spheres / "a.ply", spheres / "big.ply")
    assert m["accuracy_cm"] == pytest.approx(3.0, abs=0.3)
    assert m["completion_cm"] == pytest.approx(3.0, abs=0.3)
    assert m["chamfer_cm"] == pytest.approx(3.0, abs=0.3)
    assert m["at"]["5"]["fscore"] == 1.0 and m["fscore"] == 1.0
    assert m["at"]["2"]["fscore"] == 0.0
    assert m["at"]["10"]["fscore"] == 1.0


def test_partial_prediction_has_high_precision_and_low_recall():
    rng = np.random.default_rng(0)
    gt = rng.random((4000, 3)) * [1.0, 1.0, 0.0]  # a 1 m square
    pred = gt[gt[:, 0] < 0.25]  # only a quarter of it
    m = score(pred, gt, threshold_cm=5.0)
    assert m["precision"] == 1.0
    assert m["recall"] == pytest.approx(0.3, abs=0.05)  # the quarter plus a 5 cm band
    assert m["fscore"] == pytest.approx(2 * m["recall"] / (1 + m["recall"]))
    assert m["accuracy_cm"] == 0.0 and m["completion_cm"] > 10.0
    assert score(pred, gt, threshold_cm=3.0)["at"].keys() == {"2", "3", "5", "10"}


def test_surface_sampling_is_uniform_by_area():
    box = trimesh.creation.box(extents=(1.0, 1.0, 0.1))  # top and bottom hold 1/1.2 of the area
    pts = sample_surface(box, 60_000, np.random.default_rng(0))
    on_caps = np.mean(np.isclose(np.abs(pts[:, 2]), 0.05))
    assert on_caps == pytest.approx(1 / 1.2, abs=0.01)
    assert np.all(np.abs(pts) <= [0.5 + 1e-9, 0.5 + 1e-9, 0.05 + 1e-9])


def test_point_clouds_are_used_as_they_are(tmp_path):
    pts = np.random.default_rng(1).random((500, 3))
    trimesh.PointCloud(pts).export(tmp_path / "cloud.ply")
    np.testing.assert_allclose(np.sort(load_points(tmp_path / "cloud.ply"), axis=0), np.sort(pts, axis=0))
    assert len(load_points(tmp_path / "cloud.ply", max_points=100)) == 100


def test_missing_empty_and_unreadable_files_name_the_file(tmp_path):
    with pytest.raises(O2ReconError, match="missing.ply: no such"):
        load_points(tmp_path / "missing.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(O2ReconError, match="empty.ply"):
        load_points(tmp_path / "empty.ply")
    (tmp_path / "nothing.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                          "property float y\nproperty float z\nend_header\n")
    with pytest.raises(O2ReconError, match="nothing.ply"):
        load_points(tmp_path / "nothing.ply")
    (tmp_path / "junk.glb").write_bytes(b"not a glb at all")
    with pytest.raises(O2ReconError, match="junk.glb"):
        load_points(tmp_path / "junk.glb")


def test_cli_prints_json_and_a_readable_line(spheres, capsys):
    assert main(["evaluate", str(spheres / "a.ply"), str(spheres / "a_copy.ply"), "--json", "--threshold-cm", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["threshold_cm"] == 1.0 and out["fscore"] == 1.0 and set(out["at"]) == {"1", "2", "5", "10"}
    assert main(["evaluate", str(spheres / "a.ply"), str(spheres / "a_copy.ply")]) == 0
    assert "F@5cm 1.000" in capsys.readouterr().out
    assert main(["evaluate", str(spheres / "nope.ply"), str(spheres / "big.ply")]) == 2
    assert "nope.ply" in capsys.readouterr().err


def test_far_points_keep_exact_threshold_tests_and_near_exact_distances():
    rng = np.random.default_rng(2)
    ref = rng.random((20_000, 3)) * [1.0, 1.0, 0.0]  # a dense 1 m square
    query = rng.random((3000, 3)) * [1.2, 1.2, 0.3]  # up to 30 cm above it and 20 cm beyond its edges
    exact, nearest = cKDTree(ref).query(query)
    d, index, within = nearest_neighbours(query, ref, [0.02, 0.1, 0.2])
    assert np.all(d >= exact - 1e-12)
    near = exact < 0.05
    np.testing.assert_allclose(d[near], exact[near])
    np.testing.assert_array_equal(index[near], nearest[near])
    np.testing.assert_allclose(np.linalg.norm(query - ref[index], axis=1), d)  # the index is the point measured
    assert np.max(d - exact) < 0.01 * np.sqrt(3) and np.mean(d - exact) < 1e-3
    for t, hit in within.items():
        np.testing.assert_array_equal(hit, exact < t)


def test_cli_json_progress_mode_prints_one_result_line(spheres, capsys):
    assert main(["--progress", "json", "evaluate", str(spheres / "a.ply"), str(spheres / "a_copy.ply"), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    event = json.loads(lines[0])
    assert event["event"] == "result" and event["metrics"]["fscore"] == 1.0


def _patch(angle_deg: float = 0.0, side: float = 1.0) -> trimesh.Trimesh:
    """A square in the xy-plane, turned by `angle_deg` about the x axis through its centre."""
    h = side / 2
    patch = trimesh.Trimesh([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], [[0, 1, 2], [0, 2, 3]])
    return patch.apply_transform(trimesh.transformations.rotation_matrix(np.radians(angle_deg), [1, 0, 0]))


def test_normal_consistency_is_one_for_the_same_plane_and_the_cosine_for_a_turned_one():
    rng = np.random.default_rng(0)
    flat = sample_mesh(_patch(), 20_000, rng)
    assert score(flat, sample_mesh(_patch(), 20_000, rng))["normal_consistency"] == pytest.approx(1.0, abs=1e-12)
    turned = score(flat, sample_mesh(_patch(30.0), 20_000, rng))
    assert turned["normal_consistency"] == pytest.approx(np.cos(np.radians(30.0)), abs=1e-9)
    flipped = trimesh.Trimesh(_patch().vertices, _patch().faces[:, ::-1])  # orientation does not count
    assert score(flat, sample_mesh(flipped, 20_000, rng))["normal_consistency"] == pytest.approx(1.0, abs=1e-12)
    bare = score(flat.points, flat.points)  # arrays without normals: NC null, and says so
    assert bare["normal_consistency"] is None and bare["normals"] == {"pred": "none", "gt": "none"}


def test_point_clouds_get_estimated_normals(tmp_path):
    rng = np.random.default_rng(1)
    cloud = sample_mesh(_patch(40.0, 0.3), 10_000, rng).points + rng.normal(0.0, 0.001, (10_000, 3))  # 1 mm noise
    trimesh.PointCloud(cloud).export(tmp_path / "cloud.ply")
    _patch(0.0, 0.3).export(tmp_path / "flat.ply")
    samples = load_samples(tmp_path / "cloud.ply")
    assert samples.normals_from == "estimated (PCA)"
    np.testing.assert_allclose(np.linalg.norm(samples.normals, axis=1), 1.0)
    m = evaluate_paths(tmp_path / "cloud.ply", tmp_path / "flat.ply")
    assert m["normal_consistency"] == pytest.approx(np.cos(np.radians(40.0)), abs=0.01)


@pytest.fixture(scope="module")
def half_box():
    """A 40 cm box (complete), its x < 0 half (visible), and 30k samples of each."""
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4)).subdivide_to_size(0.1)  # edges split at x = 0
    seen = trimesh.Trimesh(box.vertices, box.faces[box.triangles_center[:, 0] < 0])
    rng = np.random.default_rng(3)
    return box, seen, sample_mesh(box, 30_000, rng), sample_mesh(seen, 30_000, rng)


#: The hidden points a prediction of the seen half alone recalls at 5 cm: the band 2-5 cm from
#: its edge (4 sides x 40 cm x 3 cm) over the hidden area (half the box less the 2 cm band).
_BAND = 4 * 0.4 * 0.03 / (0.48 - 4 * 0.4 * 0.02)


def test_split_tells_the_right_hidden_half_from_a_wrong_blob(half_box):
    box, seen, complete, visible = half_box
    rng = np.random.default_rng(4)
    right = score_split(sample_mesh(box, 30_000, rng), complete, visible)["split"]
    assert right["made_up_share"] == pytest.approx(0.5 - 4 * 0.4 * 0.02 / 0.96, abs=0.01)  # less a 2 cm band
    assert right["made_up_precision"] == 1.0 and right["hidden_recall"] == 1.0
    assert right["hidden_nc"] > 0.98 and right["made_up_nc"] > 0.98  # < 1 at the edges and right["unavailable"] == {}
    assert right["hidden_share"] == pytest.approx(right["n_hidden"] / len(complete.points))
    blob = trimesh.creation.icosphere(subdivisions=3, radius=0.1).apply_translation([0.45, 0.0, 0.0])
    wrong = score_split(sample_mesh(trimesh.util.concatenate([seen, blob]), 30_000, rng), complete, visible)["split"]
    assert wrong["made_up_precision"] == 0.0  # the blob lies 15 cm beyond the hidden face
    assert wrong["made_up_share"] == pytest.approx(blob.area / (blob.area + seen.area), abs=0.02)
    assert wrong["hidden_recall"] == pytest.approx(_BAND, abs=0.01)
    assert wrong["made_up_nc"] == pytest.approx(0.5, abs=0.05)  # a sphere against flat faces: |cos| of a random direction


def test_against_gt_visible_only_the_gt_side_of_nc_judges_the_seen_surface(half_box):
    """A completed box is faithful to its seen half: GT -> prediction NC is ~1, while the other
    way pairs the invented half's faces with the seen ones (|cos| ~0 across a face turn)."""
    box, _, complete, visible = half_box
    nc = score_split(sample_mesh(box, 30_000, np.random.default_rng(6)), complete, visible)["visible"]
    ways = nc["normal_consistency_directions"]
    assert ways["gt_to_pred"] > 0.98 and ways["pred_to_gt"] < ways["gt_to_pred"] - 0.15
    assert f"GT -> prediction {ways['gt_to_pred']:.3f}" in summary_line(nc)


def test_split_with_nothing_made_up_is_null_with_a_reason(half_box):
    _, seen, complete, visible = half_box
    result = score_split(sample_mesh(seen, 20_000, np.random.default_rng(5)), complete, visible)
    split = result["split"]
    assert split["n_made_up"] == 0 and split["made_up_share"] == 0.0
    assert split["made_up_precision"] is None and split["made_up_nc"] is None
    assert "nothing made up" in split["unavailable"]["made_up_precision"]
    assert split["hidden_recall"] == pytest.approx(_BAND, abs=0.01) and split["hidden_nc"] is not None
    assert result["visible"]["fscore"] == 1.0 and result["complete"]["recall"] < 0.7
    json.loads(json.dumps(result, allow_nan=False))
    everything_seen = score_split(complete, complete, complete)["split"]  # nothing hidden either
    assert everything_seen["hidden_recall"] is None and "nothing hidden" in everything_seen["unavailable"]["hidden_nc"]
    bare = score_split(complete.points, complete, visible)["split"]  # a prediction without normals
    assert bare["made_up_precision"] == 1.0 and bare["made_up_nc"] is None
    assert bare["unavailable"]["made_up_nc"].startswith("no normals")


def test_cli_visible_adds_the_split(half_box, tmp_path, capsys):
    box, seen, _, _ = half_box
    for name, mesh in (("box", box), ("seen", seen)):
        mesh.export(tmp_path / f"{name}.ply")
    args = ["evaluate", str(tmp_path / "seen.ply"), str(tmp_path / "box.ply"), "--visible", str(tmp_path / "seen.ply")]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["split"]["made_up_precision"] is None and out["visible"]["fscore"] == 1.0
    assert 0.9 < out["normal_consistency"] <= 1.0
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "made up (>= 2 cm from gt/visible): 0.0% of the prediction, precision@5cm n/a" in text
    assert "vs gt/visible: F@5cm 1.000" in text


def test_a_nan_vertex_is_named_and_nan_points_are_counted(tmp_path, capsys):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    mesh.vertices[7] = np.nan
    mesh.export(tmp_path / "nan.ply")
    with pytest.raises(O2ReconError, match=r"nan\.ply: 1 vertex\(es\) of its faces are NaN or infinite \(first: vertex 7"):
        load_points(tmp_path / "nan.ply")
    pts = np.random.default_rng(1).random((500, 3))
    pts[[3, 40, 41]] = np.nan
    trimesh.PointCloud(pts).export(tmp_path / "cloud.ply")
    notes: list[str] = []
    assert len(load_points(tmp_path / "cloud.ply", warn=notes.append)) == 497
    assert notes == [f"{tmp_path / 'cloud.ply'}: dropped 3 NaN or infinite point(s) of 500"]
    with pytest.warns(UserWarning, match="dropped 3 NaN"):
        load_points(tmp_path / "cloud.ply")
    trimesh.PointCloud(np.full((4, 3), np.nan)).export(tmp_path / "all_nan.ply")
    with pytest.raises(O2ReconError, match="no faces and no points but 4 NaN or infinite"):
        load_points(tmp_path / "all_nan.ply")
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "cloud.ply"), str(tmp_path / "nan.ply")]) == 2
    assert "vertex 7" in capsys.readouterr().err
