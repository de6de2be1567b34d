"""ScanNet export-folder reader: layout, registration onto the depth grid, labels, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from o2recon_core.errors import ScanError
from o2recon_core.scan import open_scene
from o2recon_core.scan.labels import NYU40_NAMES, LABELS_TSV
from scan_fixture import COLOR_K, DEPTH_K, render, ring_poses, write_export_scene, write_matrix


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_export_scene(tmp_path_factory.mktemp("export") / "scene0000_00", n_frames=8, tsv=True)


def _copy(src: Path, dst: Path) -> Path:
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_open_scene_reads_cameras_frames_and_labels(scene_dir):
    scene = open_scene(scene_dir)
    assert scene.name == "scene0000_00" and scene.frame_ids == list(range(8)) and scene.skipped == {}
    assert scene.depth_intrinsics == DEPTH_K and scene.color_intrinsics == COLOR_K
    assert scene.label_size == (COLOR_K.width, COLOR_K.height)
    assert scene.label_name(2) == "office chair" and scene.label_name(7) == "coffee table"
    np.testing.assert_allclose(scene.poses[3], ring_poses(8)[3], atol=1e-6)


def test_rgbd_registers_colour_and_labels_onto_the_depth_grid(scene_dir):
    scene = open_scene(scene_dir)
    frame = scene.rgbd(5)
    z, ids = render(DEPTH_K, scene.poses[5])
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (DEPTH_K.height, DEPTH_K.width)
    np.testing.assert_allclose(frame.depth, z, atol=6e-4)  # mm quantisation
    assert (frame.depth[ids == 0] == 0).all()  # zero depth stays invalid
    assert np.mean(frame.instance == ids) > 0.97
    red = frame.color[..., 0].astype(int) - frame.color[..., 1]
    assert np.mean((red > 80) == (ids == 1)) > 0.95


def test_label_images_at_another_resolution(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=2, label_size=(64, 48))
    scene = open_scene(root)
    assert scene.label_size == (64, 48)
    _, ids = render(DEPTH_K, scene.poses[0])
    assert np.mean(scene.rgbd(0).instance == ids) > 0.95


def test_png_colour_and_nyu40_fallback(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=2)
    for p in (root / "color").glob("*.jpg"):
        Image.open(p).save(p.with_suffix(".png"))
        p.unlink()
    scene = open_scene(root)
    assert scene.color(1).shape == (COLOR_K.height, COLOR_K.width, 3)
    assert scene.label_name(2) == NYU40_NAMES[2] == "floor" and NYU40_NAMES[40] == "otherprop"


def test_tsv_in_parent_folder(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=1, tsv=True)
    (root / LABELS_TSV).rename(tmp_path / LABELS_TSV)
    assert open_scene(root).label_name(7) == "coffee table"


def test_bad_tsv_names_the_file(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=1)
    (root / LABELS_TSV).write_text("id\tname\n1\tchair\n")
    with pytest.raises(ScanError, match=r"labels.combined.tsv: missing column\(s\) raw_category"):
        open_scene(root)


def test_invalid_poses_and_incomplete_frames_are_skipped_with_reasons(tmp_path, scene_dir):
    root = _copy(scene_dir, tmp_path / "s")
    write_matrix(root / "pose" / "1.txt", np.full((4, 4), -np.inf))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    write_matrix(root / "pose" / "2.txt", bad)
    nan = np.eye(4)
    nan[1, 3] = np.nan
    write_matrix(root / "pose" / "3.txt", nan)
    (root / "pose" / "4.txt").write_text("not a pose\n")
    (root / "depth" / "5.png").unlink()
    (root / "color" / "6.jpg").unlink()
    scene = open_scene(root)
    assert scene.frame_ids == [0, 7]
    assert "not finite" in scene.skipped[1] and "not finite" in scene.skipped[3]
    assert "not a rigid" in scene.skipped[2]
    assert "unreadable pose" in scene.skipped[4]
    assert scene.skipped[5] == "no depth image" and scene.skipped[6] == "no colour image"


def test_missing_or_corrupt_files_at_read_time_name_the_file(tmp_path, scene_dir):
    root = _copy(scene_dir, tmp_path / "s")
    scene = open_scene(root)
    (root / "color" / "2.jpg").unlink()
    with pytest.raises(ScanError, match=r"color/2\.jpg: missing"):
        scene.color(2)
    (root / "instance-filt" / "3.png").write_bytes(b"garbage")
    with pytest.raises(ScanError, match=r"instance-filt/3\.png: not a readable image"):
        scene.instance(3)


def test_depth_of_wrong_size_or_dtype(tmp_path, scene_dir):
    root = _copy(scene_dir, tmp_path / "s")
    Image.fromarray(np.zeros((40, 60), np.uint16)).save(root / "depth" / "1.png")
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(root / "depth" / "2.png")
    scene = open_scene(root)
    with pytest.raises(ScanError, match=r"depth/1\.png: depth image is 60x40, expected 64x48"):
        scene.depth(1)
    with pytest.raises(ScanError, match=r"depth/2\.png: depth image is uint8 .* expected single-channel uint16"):
        scene.depth(2)


def test_no_frames_missing_intrinsics_and_foreign_extrinsics(tmp_path, scene_dir):
    empty = tmp_path / "empty"
    (empty / "intrinsic").mkdir(parents=True)
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        write_matrix(empty / "intrinsic" / name, np.eye(4))
    with pytest.raises(ScanError, match="empty: no frames"):
        open_scene(empty)
    root = _copy(scene_dir, tmp_path / "s")
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(ScanError, match=r"intrinsic_depth\.txt: missing"):
        open_scene(root)
    root = _copy(scene_dir, tmp_path / "t")
    E = np.eye(4)
    E[0, 3] = 0.05
    write_matrix(root / "intrinsic" / "extrinsic_depth.txt", E)
    with pytest.raises(ScanError, match="extrinsic_depth.txt: depth extrinsic is not the identity"):
        open_scene(root)
    with pytest.raises(ScanError, match="does not exist"):
        open_scene(tmp_path / "nowhere")


def test_zero_padded_file_names(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=3)
    for sub in ("color", "depth", "pose", "instance-filt", "label-filt"):
        for p in (root / sub).iterdir():
            p.rename(p.with_name(f"{int(p.stem):06d}{p.suffix}"))
    scene = open_scene(root)
    assert scene.frame_ids == [0, 1, 2]
    assert scene.rgbd(2).instance.any() and scene.label(2).any()


def test_frames_without_instance_or_label_image_are_skipped(tmp_path):
    root = write_export_scene(tmp_path / "s", n_frames=4)
    (root / "instance-filt" / "1.png").unlink()
    (root / "label-filt" / "2.png").unlink()
    scene = open_scene(root)
    assert scene.frame_ids == [0, 3]
    assert scene.skipped == {1: "no instance image", 2: "no label image"}


def _resize(path: Path, size: tuple[int, int]) -> None:
    with Image.open(path) as im:
        resized = im.resize(size)
    resized.save(path)


def test_every_frames_image_size_is_checked_at_open(tmp_path, scene_dir):
    root = _copy(scene_dir, tmp_path / "s")
    _resize(root / "color" / "0.jpg", (64, 48))  # the first frame: its size must not become the scan's
    _resize(root / "depth" / "3.png", (32, 24))
    _resize(root / "instance-filt" / "5.png", (64, 48))
    (root / "label-filt" / "6.png").write_bytes(b"not a png")
    scene = open_scene(root)
    assert scene.frame_ids == [1, 2, 4, 7]
    assert scene.color_intrinsics == COLOR_K and scene.depth_intrinsics == DEPTH_K
    assert scene.label_size == (COLOR_K.width, COLOR_K.height)
    assert scene.skipped[0] == "colour image is 64x48, expected 128x96 like the scan's other colour images"
    assert scene.skipped[3] == "depth image is 32x24, expected 64x48 like the scan's other depth images"
    assert scene.skipped[5].startswith("instance image is 64x48, expected 128x96")
    assert scene.skipped[6].startswith("unreadable label image (not a readable image")


def test_images_that_disagree_with_the_calibration_refuse_the_scan(tmp_path, scene_dir):
    root = _copy(scene_dir, tmp_path / "s")
    for p in (root / "color").iterdir():  # every colour image halved, the intrinsics left as they were
        _resize(p, (64, 48))
    with pytest.raises(ScanError, match=r"intrinsic_color\.txt: does not fit the colour images \(64x48\): "
                                        r"the intrinsics put the principal point at \(64\.0, 47\.0\)"):
        open_scene(root)
    root = _copy(scene_dir, tmp_path / "t")
    for i in range(4):  # half the frames of one size, half of another: which are right cannot be told
        _resize(root / "color" / f"{i}.jpg", (120, 90))
    with pytest.raises(ScanError, match=r"color: the colour images disagree in size \(.*120x90 in 4 frame\(s\)"):
        open_scene(root)
    root = _copy(scene_dir, tmp_path / "u")
    for p in (root / "instance-filt").iterdir():
        _resize(p, (64, 64))
    with pytest.raises(ScanError, match="another aspect ratio than the 128x96 colour images"):
        open_scene(root)


def test_skipped_frames_are_counted_per_reason_with_the_first_ids(tmp_path, scene_dir):
    from o2recon_core.scan.calibration import skipped_summary

    root = _copy(scene_dir, tmp_path / "s")
    for i in (1, 2, 3, 5):
        (root / "depth" / f"{i}.png").unlink()
    write_matrix(root / "pose" / "6.txt", np.full((4, 4), -np.inf))
    scene = open_scene(root)
    assert skipped_summary(scene.skipped) == ("5 frame(s) skipped: 4 no depth image (frames 1, 2, 3, ...); "
                                              "1 pose is not finite (tracking lost: -inf/nan) (frame 6)")
    for i in (0, 4, 7):
        (root / "depth" / f"{i}.png").unlink()
    with pytest.raises(ScanError, match=r"no usable frames: 8 frame\(s\) skipped: 7 no depth image "
                                        r"\(frames 0, 1, 2, \.\.\.\); 1 pose is not finite"):
        open_scene(root)
