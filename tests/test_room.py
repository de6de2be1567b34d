"""`o2recon room` (issue 24): the background and one mesh per instance, no hole where an object
stood. One room of the small generated scene is built through the CLI and shared by the tests."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from o2recon_blender.io.ply import read_ply
from o2recon_core.cli import main
from o2recon_core.mesh import color_vertices, rasterize_first_hits
from o2recon_core.mesh_attributes import observation_shares
from o2recon_core.objects import list_objects
from o2recon_core.room.fill import BEHIND_M
from o2recon_core.scan import open_scene
from o2recon_core.scan.groundtruth import complete_mesh_path, visible_mesh_path

#: The completed object of the test: the ottoman, its complete ground truth standing in for a completion.
COMPLETED_ID = 6
#: Bounding boxes against gt/visible on the small scene. At full size (640x480 depth) every object
#: the release's rule accepts is within 5 cm (benchmarks/room.py, docs/room.md); a depth pixel of
#: the small scene is 4x as wide, and the cabinet 52% hidden behind the sofa takes 6 cm of its rim.
SMALL_BOX_TOLERANCE_M = 0.07


def _completed_work(scene: Path, folder: Path) -> tuple[Path, float]:
    """An `o2recon run` work folder whose mesh is the ottoman's complete ground truth, vertices
    near gt/visible marked observed; returns it and the observed share of its surface (by area,
    as `mesh_attributes.observation_shares` reports it)."""
    sc = open_scene(scene)
    mesh = trimesh.load(complete_mesh_path(sc, COMPLETED_ID), process=False)
    visible = trimesh.load(visible_mesh_path(sc, COMPLETED_ID), process=False)
    from scipy.spatial import cKDTree

    near = cKDTree(visible.vertices).query(mesh.vertices)[0] < 0.02
    mesh = color_vertices(mesh, np.tile([0.8, 0.7, 0.6], (len(mesh.vertices), 1)))
    mesh.vertex_attributes["observed"] = near.astype(np.uint8)
    mesh.vertex_attributes["confidence"] = np.where(near, 1.0, 0.5).astype(np.float32)
    folder.mkdir(parents=True)
    (folder / "views.json").write_text(json.dumps({"object_id": COMPLETED_ID}))
    (folder / "mesh.ply").write_bytes(mesh.export(file_type="ply"))
    return folder, observation_shares(mesh)["observed_share"]


@pytest.fixture(scope="module")
def room(small_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("room")
    work, observed = _completed_work(small_scene, tmp / "object-6")
    out = tmp / "room"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["--progress", "json", "room", str(small_scene), "--out", str(out), "--completed", str(work)])
    assert code == 0
    events = [json.loads(line) for line in stdout.getvalue().splitlines()]
    return {"out": out, "json": json.loads((out / "room.json").read_text()), "events": events,
            "observed": observed, "scene": open_scene(small_scene)}


def _ply_header(path: Path) -> str:
    data = path.read_bytes()
    return data[:data.index(b"end_header")].decode("ascii")


@pytest.mark.slow  # the shared room: about 10 s to build
def test_room_json_lists_the_background_and_every_instance(room: dict) -> None:
    meta, out = room["json"], room["out"]
    assert meta["version"] == 1 and Path(meta["scene"]) == room["scene"].path.resolve()
    assert np.allclose(meta["up"], [0, 0, 1], atol=0.02) and np.allclose(meta["floor"]["normal"], meta["up"])
    background, *objects = meta["meshes"]
    assert background["name"] == "background" and background["kind"] == "background"
    ids = sorted(int(i) for i in np.unique([room["scene"].instance(f) for f in room["scene"].frame_ids]) if i > 0)
    assert [o["id"] for o in objects] == ids
    for entry in meta["meshes"]:
        path = out / entry["ply"]
        mesh = read_ply(path)  # Blender's torch-free reader
        assert len(mesh.faces) == entry["faces"] > 0 and mesh.colors is not None
        assert np.allclose(mesh.vertices.min(axis=0), entry["bbox_min"], atol=1e-5)
        assert np.allclose(entry["center"], (np.array(entry["bbox_min"]) + entry["bbox_max"]) / 2)
        header = _ply_header(path)
        assert "binary_little_endian" in header and "property uchar observed" in header
        assert "property float confidence" in header and "property uchar red" in header
        assert entry["glb"] is None
    for o in objects:
        assert o["name"] == f"{o['id']}-{o['label']}" and o["ply"] == f"objects/{o['name']}.ply"
        if o["id"] == COMPLETED_ID:
            assert o["source"] == "completed"
            assert room["observed"] < 0.9 and o["observed_share"] == pytest.approx(room["observed"], abs=1e-3)
            assert o["completed_share"] == pytest.approx(1 - room["observed"], abs=1e-3)
        else:
            assert o["source"] == "tsdf" and o["observed_share"] == 1.0


@pytest.mark.slow
def test_object_boxes_match_their_visible_ground_truth(room: dict) -> None:
    scene = room["scene"]
    usable = {s.id for s in list_objects(scene) if s.usable}
    assert len(usable) >= 5
    for o in room["json"]["meshes"][1:]:
        if o["id"] not in usable:
            continue
        gt = trimesh.load(complete_mesh_path(scene, o["id"]) if o["source"] == "completed"
                          else visible_mesh_path(scene, o["id"]), process=False)
        lo, hi = np.asarray(o["bbox_min"]), np.asarray(o["bbox_max"])
        error = max(np.abs(lo - gt.bounds[0]).max(), np.abs(hi - gt.bounds[1]).max())
        assert error < SMALL_BOX_TOLERANCE_M, (o["name"], lo - gt.bounds[0], hi - gt.bounds[1])


def _footprint_shares(room: dict, background: trimesh.Trimesh) -> dict[str, float]:
    """Per fused object the scan frame showing it most: the share of its pixels (valid depth)
    where the background mesh, rendered without the object, is hit."""
    scene = room["scene"]
    usable = {s.id for s in list_objects(scene) if s.usable}
    shares = {}
    frames = {f: scene.rgbd(f) for f in scene.frame_ids}
    for o in room["json"]["meshes"][1:]:
        if o["id"] not in usable or o["source"] != "tsdf":
            continue
        fid = max(frames, key=lambda f: int(((frames[f].instance == o["id"]) & (frames[f].depth > 0)).sum()))
        frame = frames[fid]
        footprint = (frame.instance == o["id"]) & (frame.depth > 0)
        _, face = rasterize_first_hits(np.asarray(background.vertices), np.asarray(background.faces),
                                        frame.intrinsics, frame.pose, stride=1)
        shares[o["name"]] = float((face[footprint] >= 0).mean())
    return shares


@pytest.mark.slow
def test_removing_an_object_leaves_no_hole_in_the_background(room: dict) -> None:
    background = trimesh.load(room["out"] / "background.ply", process=False)
    shares = _footprint_shares(room, background)
    assert len(shares) >= 4 and min(shares.values()) >= 0.9, shares
    # without the planes' fill (its vertices lie BEHIND_M behind a plane) the footprints show holes
    v = np.asarray(background.vertices)
    fill = np.zeros(len(v), bool)
    for plane in room["json"]["build"]["planes"]:
        fill |= np.abs(v @ np.asarray(plane["normal"]) + plane["offset"] + BEHIND_M) < 2e-4
    assert 0 < fill.mean() < 0.5
    fused = background.copy()
    fused.update_faces(~fill[background.faces].all(axis=1))
    holes = _footprint_shares(room, fused)
    assert min(holes.values()) < 0.8, holes
    print("footprint hit by the background, with / without the fill:",
          {k: (round(shares[k], 3), round(holes[k], 3)) for k in shares})


@pytest.mark.slow
def test_progress_is_reported_per_batch_of_frames(room: dict) -> None:
    events = room["events"]
    frames = [e for e in events if e["event"] == "progress" and e["stage"] == "room frames"]
    total = len(room["scene"].frame_ids)
    assert [e["step"] for e in frames] == list(range(10, total, 10)) + [total]
    objects = [e for e in events if e["event"] == "progress" and e["stage"] == "room objects"]
    assert [e["step"] for e in objects] == list(range(1, len(room["json"]["meshes"])))
    assert events[-1]["event"] == "result" and events[-1]["meshes"] == len(room["json"]["meshes"])


def test_a_work_folder_without_its_files_is_named(small_scene: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    empty = tmp_path / "work"
    empty.mkdir()
    assert main(["room", str(small_scene), "--out", str(tmp_path / "room"), "--completed", str(empty)]) == 2
    assert f"{empty / 'views.json'}: missing" in capsys.readouterr().err
    assert main(["room", str(small_scene), "--out", str(tmp_path / "room"), "--run-scene", str(empty)]) == 2
    assert f"{empty / 'scene.json'}: missing" in capsys.readouterr().err
    (empty / "views.json").write_text(json.dumps({"object_id": 3}))
    assert main(["room", str(small_scene), "--out", str(tmp_path / "room"), "--completed", str(empty)]) == 2
    assert f"{empty / 'mesh.ply'}: missing" in capsys.readouterr().err
    assert not (tmp_path / "room").exists()


@pytest.mark.slow
def test_the_room_picture_shows_the_meshes_and_a_moved_object(room: dict, tmp_path: Path) -> None:
    from PIL import Image

    from o2recon_core.room.picture import BACKDROP, draw_room

    still = np.asarray(Image.open(draw_room(room["out"], tmp_path / "room.png", size=(320, 240))).convert("RGB"))
    moved = np.asarray(Image.open(draw_room(room["out"], tmp_path / "moved.png", size=(320, 240),
                                            moved={"2-sofa": np.array([0.0, -1.0, 0.0])})).convert("RGB"))
    assert still.shape == (240, 320, 3)
    assert (np.abs(still.astype(int) - BACKDROP).sum(axis=2) > 30).mean() > 0.4  # the room fills the picture
    assert (np.abs(still.astype(int) - moved).sum(axis=2) > 30).mean() > 0.02  # the sofa is elsewhere


def test_a_run_scene_folder_gives_its_completed_objects(tmp_path: Path) -> None:
    from o2recon_core.errors import O2ReconError
    from o2recon_core.room import completed_from_scene_work

    (tmp_path / "object-4").mkdir()
    (tmp_path / "object-4" / "mesh.ply").write_bytes(trimesh.creation.box().export(file_type="ply"))
    lines = [{"id": 4, "status": "ok", "mesh": "object-4/mesh.ply"}, {"id": 2, "status": "failed", "error": "x"}]
    (tmp_path / "scene.json").write_text(json.dumps({"objects": lines}))
    [done] = completed_from_scene_work(tmp_path)
    assert (done.object_id, done.mesh) == (4, tmp_path / "object-4" / "mesh.ply")
    lines[1] = {"id": 2, "status": "ok", "mesh": "object-2/mesh.ply"}
    (tmp_path / "scene.json").write_text(json.dumps({"objects": lines}))
    with pytest.raises(O2ReconError, match="object-2/mesh.ply: missing, though .*scene.json says object 2"):
        completed_from_scene_work(tmp_path)


@pytest.mark.acceptance
def test_full_size_object_boxes_are_within_5cm_of_their_visible_ground_truth(tmp_path: Path) -> None:
    """Issue 24's check on the full-size seed-0 scene (a minute to generate, about one to build)."""
    from o2recon_core.room import build_room
    from o2recon_core.synth import generate_scene

    scene_path = generate_scene(tmp_path / "scene", seed=0, small=False, noise=True)
    summary = build_room(scene_path, tmp_path / "room")
    scene = open_scene(scene_path)
    usable = {s.id for s in list_objects(scene) if s.usable}
    checked = 0
    for o in summary["meshes"][1:]:
        if o["id"] in usable:
            gt = trimesh.load(visible_mesh_path(scene, o["id"]), process=False)
            error = max(np.abs(np.asarray(o["bbox_min"]) - gt.bounds[0]).max(),
                        np.abs(np.asarray(o["bbox_max"]) - gt.bounds[1]).max())
            assert error < 0.05, (o["name"], error)
            checked += 1
    assert checked >= 6
