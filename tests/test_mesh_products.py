"""The observed/completed vertex attribute, floaters, decimation and the textured GLB (docs/meshes.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from o2recon_blender.io.ply import read_ply
from o2recon_core.camera import Intrinsics
from o2recon_core.errors import ConfigError
from o2recon_core.evaluate import color_difference, observed_agreement, sample_mesh, score
from o2recon_core.mesh import rasterize_first_hits, color_vertices, observed_vertices, remove_floaters
from o2recon_core.mesh_attributes import (CONFIDENCE, OBSERVED, label_observation, load_mesh, mark_observed,
                                          observation_shares)
from o2recon_core.mesh_products import decimate, export_mesh_products, textured_mesh

K = Intrinsics(fx=100.0, fy=100.0, cx=63.5, cy=47.5, width=128, height=96)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes: x right, y down, z forward) at `eye` looking at `target`."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def _front_depth(mesh: trimesh.Trimesh, pose: np.ndarray) -> np.ndarray:
    """The exact depth image of `mesh` from `pose` (the z-buffer at every pixel centre), 0 where nothing."""
    zbuf, _ = rasterize_first_hits(np.asarray(mesh.vertices), np.asarray(mesh.faces), K, pose, stride=1)
    return np.where(np.isfinite(zbuf), zbuf, 0.0)


def _sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    """A ball of 10 cm radius coloured by a smooth function of position."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    return color_vertices(mesh, np.clip(0.5 + 4.0 * np.asarray(mesh.vertices), 0, 1))


def test_a_camera_sees_the_front_not_the_back_nor_a_surface_its_depth_contradicts():
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6)).subdivide().subdivide()
    pose = _look_at(np.array([0.0, -2.0, 0.0]), np.zeros(3))
    depth = _front_depth(box, pose)
    mask = depth > 0
    v = np.asarray(box.vertices)
    front, back = v[:, 1] < -0.299, v[:, 1] > 0.299
    seen = observed_vertices(box, [(pose, mask, depth)], K, band_m=0.02)
    assert seen[front].mean() > 0.9 and not seen[back].any()
    # the sensor's depth 10 cm behind the mesh: the mesh is not what it saw (a bulge)
    assert not observed_vertices(box, [(pose, mask, depth + 0.10)], K, band_m=0.02)[front].any()
    # no depth at all (a grazing or shadowed surface) but in the object's mask: the camera saw it
    nodepth = observed_vertices(box, [(pose, mask, np.zeros_like(depth))], K, band_m=0.02)
    assert nodepth[front].mean() > 0.9 and not nodepth[back].any()
    # outside the object's mask: another object's pixels
    assert not observed_vertices(box, [(pose, np.zeros_like(mask), depth)], K, band_m=0.02).any()


def test_confidence_is_one_where_observed_and_falls_with_distance_from_it():
    mesh = trimesh.creation.box(extents=(2.0, 0.1, 0.1)).subdivide().subdivide().subdivide()
    x = np.asarray(mesh.vertices)[:, 0]
    labelled = label_observation(mesh, x < -0.9)
    conf = labelled.vertex_attributes[CONFIDENCE]
    assert labelled.vertex_attributes[OBSERVED].dtype == np.uint8
    assert np.all(conf[x < -0.9] == 1.0) and np.all(conf[x >= -0.9] < 1.0)
    near, far = (x > -0.85) & (x < -0.7), x > 0.9
    assert conf[near].min() > conf[far].max() and conf[far].max() < 0.01
    shares = observation_shares(labelled)
    assert 0.0 < shares["observed_share"] < 0.2 and shares["observed_share"] + shares["completed_share"] == 1.0
    assert observation_shares(mark_observed(mesh))["observed_share"] == pytest.approx(1.0)


def test_the_attribute_reaches_the_ply_and_both_readers(tmp_path: Path):
    mesh = _sphere(2)
    labelled = label_observation(mesh, np.asarray(mesh.vertices)[:, 2] > 0)
    products = export_mesh_products(labelled, tmp_path / "m.ply")
    got = read_ply(products.ply)  # the add-on's reader, torch- and trimesh-free
    back = load_mesh(products.ply)
    np.testing.assert_array_equal(got.vertex_properties[OBSERVED], labelled.vertex_attributes[OBSERVED])
    np.testing.assert_allclose(got.vertex_properties[CONFIDENCE], labelled.vertex_attributes[CONFIDENCE])
    assert got.vertex_properties[OBSERVED].dtype == np.uint8 and set(got.vertex_properties) == {OBSERVED, CONFIDENCE}
    np.testing.assert_allclose(got.colors[:, :3] * 255, labelled.visual.vertex_colors[:, :3], atol=1e-3)
    np.testing.assert_array_equal(back.vertex_attributes[OBSERVED], labelled.vertex_attributes[OBSERVED])
    assert products.glb is None and products.observed_share == pytest.approx(0.5, abs=0.05)
    with pytest.raises(ConfigError, match="m.obj"):
        export_mesh_products(labelled, tmp_path / "m.obj")
    fused = read_ply(export_mesh_products(mesh, tmp_path / "tsdf.ply").ply)  # no attributes: all sensor data
    assert np.all(fused.vertex_properties[OBSERVED] == 1) and np.all(fused.vertex_properties[CONFIDENCE] == 1)


def test_floaters_go_a_chair_leg_stays():
    big = trimesh.creation.box(extents=(1.0, 1.0, 0.5))
    leg = trimesh.creation.box(extents=(0.03, 0.03, 0.4))
    leg.apply_translation([2.0, 0.0, 0.0])
    crumb = trimesh.creation.box(extents=(0.01, 0.01, 0.01))
    crumb.apply_translation([0.0, 2.0, 0.0])
    kept = remove_floaters(trimesh.util.concatenate([big, leg, crumb]))
    parts = sorted(kept.split(only_watertight=False), key=lambda p: p.area)
    assert len(parts) == 2 and parts[0].area == pytest.approx(leg.area) and parts[1].area == pytest.approx(big.area)
    # a room-sized largest part does not make the leg a floater either
    floor = trimesh.creation.box(extents=(6.0, 6.0, 0.1))
    assert len(remove_floaters(trimesh.util.concatenate([floor, leg])).split(only_watertight=False)) == 2


def test_decimation_keeps_the_shape_the_colours_and_the_attribute():
    mesh = _sphere(5)  # 20480 faces
    z = np.asarray(mesh.vertices)[:, 2]
    mesh = label_observation(mesh, z > 0)
    simple = decimate(mesh, 2000)
    assert 1900 <= len(simple.faces) <= 2000
    rng = np.random.default_rng(0)
    gt = sample_mesh(trimesh.creation.icosphere(subdivisions=6, radius=0.1), 30_000, rng)
    dense_f, simple_f = (score(sample_mesh(m, 30_000, rng), gt, threshold_cm=0.5)["fscore"] for m in (mesh, simple))
    assert simple_f > dense_f - 0.01 and dense_f > 0.9  # at 5 mm: the test could fail at 5 cm
    assert color_difference(mesh, simple) < 0.02
    sz = np.asarray(simple.vertices)[:, 2]
    flags = simple.vertex_attributes[OBSERVED]
    assert np.all(flags[sz > 0.01] == 1) and np.all(flags[sz < -0.01] == 0)
    assert decimate(mesh, 10**6) is mesh
    with pytest.raises(ConfigError):
        decimate(mesh, 2)


@pytest.mark.parametrize("chunk_faces", [20_000, 300])  # the whole mesh charted at once, or in compact pieces
def test_the_glb_texture_shows_the_vertex_colours(tmp_path: Path, monkeypatch, chunk_faces: int):
    from o2recon_core import texture_bake

    monkeypatch.setattr(texture_bake, "CHUNK_FACES", chunk_faces)
    mesh = label_observation(_sphere(3), np.asarray(_sphere(3).vertices)[:, 0] > 0)
    baked = textured_mesh(mesh)
    assert len(baked.faces) == len(mesh.faces) and color_difference(mesh, baked) < 0.02
    np.testing.assert_allclose(np.sort(baked.area_faces), np.sort(mesh.area_faces))  # every face, once
    assert set(baked.vertex_attributes) >= {OBSERVED, CONFIDENCE}
    products = export_mesh_products(mesh, tmp_path / "m.ply", glb=True)
    assert products.glb == tmp_path / "m.glb" and products.glb.stat().st_size > 0


@pytest.mark.blender
def test_the_glb_imports_in_blender_with_a_texture_of_the_vertex_colours(tmp_path: Path):
    bpy = pytest.importorskip("bpy")
    mesh = label_observation(_sphere(3), np.asarray(_sphere(3).vertices)[:, 0] > 0)
    products = export_mesh_products(mesh, tmp_path / "m.ply", glb=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(products.glb))
    (obj,) = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    me = obj.data
    (image,) = [n.image for n in me.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"]
    w, h = image.size
    pixels = np.array(image.pixels[:], dtype=np.float64).reshape(h, w, image.channels)[..., :3]  # rows bottom-up
    uv = np.zeros(2 * len(me.loops))
    me.uv_layers.active.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    corner = np.zeros(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", corner)
    co = np.zeros(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    world = (np.asarray(obj.matrix_world) @ np.c_[co.reshape(-1, 3), np.ones(len(me.vertices))].T).T[:, :3]
    world = world[:, [0, 2, 1]] * [1, 1, -1]  # Blender's Z up back to glTF's Y up, the PLY's frame
    sampled = pixels[np.clip((uv[:, 1] * h).astype(int), 0, h - 1), np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]
    ply = read_ply(products.ply)
    d, nearest = cKDTree(ply.vertices).query(world[corner])
    assert d.max() < 1e-4
    assert np.mean(np.abs(sampled - ply.colors[nearest, :3])) < 0.05
    assert {"_observed", "_confidence"} <= {a.name for a in me.attributes}


def test_on_a_scan_the_flags_of_a_perfect_completion_match_the_seen_hidden_split(small_scene):
    """The generator's half-hidden chair, its complete ground truth as the completed mesh: the
    flags the extraction's rule gives (every frame showing the chair, its masks and noisy sensor
    depth with flying pixels, shadows and grazing drop-outs) agree with gt/visible on >= 90% of
    the vertices."""
    from o2recon_core.evaluate import load_samples
    from o2recon_core.objects import ObjectSelection, object_sightings
    from o2recon_core.scan import open_scene
    from o2recon_core.config import make_config
    from o2recon_core.train.extract import observed_band_m

    chair = 4
    scene = open_scene(small_scene)
    gt = trimesh.load(small_scene / "gt" / "complete" / f"{chair}.ply", process=False)
    mesh = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(gt.vertices, gt.faces, max_edge=0.015), process=False)
    flags = observed_vertices(mesh, object_sightings(scene, chair, ObjectSelection()), scene.depth_intrinsics,
                              observed_band_m(make_config("fast")))
    agree = observed_agreement(mesh.vertices, flags, load_samples(small_scene / "gt" / "visible" / f"{chair}.ply"))
    assert agree["agreement"] >= 0.9 and 0.2 < agree["seen_share"] < 0.8, agree
