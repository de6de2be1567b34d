"""Raw .sens reading: round trip through write_sens, labels from the zips, truncation, bad input."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ScanError
from o2recon_core.objects import list_objects
from o2recon_core.scan import open_scene, write_sens
from o2recon_core.scan.sens import label_zip_paths
from scan_fixture import COLOR_K, DEPTH_K, frame_images, render, ring_poses

N = 6


def _frames(poses):
    for pose in poses:  # an invalid pose keeps its images from the identity camera
        color, depth, _, _ = frame_images(pose if np.all(np.isfinite(pose)) else np.eye(4),
                                          (COLOR_K.width, COLOR_K.height))
        yield color, depth, pose


def _write_scan(folder: Path, poses=None, zips: bool = True, label_size=(64, 48)) -> Path:
    poses = ring_poses(N) if poses is None else poses
    folder.mkdir(parents=True, exist_ok=True)
    sens = folder / f"{folder.name}.sens"
    assert write_sens(sens, COLOR_K, DEPTH_K, _frames(poses)) == len(poses)
    if zips:
        inst_zip, label_zip = label_zip_paths(sens)
        with zipfile.ZipFile(inst_zip, "w") as zi, zipfile.ZipFile(label_zip, "w") as zl:
            for i, pose in enumerate(poses):
                if np.all(np.isfinite(pose)):
                    _, _, inst, label = frame_images(pose, label_size)
                else:
                    inst, label = np.zeros(label_size[::-1], np.uint8), np.zeros(label_size[::-1], np.uint16)
                zi.writestr(f"instance-filt/{i}.png", _png(inst))
                zl.writestr(f"label-filt/{i}.png", _png(label))
    return sens


def _png(a: np.ndarray) -> bytes:
    import cv2
    return cv2.imencode(".png", a)[1].tobytes()


@pytest.fixture(scope="module")
def sens_path(tmp_path_factory) -> Path:
    return _write_scan(tmp_path_factory.mktemp("sens") / "scene0001_00")


def test_round_trip(sens_path):
    scene = open_scene(sens_path)
    assert scene.name == "scene0001_00" and scene.frame_ids == list(range(N)) and scene.depth_scale == 1000.0
    assert scene.depth_intrinsics == DEPTH_K and scene.color_intrinsics == COLOR_K and scene.label_size == (64, 48)
    for fid, pose in enumerate(ring_poses(N)):
        np.testing.assert_allclose(scene.poses[fid], pose, atol=1e-6)
    color, depth, _, _ = frame_images(ring_poses(N)[2], (64, 48))
    np.testing.assert_array_equal(scene.source.read_depth(2), depth)  # zlib depth is lossless
    assert np.abs(scene.color(2).astype(int) - color).mean() < 3  # JPEG
    frame = scene.rgbd(2)
    _, ids = render(DEPTH_K, scene.poses[2])
    assert np.mean(frame.instance == ids) > 0.95
    assert scene.label_name(2) == "floor"  # no tsv: NYU40 names


def test_scan_folder_with_one_sens_opens_it(sens_path):
    scene = open_scene(sens_path.parent)
    assert scene.path == sens_path
    assert [s.id for s in list_objects(scene)] == [1, 2]


def test_invalid_poses_are_skipped(tmp_path):
    poses = ring_poses(N)
    poses[1] = np.full((4, 4), -np.inf)
    poses[4][:3, :3] *= 1.5
    sens = _write_scan(tmp_path / "s", poses=poses)
    scene = open_scene(sens)
    assert scene.frame_ids == [0, 2, 3, 5]
    assert "not finite" in scene.skipped[1] and "not a rigid" in scene.skipped[4]


def test_depth_shift_sets_depth_scale(tmp_path):
    sens = tmp_path / "d.sens"
    depth = np.full((DEPTH_K.height, DEPTH_K.width), 500, np.uint16)
    color = np.zeros((COLOR_K.height, COLOR_K.width, 3), np.uint8)
    write_sens(sens, COLOR_K, DEPTH_K, [(color, depth, np.eye(4))], depth_shift=250.0)
    scene = open_scene(sens)
    assert scene.depth_scale == 250.0
    assert np.allclose(scene.depth(0), 2.0)


def test_truncated_sens_names_the_file(tmp_path, sens_path):
    data = sens_path.read_bytes()
    header = 12 + len("o2recon") + 4 * 64 + 32
    for cut in (len(data) - 10, header + 40, header - 5, 3):  # image data, frame header, header
        bad = tmp_path / f"cut{cut}.sens"
        bad.write_bytes(data[:cut])
        with pytest.raises(ScanError, match=rf"cut{cut}\.sens: truncated"):
            open_scene(bad)


def test_unsupported_extrinsic_and_compression(tmp_path, sens_path):
    data = bytearray(sens_path.read_bytes())
    name_len = struct.unpack_from("<Q", data, 4)[0]
    mats = 12 + name_len
    bad = bytearray(data)
    struct.pack_into("<f", bad, mats + 16 * 4 * 3 + 3 * 4, 0.1)  # depth extrinsic x translation
    (tmp_path / "e.sens").write_bytes(bad)
    with pytest.raises(ScanError, match="e.sens: depth extrinsic is not the identity"):
        open_scene(tmp_path / "e.sens")
    bad = bytearray(data)
    struct.pack_into("<i", bad, mats + 16 * 4 * 4 + 4, 2)  # depth compression occi_ushort
    (tmp_path / "c.sens").write_bytes(bad)
    with pytest.raises(ScanError, match="depth compression type 2 is unsupported"):
        open_scene(tmp_path / "c.sens")
    bad = bytearray(data)
    struct.pack_into("<I", bad, 0, 3)
    (tmp_path / "v.sens").write_bytes(bad)
    with pytest.raises(ScanError, match="version 3"):
        open_scene(tmp_path / "v.sens")


def test_labels_missing_from_zip_or_no_zip(tmp_path):
    sens = _write_scan(tmp_path / "s", zips=False)
    scene = open_scene(sens)
    assert scene.label_size == (COLOR_K.width, COLOR_K.height)
    with pytest.raises(ScanError, match=r"s_2d-instance-filt\.zip: missing"):
        scene.instance(0)
    assert (scene.label(0) == 0).all()
    inst_zip, _ = label_zip_paths(sens)
    with zipfile.ZipFile(inst_zip, "w") as z:
        z.writestr("instance-filt/0.png", _png(np.zeros((48, 64), np.uint8)))
        z.writestr("instance-filt/1.png", b"corrupt")
    scene = open_scene(sens)
    # a corrupt image is found at open: its frame is skipped with the reason, not failed on later
    assert scene.frame_ids == [0] and scene.skipped[2] == "no instance image"
    assert scene.skipped[1].startswith("unreadable instance image (not a readable image")
    with pytest.raises(ScanError, match=r"s_2d-instance-filt\.zip/instance-filt/1\.png: not a readable image"):
        scene.instance(1)


def test_write_sens_checks_its_input(tmp_path):
    K = Intrinsics(10, 10, 3.5, 3.5, 8, 8)
    with pytest.raises(ValueError, match="frame 0: depth must be"):
        write_sens(tmp_path / "x.sens", K, K, [(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.float32), np.eye(4))])
    assert not (tmp_path / "x.sens").exists()


def test_label_sizes_are_checked_for_every_frame_and_the_header_against_its_intrinsics(tmp_path):
    sens = _write_scan(tmp_path / "s")
    inst_zip, _ = label_zip_paths(sens)
    with zipfile.ZipFile(inst_zip) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["instance-filt/0.png"] = _png(np.zeros((24, 32), np.uint8))  # the first frame's must not rule
    with zipfile.ZipFile(inst_zip, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    scene = open_scene(sens)
    assert scene.label_size == (64, 48) and scene.frame_ids == list(range(1, N))
    assert scene.skipped == {0: "instance image is 32x24, expected 64x48 like the scan's other instance images"}
    bad = tmp_path / "b"
    bad.mkdir()
    half = Intrinsics(COLOR_K.fx, COLOR_K.fy, COLOR_K.cx, COLOR_K.cy, COLOR_K.width // 2, COLOR_K.height // 2)
    frames = [(np.zeros((half.height, half.width, 3), np.uint8), np.ones((DEPTH_K.height, DEPTH_K.width), np.uint16),
               np.eye(4))]
    write_sens(bad / "b.sens", half, DEPTH_K, frames)
    with pytest.raises(ScanError, match="b.sens: the header's colour size 64x48 does not fit its intrinsics"):
        open_scene(bad / "b.sens")
