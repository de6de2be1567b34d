"""The add-on's pieces that need no Blender scene: PLY reading, the job runner, occlusion estimate."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
trimesh = pytest.importorskip("trimesh")

from o2recon_blender.jobs import CoreJob, parse_line  # noqa: E402
from o2recon_blender.ply import PlyError, read_ply  # noqa: E402
from o2recon_blender.survey import outline_occlusion  # noqa: E402

pytestmark = pytest.mark.blender


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_reader_matches_trimesh(tmp_path: Path, encoding: str):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    colors = np.random.default_rng(0).integers(0, 256, (len(mesh.vertices), 4)).astype(np.uint8)
    mesh.visual.vertex_colors = colors
    path = tmp_path / "m.ply"
    mesh.export(path, encoding=encoding)
    got = read_ply(path)
    np.testing.assert_allclose(got.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(got.faces, mesh.faces)
    np.testing.assert_allclose(got.colors * 255.0, colors, atol=1e-3)


def test_ply_reader_fans_polygons_and_names_bad_files(tmp_path: Path):
    path = tmp_path / "quad.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    got = read_ply(path)
    assert got.colors is None and got.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "bad.ply").write_bytes(b"not a mesh")
    with pytest.raises(PlyError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")


def test_parse_line_keeps_stray_output_as_log():
    assert parse_line('{"event": "progress", "step": 3, "total": 9}').data == {"step": 3, "total": 9}
    stray = parse_line("Warning: something printed by a library\n")
    assert stray.kind == "log" and "library" in stray.data["message"]
    assert parse_line("   \n") is None


def test_job_reports_a_crash_by_its_last_stderr_line(tmp_path: Path):
    script = tmp_path / "crash.py"
    script.write_text(textwrap.dedent("""\
        import json, sys
        print(json.dumps({"event": "log", "message": "starting"}), flush=True)
        raise RuntimeError("out of memory in the fake core")
    """))
    job = CoreJob([sys.executable, str(script)]).start()
    events = []
    assert job.wait(on_event=events.append, timeout=60) != 0
    assert [e.kind for e in events] == ["log", "exit"]
    assert job.error == "RuntimeError: out of memory in the fake core" and job.result is None


def test_job_that_cannot_start_is_an_error_not_an_exception(tmp_path: Path):
    job = CoreJob([str(tmp_path / "missing-python"), "-m", "o2recon_core"]).start()
    assert job.wait(timeout=10) == -1 and "cannot start" in job.error


def test_outline_occlusion_sees_a_nearer_occluder():
    depth = np.full((40, 40), 2.0, np.float32)
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    assert outline_occlusion(mask, depth) == 0.0
    depth[10:30, 20:40] = np.where(mask[10:30, 20:40], 2.0, 1.0)  # something nearer to the right
    depth[:, 30:] = 1.0
    assert 0.15 < outline_occlusion(mask, depth) < 0.35
