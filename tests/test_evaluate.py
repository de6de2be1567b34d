"""evaluate.py: known answers for the paper's metrics, file loading and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from o2recon_core.cli import main
from o2recon_core.errors import O2ReconError
from o2recon_core.evaluate import evaluate_paths, load_points, nearest_distances, sample_surface, score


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
    exact, _ = cKDTree(ref).query(query)
    d, within = nearest_distances(query, ref, [0.02, 0.1, 0.2])
    assert np.all(d >= exact - 1e-12)
    near = exact < 0.05
    np.testing.assert_allclose(d[near], exact[near])
    assert np.max(d - exact) < 0.01 * np.sqrt(3) and np.mean(d - exact) < 1e-3
    for t, hit in within.items():
        np.testing.assert_array_equal(hit, exact < t)


def test_cli_json_progress_mode_prints_one_result_line(spheres, capsys):
    assert main(["--progress", "json", "evaluate", str(spheres / "a.ply"), str(spheres / "a_copy.ply"), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    event = json.loads(lines[0])
    assert event["event"] == "result" and event["metrics"]["fscore"] == 1.0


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
