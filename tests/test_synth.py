"""Generated scenes: ScanNet export layout and formats, ground truth consistent with the renders, noise model."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.cli import main
from o2recon_core.synth import describe_scene, generate_scene, settings_for
from o2recon_core.synth.groundtruth import bisect_to_size
from o2recon_core.synth.frames import ScenePlan
from o2recon_core.synth.layout import FIRST_CURVED_SEED, _fits, _materials, make_layout
from o2recon_core.synth.shapes import (VARIANTS, Box, Cylinder, Furniture, Primitive, RoundedBox, Variant,
                                       is_curved, pouf)
from o2recon_core.synth.texture import Material

MAT = Material((0.5, 0.5, 0.5), (0.2, 0.2, 0.2))


def _img(path: Path) -> np.ndarray:
    return np.array(Image.open(path))


def _meta(scene: Path) -> dict:
    return json.loads((scene / "scene_meta.json").read_text())


def _intrinsics(scene: Path, which: str, size: tuple[int, int]) -> Intrinsics:
    return Intrinsics.from_matrix(np.loadtxt(scene / "intrinsic" / f"intrinsic_{which}.txt")[:3, :3], *size)


def _cameras(scene: Path) -> tuple[Intrinsics, Intrinsics]:
    st = _meta(scene)["settings"]
    c, d = st["color_intrinsics"], st["depth_intrinsics"]
    return (_intrinsics(scene, "color", (c["width"], c["height"])),
            _intrinsics(scene, "depth", (d["width"], d["height"])))


def _frames(scene: Path) -> list[int]:
    return sorted(int(p.stem) for p in (scene / "color").glob("*.jpg"))


def _valid_frames(scene: Path) -> list[int]:
    return [f for f in _frames(scene) if camera.is_valid_pose(np.loadtxt(scene / "pose" / f"{f}.txt"))]


def test_export_layout_and_formats(small_scene: Path):
    cfg = settings_for(small=True)
    frames = _frames(small_scene)
    assert frames == list(range(cfg.n_frames))
    for f in frames[:3]:
        color = _img(small_scene / "color" / f"{f}.jpg")
        depth = _img(small_scene / "depth" / f"{f}.png")
        inst = _img(small_scene / "instance-filt" / f"{f}.png")
        label = _img(small_scene / "label-filt" / f"{f}.png")
        assert color.shape == (cfg.color.height, cfg.color.width, 3) and color.dtype == np.uint8
        assert depth.shape == (cfg.depth.height, cfg.depth.width) and depth.dtype == np.uint16
        assert inst.shape == label.shape == (cfg.color.height, cfg.color.width)
        assert inst.dtype == np.uint8 and label.dtype == np.uint16
        assert 300 < np.median(depth[depth > 0]) < 6000  # millimetres
    Kc, Kd = _cameras(small_scene)
    assert np.loadtxt(small_scene / "intrinsic" / "intrinsic_color.txt").shape == (4, 4)
    assert Kc.fx == pytest.approx(1170.19 / 4, rel=1e-6) and Kd.fx == pytest.approx(577.87 / 4, rel=1e-3)
    assert Kc.cx != pytest.approx(Kd.scaled(Kc.width, Kc.height).cx)  # two different cameras, as in ScanNet
    poses = [np.loadtxt(small_scene / "pose" / f"{f}.txt") for f in frames]
    invalid = [f for f, p in zip(frames, poses) if not camera.is_valid_pose(p)]
    assert invalid == _meta(small_scene)["settings"]["invalid_pose_frames"] and len(invalid) >= 1
    assert all(np.all(np.isneginf(poses[f])) for f in invalid)


@pytest.mark.parametrize("shape, dtype", [((5, 7), np.uint8), ((5, 7), np.uint16), ((5, 7), bool),
                                          ((5, 7, 3), np.uint8), ((5, 7, 4), np.uint8), ((1, 1), np.uint16)])
def test_written_pngs_decode_to_the_arrays(shape: tuple[int, ...], dtype: type, tmp_path: Path):
    """fileio writes PNGs itself (unfiltered): Pillow and OpenCV must read back the same pixels."""
    import cv2

    from o2recon_core.fileio import write_image

    arr = np.random.default_rng(0).integers(0, np.iinfo(np.uint16).max, shape).astype(dtype)
    write_image(tmp_path / "x.png", arr)
    expected = arr.astype(np.uint8) * 255 if dtype is bool else arr
    assert _img(tmp_path / "x.png").dtype == expected.dtype
    assert np.array_equal(_img(tmp_path / "x.png"), expected)
    read = cv2.imread(str(tmp_path / "x.png"), cv2.IMREAD_UNCHANGED)
    if read.ndim == 3:  # BGR(A) -> RGB(A)
        read = read[..., [2, 1, 0, 3][:shape[2]]]
    assert np.array_equal(read, expected)


def test_labels_tsv_names_every_label_and_objects_are_varied(small_scene: Path):
    with open(small_scene / "scannetv2-labels.combined.tsv", newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert {"id", "raw_category", "category", "nyu40id", "nyu40class"} <= set(rows[0])
    names = {int(r["id"]): r["raw_category"] for r in rows}
    seen_labels: set[int] = set()
    for f in _frames(small_scene)[::5]:
        seen_labels |= set(np.unique(_img(small_scene / "label-filt" / f"{f}.png")).tolist())
    assert seen_labels <= set(names) and {"wall", "floor"} <= {names[i] for i in seen_labels}
    objects = _meta(small_scene)["objects"]
    assert 5 <= len(objects) <= 8 and [o["id"] for o in objects] == list(range(1, len(objects) + 1))
    assert len({o["label"] for o in objects}) >= 4
    assert any(o["label"][0] in "aeiou" for o in objects)
    for o in objects:
        assert names[o["label_id"]] == o["label"]


def test_instance_masks_lie_inside_amodal_masks(small_scene: Path):
    gt = small_scene / "gt" / "amodal"
    for f in _frames(small_scene):
        inst = _img(small_scene / "instance-filt" / f"{f}.png")
        for obj_id in np.unique(inst[inst > 0]):
            amodal = _img(gt / str(obj_id) / f"{f}.png")
            assert amodal.dtype == np.uint8 and set(np.unique(amodal)) <= {0, 255}
            assert not np.any((inst == obj_id) & (amodal == 0)), (f, obj_id)
    for path in gt.glob("*/*.png"):  # written only where non-empty
        assert _img(path).any()


def _distance_to_mesh(mesh: trimesh.Trimesh, pts: np.ndarray, k: int = 12) -> np.ndarray:
    """Exact point-to-surface distance over the k triangles (of a 3 cm bisection) with the nearest centres."""
    from scipy.spatial import cKDTree

    tri = bisect_to_size(mesh.triangles, 0.03)
    _, idx = cKDTree(tri.mean(axis=1)).query(pts, k=k)
    cand = tri[idx.ravel()]
    closest = trimesh.triangles.closest_point(cand, np.repeat(pts, k, axis=0))
    return np.linalg.norm(closest - np.repeat(pts, k, axis=0), axis=1).reshape(-1, k).min(axis=1)


def _scene_labels_on_depth_grid(scene: Path, frame: int, name: str) -> np.ndarray:
    Kc, Kd = _cameras(scene)
    img = _img(scene / name / f"{frame}.png")
    return camera.resample_to_camera(img, Kc, Kd, nearest=True)


def _assert_clean_depth_on_complete_ground_truth(scene: Path) -> None:
    """Noise-free depth back-projected through each object's mask lies on its gt/complete (exact geometry)."""
    _, Kd = _cameras(scene)
    frames = _valid_frames(scene)[::4]
    rng = np.random.default_rng(0)
    for obj in _meta(scene)["objects"]:
        mesh = trimesh.load(scene / "gt" / "complete" / f"{obj['id']}.ply")
        assert mesh.is_watertight
        pts = []
        for f in frames:
            depth = _img(scene / "depth" / f"{f}.png").astype(np.float64) / 1000.0
            inst = _scene_labels_on_depth_grid(scene, f, "instance-filt")
            p, _ = camera.backproject_depth(depth, Kd, np.loadtxt(scene / "pose" / f"{f}.txt"), mask=inst == obj["id"])
            pts.append(p)
        pts = np.concatenate(pts)
        if len(pts) == 0:
            continue
        pts = pts[rng.choice(len(pts), min(len(pts), 300), replace=False)]
        dist = _distance_to_mesh(mesh, pts)
        assert np.median(dist) < 0.002 and np.quantile(dist, 0.9) < 0.01, (obj["label"], np.quantile(dist, [0.5, 0.9]))


def test_clean_depth_lies_on_complete_ground_truth(small_scene_clean: Path):
    _assert_clean_depth_on_complete_ground_truth(small_scene_clean)


def test_clean_depth_of_floor_and_walls_is_the_room(small_scene_clean: Path):
    _, Kd = _cameras(small_scene_clean)
    size = np.array(_meta(small_scene_clean)["room"]["size"])
    names = {int(r.split("\t")[0]): r.split("\t")[1]
             for r in (small_scene_clean / "scannetv2-labels.combined.tsv").read_text().splitlines()[1:]}
    floor_id = next(i for i, n in names.items() if n == "floor")
    wall_id = next(i for i, n in names.items() if n == "wall")
    f = _valid_frames(small_scene_clean)[0]
    depth = _img(small_scene_clean / "depth" / f"{f}.png").astype(np.float64) / 1000.0
    label = _scene_labels_on_depth_grid(small_scene_clean, f, "label-filt")
    pose = np.loadtxt(small_scene_clean / "pose" / f"{f}.txt")
    floor, _ = camera.backproject_depth(depth, Kd, pose, mask=label == floor_id)
    assert len(floor) > 100 and np.quantile(np.abs(floor[:, 2]), 0.95) < 0.003
    wall, _ = camera.backproject_depth(depth, Kd, pose, mask=label == wall_id)
    to_plane = np.min(np.abs(np.concatenate([wall[:, :2], wall[:, :2] - size[:2]], axis=1)), axis=1)
    assert len(wall) > 100 and np.quantile(to_plane, 0.95) < 0.005


def test_visible_ground_truth_is_seen_in_some_frame(small_scene_clean: Path):
    Kc, _ = _cameras(small_scene_clean)
    frames = _valid_frames(small_scene_clean)
    poses = {f: np.loadtxt(small_scene_clean / "pose" / f"{f}.txt") for f in frames}
    inst = {f: _img(small_scene_clean / "instance-filt" / f"{f}.png") for f in frames}
    rng = np.random.default_rng(1)
    for obj in _meta(small_scene_clean)["objects"]:
        vis_path = small_scene_clean / "gt" / "visible" / f"{obj['id']}.ply"
        assert vis_path.is_file() == (obj["seen_surface"] > 0)
        if not vis_path.is_file():
            continue
        vis = trimesh.load(vis_path)
        complete = trimesh.load(small_scene_clean / "gt" / "complete" / f"{obj['id']}.ply")
        assert 0 < vis.area < complete.area * 0.95  # some of the surface is never seen
        pts = vis.triangles_center[rng.choice(len(vis.faces), min(200, len(vis.faces)), replace=False)]
        hit = np.zeros(len(pts), bool)
        for f in frames:
            uv, z = camera.project(pts, Kc, poses[f])
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            ok = (z > 0) & (u >= 1) & (v >= 1) & (u < Kc.width - 1) & (v < Kc.height - 1)
            for du in (-1, 0, 1):
                for dv in (-1, 0, 1):
                    hit[ok] |= inst[f][v[ok] + dv, u[ok] + du] == obj["id"]
        assert hit.mean() > 0.95, (obj["label"], hit.mean())


def test_several_objects_are_substantially_occluded(small_scene: Path):
    frames = _valid_frames(small_scene)
    meta = _meta(small_scene)
    ratios = {}
    for obj in meta["objects"]:
        vis = amodal = 0
        for f in frames:
            path = small_scene / "gt" / "amodal" / str(obj["id"]) / f"{f}.png"
            if path.is_file():
                amodal += np.count_nonzero(_img(path))
                vis += np.count_nonzero(_img(small_scene / "instance-filt" / f"{f}.png") == obj["id"])
        ratios[obj["id"]] = 1 - vis / amodal if amodal else 0.0
        assert ratios[obj["id"]] == pytest.approx(obj["occlusion"], abs=1e-3)
    assert sum(r >= 0.2 for r in ratios.values()) >= 2, ratios


def test_noise_changes_depth_like_a_structured_light_sensor(small_scene: Path, small_scene_clean: Path):
    for name in ("pose", "instance-filt", "label-filt"):  # same geometry and camera path
        f = _frames(small_scene)[5]
        suffix = "txt" if name == "pose" else "png"
        assert (small_scene / name / f"{f}.{suffix}").read_bytes() == (small_scene_clean / name / f"{f}.{suffix}").read_bytes()
    near, far, holes_noisy, holes_clean = [], [], 0, 0
    for f in _frames(small_scene):
        noisy = _img(small_scene / "depth" / f"{f}.png").astype(np.float64) / 1000
        clean = _img(small_scene_clean / "depth" / f"{f}.png").astype(np.float64) / 1000
        holes_noisy += np.count_nonzero(noisy == 0)
        holes_clean += np.count_nonzero(clean == 0)
        both = (noisy > 0) & (clean > 0)
        err = np.abs(noisy - clean)[both]
        z = clean[both]
        near.append(err[(z > 1.0) & (z < 2.0)])
        far.append(err[(z > 3.0) & (z < 4.5)])
        assert not np.array_equal(_img(small_scene / "color" / f"{f}.jpg"), _img(small_scene_clean / "color" / f"{f}.jpg"))
    assert holes_clean == 0 and holes_noisy > 0
    near_err, far_err = np.median(np.concatenate(near)), np.median(np.concatenate(far))
    assert 0 < near_err < 0.02 and far_err > 2 * near_err  # error grows ~ z^2


def test_same_seed_same_files_whatever_the_frame_workers(small_scene: Path, tmp_path: Path):
    # the fixture rendered its frames in one process; two workers must write the same bytes
    again = generate_scene(tmp_path / "again", seed=0, small=True, noise=True, workers=2)
    files = sorted(p.relative_to(small_scene) for p in small_scene.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for rel in files:
        assert (small_scene / rel).read_bytes() == (again / rel).read_bytes(), rel


def test_layouts_are_collision_free_and_vary_with_the_seed():
    for curved in (False, True):
        layouts = [make_layout(np.random.default_rng(s), curved=curved) for s in range(6)]
        for lay in layouts:
            assert _fits(lay.objects, lay.room) and 6 <= len(lay.objects) <= 8
        assert len({tuple(o.category for o in lay.objects) for lay in layouts}) > 1 or curved
        assert len({round(lay.room.width, 6) for lay in layouts}) == len(layouts)


def test_layouts_use_every_variant_and_record_it():
    used: dict[str, set[str]] = {}
    for seed in range(30):
        for curved in (False, True):
            objects = make_layout(np.random.default_rng(seed), curved=curved).objects
            assert (objects[3].category, objects[3].variant) == ("chair", "panel")  # behind the table: a solid back
            for obj in objects:
                used.setdefault(obj.category, set()).add(obj.variant)
                assert is_curved(obj.category, obj.variant) == (curved and obj.category in ("sofa", "ottoman", "lamp"))
            assert not curved or {"sofa", "ottoman", "lamp"} <= {o.category for o in objects}
    assert used == {c: {v.name for v in vs} for c, vs in VARIANTS.items()}


#: Seeds 0 and 5 as generated before the curved furniture existed (category, variant, position).
_PUBLISHED_LAYOUTS = {
    0: [("cabinet", "drawers", (3.9076, 4.0982)), ("sofa", "upholstered", (3.8858, 3.3344)),
        ("table", "thin legs", (2.4644, 1.8607)), ("chair", "panel", (2.3592, 2.5448)),
        ("armchair", "upholstered", (0.7039, 3.5957)), ("ottoman", "round", (1.1054, 2.849)),
        ("lamp", "floor", (2.6592, 3.945)), ("cabinet", "doors", (0.2679, 2.0681))],
    5: [("bookshelf", "books", (1.1557, 4.554)), ("sofa", "upholstered", (1.124, 3.8592)),
        ("table", "thin legs", (2.3559, 2.0176)), ("chair", "panel", (2.2168, 2.7284)),
        ("armchair", "upholstered", (4.124, 3.9538)), ("ottoman", "round", (3.6516, 3.1824)),
        ("cabinet", "drawers", (4.6024, 2.2264))],
}


def test_seeds_before_the_curved_rooms_keep_their_published_furniture():
    for seed, published in _PUBLISHED_LAYOUTS.items():
        objects = ScenePlan.from_seed(seed, small=True, noise=True).layout.objects
        assert [(o.category, o.variant) for o in objects] == [(c, v) for c, v, _ in published]
        assert np.allclose([o.position for o in objects], [p for _, _, p in published], atol=1e-4)
    assert not any(is_curved(o.category, o.variant)
                   for o in ScenePlan.from_seed(FIRST_CURVED_SEED - 1, small=True, noise=True).layout.objects)
    assert any(is_curved(o.category, o.variant)
               for o in ScenePlan.from_seed(FIRST_CURVED_SEED, small=True, noise=True).layout.objects)


def test_scene_meta_names_each_objects_variant(small_scene: Path):
    for obj in _meta(small_scene)["objects"]:
        assert obj["variant"] in {v.name for v in VARIANTS[obj["category"]]}, obj


def _built(category: str, variant: Variant, seed: int) -> Furniture:
    rng = np.random.default_rng(seed)
    return Furniture(category, variant.name, variant.build(rng, _materials(rng)), np.zeros(2), 0.0)


def _each_variant(*names: str) -> pytest.MarkDecorator:
    """Parametrize over (category, variant): every variant, or those with these names."""
    pairs = [(c, v) for c, vs in VARIANTS.items() for v in vs if not names or v.name in names]
    return pytest.mark.parametrize("category, variant", pairs, ids=[f"{c}-{v.name}" for c, v in pairs])


@_each_variant()
def test_every_variant_is_one_watertight_solid_of_few_faces(category: str, variant: Variant, tmp_path: Path):
    for seed in range(3):
        mesh = _built(category, variant, seed).mesh()
        mesh.export(tmp_path / "m.ply")
        back = trimesh.load(tmp_path / "m.ply")  # as gt/complete is read: vertices merged
        assert back.is_watertight and back.is_volume and len(back.split(only_watertight=False)) == 1
        assert len(back.faces) < (30_000 if variant.curved else 1500), len(back.faces)


def _runs(hit: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Lengths (metres) of the runs of hits and of the misses strictly between them, along a scan."""
    runs = np.split(hit, np.flatnonzero(np.diff(hit.astype(int))) + 1)
    lengths = np.array([len(r) * step for r in runs])
    kinds = np.array([bool(r[0]) for r in runs])
    idx, first, last = np.arange(len(runs)), np.argmax(kinds), len(runs) - 1 - np.argmax(kinds[::-1])
    return lengths[kinds], lengths[~kinds & (idx > first) & (idx < last)]


def _depth_along_y(parts: list[Primitive], points: np.ndarray) -> np.ndarray:
    """How far rays along +y from `points` (N, 3), all at one y, travel before they hit a part (inf: through).

    One origin 10 km in front casts them all: its rays to points within a metre of each other
    are parallel to 1e-4 rad, well under the millimetre these tests resolve.
    """
    far = points.mean(axis=0) - np.array([0.0, 1e4, 0.0])
    dirs = points - far
    dist = np.linalg.norm(dirs, axis=1)
    t = np.min([p.intersect(far, dirs / dist[:, None]) for p in parts], axis=0)
    return t - dist


def _scan_x(obj: Furniture, z: float, step: float = 0.001) -> np.ndarray:
    """Hit mask of a horizontal row of rays along +y at height z, across the object's width."""
    (x0, y0, _), (x1, _, _) = obj.bounds()
    xs = np.arange(x0 - 0.01, x1 + 0.01, step)
    row = np.stack([xs, np.full_like(xs, y0 - 0.1), np.full_like(xs, z)], axis=1)
    return np.isfinite(_depth_along_y(obj.local_parts, row))


@_each_variant("slatted", "spindle")
def test_bar_backed_chairs_have_thin_legs_and_3_to_5_bars_with_gaps(category: str, variant: Variant):
    for seed in range(6):
        chair = _built(category, variant, seed)
        legs, _ = _runs(_scan_x(chair, 0.05), 0.001)  # the front legs hide the back ones
        assert len(legs) == 2 and np.all((legs >= 0.024) & (legs <= 0.041)), legs
        top = chair.bounds()[1, 2]
        bars, gaps = _runs(_scan_x(chair, top - 0.15), 0.001)  # through the back, under the top rail
        assert 5 <= len(bars) <= 7, bars  # two posts and 3-5 slats or spindles
        assert np.all((bars[1:-1] >= 0.019) & (bars[1:-1] <= 0.031)), bars
        assert np.all((gaps >= 0.029) & (gaps <= 0.061)), gaps


@_each_variant("thin legs")
def test_thin_leg_tables_have_legs_of_2_5_to_4_cm(category: str, variant: Variant):
    for seed in range(6):
        legs, _ = _runs(_scan_x(_built(category, variant, seed), 0.3), 0.001)
        assert len(legs) == 2 and np.all((legs >= 0.024) & (legs <= 0.041)), legs


@_each_variant("books", "open")
def test_bookshelves_have_open_compartments_25_to_35_cm_deep(category: str, variant: Variant):
    for seed in range(6):
        shelf = _built(category, variant, seed)
        (x0, y0, _), (x1, _, z1) = shelf.bounds()
        grid = np.stack(np.meshgrid(np.arange(x0 + 0.05, x1 - 0.05, 0.02), [y0 - 0.1], np.arange(0.1, z1 - 0.05, 0.02)),
                        -1).reshape(-1, 3)
        depth = _depth_along_y(shelf.local_parts, grid) - 0.1  # behind the front of the side panels
        assert np.all(np.isfinite(depth))  # a back panel closes every compartment
        assert 0.25 - 0.001 <= depth.max() <= 0.35 + 0.001
        assert np.mean(depth > 0.2) > (0.4 if variant.name == "open" else 0.25)  # not a solid box


@_each_variant("drawers")
def test_drawer_fronts_are_proud_with_gaps_and_handles(category: str, variant: Variant):
    for seed in range(6):
        chest = _built(category, variant, seed)
        (x0, y0, _), (_, _, z1) = chest.bounds()
        zs = np.arange(0.1, z1 - 0.005, 0.0005)
        column = np.stack([np.full_like(zs, x0 + 0.04), np.full_like(zs, y0 - 0.1), zs], 1)  # left of the handles
        depth = _depth_along_y(chest.local_parts, column) - 0.1
        front = depth.min()  # the handles stand out most: this is how far the fronts lie behind them
        assert 0.0099 < front < 0.0201
        recess = depth - front  # 0 on a front, the body behind it elsewhere
        _, gaps = _runs(recess < 0.005, 0.0005)
        assert 2 <= len(gaps) <= 4 and np.all((gaps >= 0.0095) & (gaps <= 0.0205)), gaps
        body = recess[recess > 0.005]
        assert np.all((body > 0.0099) & (body < 0.0181)), body  # fronts 1-1.8 cm proud of the body


_POUF = replace(pouf(np.random.default_rng(3), {"cushion": MAT})[0], center=np.array([0.1, -0.2, 0.0]))


@pytest.mark.parametrize("prim, inscribed", [
    (Box(np.array([0.3, 0.2, 0.5]), np.array([0.4, 0.2, 0.3]), 0.7, MAT), 0.2),
    (Cylinder(np.array([-0.2, 0.1, 0.0]), 0.25, 0.1, 0.9, MAT), 0.25),
    (RoundedBox(np.array([0.3, 0.2, 0.5]), np.array([0.4, 0.2, 0.3]), 0.7, MAT, 0.12), 0.2),
    (RoundedBox(np.array([0.3, 0.2, 0.5]), np.array([0.12, 0.45, 0.3]), -0.3, MAT, 0.115), 0.12),  # a rolled arm
    (_POUF, min(_POUF.radius, 0.5 * float(_POUF.profile[:, 1].max()))),  # a superellipse holds its ellipse
], ids=["box", "cylinder", "rounded box", "rolled arm", "pouf"])
def test_ray_hits_lie_on_the_primitive_mesh(prim, inscribed):
    rng = np.random.default_rng(2)
    origin = np.array([2.0, -2.5, 1.4])
    centre = prim.corners().mean(axis=0)
    targets = centre + rng.uniform(-0.4, 0.4, (500, 3))
    dirs = targets - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = prim.intersect(origin, dirs)
    hit = np.isfinite(t)
    assert 50 < hit.sum() < 500
    pts = origin + t[hit, None] * dirs[hit]
    assert _distance_to_mesh(prim.mesh(), pts).max() < 1e-3
    n = prim.normals(pts)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all(np.sum(n * dirs[hit], axis=1) < 0)  # outward normals face the camera at the first hit
    to_centre = centre - origin
    miss_dist = np.linalg.norm(np.cross(dirs[~hit], to_centre), axis=1)
    assert np.all(miss_dist > inscribed)  # a ray through the inscribed sphere cannot miss


def _rounded_box_sdf(box: RoundedBox, points: np.ndarray) -> np.ndarray:
    q = np.abs((points - box.center) @ _rot(box.yaw)) - box.inner
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0) - box.radius


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_rounded_box_hits_are_where_its_distance_field_says():
    """Against sphere tracing of the exact distance field, on a thin bolster: rays that enter the
    bounding box over one half of the rounding and hit the other must not be lost."""
    box = RoundedBox(np.array([0.2, 0.1, 0.4]), np.array([0.12, 0.47, 0.29]), 0.3, MAT, 0.1146)
    rng = np.random.default_rng(0)
    origin = np.array([-1.2, -2.0, 1.4])
    dirs = box.center + rng.uniform(-1.2, 1.2, (20000, 3)) * box.half - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = box.intersect(origin, dirs)
    traced = np.zeros(len(dirs))
    for _ in range(600):  # a missing ray marches off to 10 m
        traced = np.minimum(traced + _rounded_box_sdf(box, origin + traced[:, None] * dirs), 10.0)
    traced[~(np.abs(_rounded_box_sdf(box, origin + traced[:, None] * dirs)) < 1e-6)] = np.inf
    assert np.array_equal(np.isfinite(t), np.isfinite(traced)) and np.isfinite(t).sum() > 10000
    hit = np.isfinite(t)
    assert np.abs(t[hit] - traced[hit]).max() < 1e-4


def _ray_mesh_depth(mesh: trimesh.Trimesh, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each ray to the mesh's first triangle, and that triangle (Moller-Trumbore;
    trimesh's own ray intersector needs rtree, which the project does not install)."""
    tri = mesh.triangles
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    best, which = np.full(len(dirs), np.inf), np.full(len(dirs), -1)
    s = origin - v0
    q = np.cross(s, e1)
    t_num = np.einsum("tc,tc->t", e2, q)
    for c in range(0, len(tri), 1024):
        sl = slice(c, c + 1024)
        p = np.cross(dirs[:, None, :], e2[None, sl])
        det = np.einsum("rtc,tc->rt", p, e1[sl])
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.einsum("rtc,tc->rt", p, s[sl]) / det
            v = (dirs @ q[sl].T) / det
            t = t_num[None, sl] / det
        ok = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(ok, t, np.inf)
        k = t.argmin(axis=1)
        closer = t[np.arange(len(dirs)), k] < best
        best = np.where(closer, t[np.arange(len(dirs)), k], best)
        which = np.where(closer, c + k, which)
    return best, which


@_each_variant("cushioned", "pouf", "turned")
def test_curved_variants_hit_where_their_ground_truth_mesh_is(category: str, variant: Variant):
    """Rays cast at the object: the analytic first hit agrees with the union mesh's within a
    millimetre (where the ray meets the surface at more than 17 degrees: the facets' chords tilt the
    grazing hits), and the normals are unit, outward and the mesh's."""
    for seed in range(2):
        obj = _built(category, variant, seed)
        obj.yaw = 0.4
        mesh = obj.mesh()
        lo, hi = obj.bounds()
        origin = np.array([lo[0] - 1.2, lo[1] - 1.8, 1.5])
        dirs = lo + np.random.default_rng(seed).random((400, 3)) * (hi - lo) - origin
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        per_part = np.array([p.intersect(origin, dirs) for p in obj.parts])
        t, part = per_part.min(axis=0), per_part.argmin(axis=0)
        t_mesh, face = _ray_mesh_depth(mesh, origin, dirs)
        assert np.array_equal(np.isfinite(t), np.isfinite(t_mesh)) or \
            np.mean(np.isfinite(t) != np.isfinite(t_mesh)) < 0.01  # rays that graze an outline
        hit = np.flatnonzero(np.isfinite(t) & np.isfinite(t_mesh))
        assert len(hit) > 100
        pts = origin + t[hit, None] * dirs[hit]
        n = np.zeros_like(pts)
        for i, p in enumerate(obj.parts):
            mine = part[hit] == i
            if mine.any():
                n[mine] = p.normals(pts[mine])
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        cos = -np.sum(n * dirs[hit], axis=1)
        assert np.all(cos > 0)  # outward: they face the camera at the first hit
        steep = cos > 0.3
        assert steep.mean() > 0.6 and np.abs(t[hit] - t_mesh[hit])[steep].max() < 1e-3
        assert np.quantile(np.sum(n * mesh.face_normals[face[hit]], axis=1), 0.02) > 0.97


@pytest.fixture(scope="module")
def curved_scene_clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small curved room (the first seed after the held-out ones), noise off."""
    return generate_scene(tmp_path_factory.mktemp("synth") / "curved_clean", seed=24, small=True, noise=False)


def test_a_curved_room_renders_its_round_objects_and_lists_them(curved_scene_clean: Path, capsys):
    meta = _meta(curved_scene_clean)
    curved = {o["id"]: o for o in meta["objects"] if is_curved(o["category"], o["variant"])}
    assert {o["variant"] for o in curved.values()} == {"cushioned", "pouf", "turned"}
    frames = _valid_frames(curved_scene_clean)
    for oid, obj in curved.items():
        seen = [f for f in frames if np.any(_img(curved_scene_clean / "instance-filt" / f"{f}.png") == oid)]
        assert len(seen) >= 5 and obj["frames_visible"] == len(seen), obj
        assert obj["seen_surface"] > 0.1 and (curved_scene_clean / "gt" / "visible" / f"{oid}.ply").is_file()
    assert main(["--progress", "quiet", "objects", str(curved_scene_clean), "--json"]) == 0
    listed = {o["id"]: o["label"] for o in json.loads(capsys.readouterr().out)["objects"]}
    assert all(listed[oid] == obj["label"] for oid, obj in curved.items())
    _assert_clean_depth_on_complete_ground_truth(curved_scene_clean)


def test_bisection_keeps_the_surface_and_bounds_edges():
    mesh = trimesh.creation.box(extents=[1.0, 0.3, 0.05])
    tri = bisect_to_size(mesh.triangles, 0.1)
    edges = np.linalg.norm(np.roll(tri, -1, axis=1) - tri, axis=2)
    assert edges.max() <= 0.1 + 1e-12
    fine = trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3))
    assert fine.area == pytest.approx(mesh.area, rel=1e-9)


def test_summary_names_every_object(small_scene: Path):
    text = describe_scene(small_scene, seconds=1.0)
    for obj in _meta(small_scene)["objects"]:
        assert f"{obj['id']} {obj['label']} (hidden {100 * obj['occlusion']:.0f}%" in text
    assert f"{settings_for(small=True).n_frames} frames" in text


def test_cli_refuses_a_folder_that_is_not_a_generated_scene(tmp_path: Path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["--progress", "quiet", "synth", str(tmp_path), "--small"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
