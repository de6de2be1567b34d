"""Bad input that used to give wrong answers with exit 0, or a traceback: each now gets one named line
and exit 2, or is skipped with its reason (issue 25). Small generated scenes, copied before changing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from PIL import Image

from o2recon_core.cli import main


def _copy(scene: Path, dst: Path) -> Path:
    return Path(shutil.copytree(scene, dst))


def _objects_json(scene: Path, capsys) -> dict:
    capsys.readouterr()
    assert main(["--progress", "quiet", "objects", str(scene), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_an_odd_first_colour_image_leaves_the_other_frames_counts_right(small_scene, tmp_path, capsys):
    odd = _copy(small_scene, tmp_path / "odd")
    with Image.open(odd / "color" / "0.jpg") as im:
        im.resize((im.width // 2, im.height // 2)).save(odd / "color" / "0.jpg")
    without = _copy(small_scene, tmp_path / "without")
    (without / "color" / "0.jpg").unlink()  # the same scan without frame 0: what the counts must be
    assert _objects_json(odd, capsys) == _objects_json(without, capsys)
    assert main(["--progress", "json", "objects", str(odd), "--json"]) == 0
    logs = [e["message"] for e in map(json.loads, capsys.readouterr().out.splitlines()) if e["event"] == "log"]
    assert any("1 colour image is" in line and "(frame 0)" in line for line in logs), logs


def test_colour_images_resized_without_their_intrinsics_refuse_the_scan(small_scene, tmp_path, capsys):
    odd = _copy(small_scene, tmp_path / "odd")
    for p in (odd / "color").iterdir():
        with Image.open(p) as im:
            im.resize((im.width // 2, im.height // 2)).save(p)
    capsys.readouterr()
    assert main(["--progress", "quiet", "objects", str(odd)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "intrinsic_color.txt: does not fit the colour images" in err


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("command", [
    ["run", "--simulate-sketch"], ["inpaint", "--simulate-sketch"], ["inpaint", "--sketch", "SKETCHES"],
    ["baseline-tsdf", "--out", "WORK/tsdf.ply"]])
def test_an_unknown_object_id_is_said_not_to_exist_first(small_scene, tmp_path, capsys, command):
    work = tmp_path / "work"
    (tmp_path / "sketches").mkdir()  # empty: the id must be blamed, not the folder
    argv = [str(tmp_path / "sketches") if a == "SKETCHES" else a.replace("WORK", str(work)) for a in command]
    capsys.readouterr()
    rest = [] if command[0] == "baseline-tsdf" else ["--work", str(work)]
    assert main(["--progress", "quiet", argv[0], str(small_scene), "--object", "999", *rest, *argv[1:]]) == 2
    err = _error_line(capsys)
    assert "no object 999: it does not exist in the instance images (objects: 1, 2, 3" in err, err
    assert "o2recon objects" in err and not work.exists()


def test_baseline_tsdf_selects_a_small_object_with_the_flags_run_takes(small_scene, tmp_path, capsys):
    from o2recon_core.cli import build_parser

    rows = _objects_json(small_scene, capsys)["objects"]
    small = next(r for r in rows if r["rule"] is None and r["frames"] >= 1)  # no rule takes it by default
    out = tmp_path / "tsdf.ply"
    base = ["--progress", "quiet", "baseline-tsdf", str(small_scene), "--object", str(small["id"]), "--out", str(out)]
    assert main(base) == 2 and not out.exists()
    assert "covers" in _error_line(capsys)
    flags = ["--min-frames", str(small["frames"]), "--up", "z", "--set", "selection.relative=false"]
    assert main(base + flags) == 0 and out.is_file()
    assert main(base + ["--set", f"selection.min_frames={small['frames']}", "--set",
                        "selection.small_scan_fraction=1.0"]) == 0
    run = build_parser().parse_args(["run", str(small_scene), "--object", str(small["id"]), "--work", str(tmp_path),
                                     "--no-inpaint", "--min-pixels", "100", *flags])
    assert (run.min_frames, run.min_pixels, run.up, run.overrides) == (small["frames"], 100, "z",
                                                                       ["selection.relative=false"])
    assert main(base + ["--set", "inpaint.seed=1"]) == 2  # only selection.* settings apply to a TSDF
    assert "takes selection.KEY=VALUE only" in _error_line(capsys)


# --- one line, not a traceback: a work folder's files and the settings -----------------------

TINY = ["rays.rays_per_iter=32", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
        "schedule.stage1_iters=1", "extract.resolution=32", "fusion.voxel_m=0.05"]


def _train(work: Path, *settings: str) -> int:
    return main(["--progress", "quiet", "train", str(work), "--iters", "2",
                 *sum((["--set", s] for s in (*TINY, *settings)), [])])


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A work folder with views, a 2-iteration checkpoint and its config.json."""
    from recon_helpers import sphere_views

    work = tmp_path_factory.mktemp("faults") / "work"
    sphere_views().save(work)
    assert _train(work) == 0
    return work


def _snapshot(work: Path) -> dict[str, bytes]:
    return {str(p.relative_to(work)): p.read_bytes() for p in sorted(work.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("setting, named", [("schedule.iters=inf", "schedule.iters='inf': expected a whole number"),
                                            ("schedule.lr=nan", "schedule.lr='nan': expected a finite number"),
                                            ("rays.rays_per_iter=0", "rays.rays_per_iter = 0 must be >= 1")])
def test_bad_settings_are_named_before_anything_is_written(trained, capsys, setting, named):
    before = _snapshot(trained)
    capsys.readouterr()
    assert _train(trained, setting) == 2
    assert named in _error_line(capsys)
    assert _snapshot(trained) == before  # train/config.json included


def test_broken_views_files_are_named(trained, tmp_path, capsys):
    work = _copy(trained, tmp_path / "work")
    data = (work / "views.npz").read_bytes()
    (work / "views.npz").write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    assert _train(work) == 2
    err = _error_line(capsys)
    assert "views.npz: unreadable, truncated or corrupt (BadZipFile" in err and "o2recon inpaint" in err
    work = _copy(trained, tmp_path / "work2")
    meta = json.loads((work / "views.json").read_text())
    del meta["frame_ids"]
    (work / "views.json").write_text(json.dumps(meta))
    assert _train(work) == 2
    assert "views.json: missing 'frame_ids'" in _error_line(capsys)


def _failing_writes(monkeypatch, code: int) -> None:
    """Every atomic write fails as on a read-only file system (EROFS: the temporary file cannot be
    created), without permission (EACCES), or on a full disk (ENOSPC: the temporary is /dev/full,
    so the writes themselves fail, with no file name, as on a real full disk)."""
    import errno
    import os
    import tempfile

    real = tempfile.mkstemp

    def mkstemp(prefix="", suffix="", dir=None):
        fd, tmp = real(prefix=prefix, suffix=suffix, dir=dir)
        os.close(fd)
        os.unlink(tmp)
        if code != errno.ENOSPC:
            raise OSError(code, os.strerror(code), tmp)
        os.symlink("/dev/full", tmp)
        return os.open(tmp, os.O_WRONLY), tmp

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full to fill a disk")
@pytest.mark.parametrize("code, says", [("EROFS", "the file system is read-only"), ("EACCES", "permission denied"),
                                        ("ENOSPC", "no space left on the device")])
def test_a_read_only_or_full_disk_gets_one_line_naming_the_file(trained, tmp_path, monkeypatch, capsys, code, says):
    import errno

    work = _copy(trained, tmp_path / "work")
    before = _snapshot(work)
    _failing_writes(monkeypatch, getattr(errno, code))
    capsys.readouterr()
    assert main(["--progress", "quiet", "train", str(work), "--resume", "--iters", "4",
                 *sum((["--set", s] for s in TINY), [])]) == 2
    err = _error_line(capsys)
    # the first file training writes (the priors' report, then the checkpoint), named as such
    assert err.startswith(f"error: {work}/") and says in err and err.split(":")[1].endswith(".json"), err
    assert ".tmp" not in err  # the destination is named, not the temporary file
    assert _snapshot(work) == before  # every file written before is intact, and no temporary is left
    assert main(["--progress", "quiet", "extract", str(work)]) == 2
    assert f"{work / 'mesh.ply'}: {says}" in _error_line(capsys)
    assert _snapshot(work) == before
