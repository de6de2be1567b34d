"""mesh.py: marching cubes geometry, transforms, cleaning, unseen-face removal, export round trips."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from o2recon_core import mesh as meshlib
from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.errors import O2ReconError
from o2recon_core.mesh import (Grid, color_vertices, export_mesh, grid_points, keep_largest_components, make_grid,
                               marching_cubes_volume, remove_unseen_faces, sample_near_surface, sample_volume,
                               sdf_to_mesh)


def sphere_sdf(radius: float, center=(0.0, 0.0, 0.0)):
    c = np.asarray(center)
    return lambda p: np.linalg.norm(p - c, axis=1) - radius


def test_grid_has_cubic_voxels_and_covers_the_box():
    grid = make_grid([0, 0, 0], [1.0, 0.5, 0.25], 11)
    assert grid.voxel_size == pytest.approx(0.1)
    assert grid.shape == (11, 6, 4)
    pts = grid_points([0, 0, 0], [1.0, 0.5, 0.25], 11)
    assert pts.shape == (11 * 6 * 4, 3)
    np.testing.assert_allclose(pts.min(0), [0, 0, 0])
    assert np.all(pts.max(0) >= [1.0, 0.5, 0.25 - 1e-12])
    np.testing.assert_allclose(grid.points(5, 7), pts[5:7])


def test_sphere_sdf_mesh_lies_on_the_sphere_and_faces_outwards():
    r, c = 0.3, np.array([0.1, -0.2, 0.05])
    calls = []

    def fn(p):
        calls.append(len(p))
        return sphere_sdf(r, c)(p)

    mesh = sdf_to_mesh(fn, c - 0.5, c + 0.5, 41, chunk=10_000)
    voxel = 1.0 / 40
    radii = np.linalg.norm(mesh.vertices - c, axis=1)
    assert np.abs(radii - r).max() < voxel / 2
    assert max(calls) <= 10_000 and sum(calls) == 41 ** 3
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * r ** 3, rel=0.05)  # positive: outward normals


def test_sampling_near_the_surface_gives_the_dense_mesh_at_a_fraction_of_the_calls(monkeypatch):
    """Two balls and a thin slab (3 voxels thick, off the coarse samples): every crossing cell is
    evaluated exactly, so marching cubes gives the dense grid's mesh, vertex for vertex."""
    def fn(p):
        balls = np.minimum(np.linalg.norm(p - [0.25, 0.0, 0.0], axis=1) - 0.2,
                           np.linalg.norm(p - [-0.3, 0.1, 0.0], axis=1) - 0.12)
        slab = np.maximum(np.abs(p[:, 2] + 0.37) - 0.015, np.abs(p[:, :2]).max(axis=1) - 0.3)
        return np.minimum(balls, slab)

    grid = make_grid((-0.5,) * 3, (0.5,) * 3, 101)  # voxel 1 cm; 101 is not a multiple of the step
    calls = []

    def counted(p):
        calls.append(len(p))
        return fn(p)

    near, share = sample_near_surface(counted, grid, step=4, chunk=50_000)
    dense = sample_volume(fn, grid)
    monkeypatch.setattr(meshlib, "SLAB_SAMPLES", 7 * 101 * 101)  # interpolated in slabs of 7 x-rows, not one
    np.testing.assert_array_equal(sample_near_surface(fn, grid, step=4, chunk=50_000)[0], near)
    assert sum(calls) < 0.5 * grid.size and share < 0.5 and max(calls) <= 50_000
    assert (np.sign(near) == np.sign(dense)).all()
    band = np.abs(dense) < 1.5 * 4 * grid.voxel_size * np.sqrt(3.0) * 0.9
    np.testing.assert_array_equal(near[band], dense[band])  # exact wherever it matters
    a = marching_cubes_volume(near, grid.origin, grid.voxel_size)
    b = marching_cubes_volume(dense, grid.origin, grid.voxel_size)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices, b.vertices)


def test_no_zero_crossing_is_a_clear_error():
    with pytest.raises(O2ReconError, match="no crossing"):
        sdf_to_mesh(sphere_sdf(0.1, (5, 5, 5)), [-1, -1, -1], [1, 1, 1], 9)


def test_mask_drops_faces_touching_unobserved_samples():
    grid = make_grid([-1, -1, -1], [1, 1, 1], 41)
    vol = sphere_sdf(0.5)(grid.points()).reshape(grid.shape)
    mask = np.ones(grid.shape, dtype=bool)
    mask[:, :, :20] = False  # the lower half was never observed: keep only the upper cap
    mesh = marching_cubes_volume(vol, grid.origin, grid.voxel_size, mask=mask)
    assert mesh.vertices[:, 2].min() >= -1e-9
    assert not mesh.is_watertight


def test_keep_largest_components_drops_fragments_and_keeps_colours():
    big = trimesh.creation.icosphere(subdivisions=3)
    small = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    small.apply_translation([3, 0, 0])
    both = trimesh.util.concatenate([big, small])
    colours = np.zeros((len(both.vertices), 3))
    colours[: len(big.vertices), 0] = 1.0
    both = color_vertices(both, colours)
    kept = keep_largest_components(both, min_fraction=0.5)
    assert len(kept.faces) == len(big.faces)
    assert np.all(kept.visual.vertex_colors[:, 0] == 255)
    assert len(keep_largest_components(both, min_fraction=0.01).faces) == len(both.faces)


K = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def test_cube_seen_from_one_side_loses_its_far_faces():
    cube = trimesh.creation.box(extents=(1, 1, 1)).subdivide().subdivide()
    pose = look_at(np.array([0.0, -4.0, 0.0]), np.zeros(3))
    kept = remove_unseen_faces(cube, pose[None], K, stride=1)
    normals = kept.face_normals
    assert len(kept.faces) > 0
    assert np.all(normals[:, 1] < -0.99)  # only the face towards the camera (-y) survives
    assert len(kept.faces) == np.sum(cube.face_normals[:, 1] < -0.99)
    # two cameras on opposite sides see two faces; the sides are grazing and are not hit
    back = look_at(np.array([0.0, 4.0, 0.0]), np.zeros(3))
    kept2 = remove_unseen_faces(cube, np.stack([pose, back]), K, stride=2)
    assert len(kept2.faces) == 2 * len(kept.faces)


def test_small_faces_between_rays_are_kept_and_occluded_ones_go():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)  # faces well under the ray spacing
    pose = look_at(np.array([0.0, -3.0, 0.0]), np.zeros(3))
    kept = remove_unseen_faces(sphere, pose[None], K, stride=2)
    centres = kept.triangles_center
    assert np.all(centres[:, 1] < 0.05)  # nothing of the far half
    cap = sphere.triangles_center[sphere.triangles_center[:, 1] < -0.3]  # facing the camera, off the rim
    dist, _ = cKDTree(centres).query(cap)
    assert np.all(dist < 1e-9)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_export_round_trip_keeps_geometry_and_colours(tmp_path, suffix):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (len(mesh.vertices), 3), dtype=np.uint8)
    path = export_mesh(color_vertices(mesh, colours), tmp_path / f"m{suffix}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"m{suffix}"]  # no temporaries left behind
    loaded = trimesh.load(path, process=False, force="mesh")
    assert len(loaded.faces) == len(mesh.faces)
    order = np.lexsort(np.round(loaded.vertices, 5).T)
    ref = np.lexsort(np.round(mesh.vertices, 5).T)
    np.testing.assert_allclose(loaded.vertices[order], mesh.vertices[ref], atol=1e-5)
    np.testing.assert_array_equal(loaded.visual.vertex_colors[order, :3], colours[ref])


def test_export_rejects_unknown_suffix(tmp_path):
    with pytest.raises(O2ReconError, match="unknown mesh format"):
        export_mesh(trimesh.creation.box(), tmp_path / "m.stl")


def test_color_vertices_checks_count_and_converts_floats():
    mesh = trimesh.creation.box()
    coloured = color_vertices(mesh, np.full((len(mesh.vertices), 3), 0.5))
    assert np.all(coloured.visual.vertex_colors == [128, 128, 128, 255])
    with pytest.raises(ValueError):
        color_vertices(mesh, np.zeros((3, 3)))


def test_unseen_face_removal_on_a_generated_scene_keeps_every_visible_surface(small_scene):
    """Ground truth: what any frame saw (gt/visible) must survive; the never-viewable part must go."""
    from o2recon_core.evaluate import sample_surface, score
    from o2recon_core.objects import list_objects, load_object_views
    from o2recon_core.scan import open_scene

    scene = open_scene(small_scene)
    clear = min((o for o in list_objects(scene) if o.usable), key=lambda o: o.occlusion)
    views = load_object_views(scene, clear.id)
    complete = trimesh.load(small_scene / "gt" / "complete" / f"{clear.id}.ply", process=False).subdivide_to_size(0.035)
    visible = trimesh.load(small_scene / "gt" / "visible" / f"{clear.id}.ply", process=False)
    kept = remove_unseen_faces(complete, views.poses, views.intrinsics)
    rng = np.random.default_rng(0)
    m = score(sample_surface(kept, 20_000, rng), sample_surface(visible, 20_000, rng))
    assert m["at"]["2"]["recall"] > 0.98
    assert kept.area < 0.8 * complete.area


def test_the_extraction_grid_is_fine_enough_for_a_large_object():
    from o2recon_core.train.extract import MAX_RESOLUTION, extraction_voxel

    assert extraction_voxel(0.8, 128, 0.01) == 0.8 / 127  # a small object: the preset's grid
    assert extraction_voxel(2.36, 128, 0.01) == 0.01  # a 2.4 m cube at 1 cm voxels
    assert extraction_voxel(10.0, 128, 0.01) == 10.0 / (MAX_RESOLUTION - 1)  # a room-sized box stays bounded
    assert extraction_voxel(10.0, 512, 0.01) == 10.0 / 511  # the paper preset's own grid is kept
    assert extraction_voxel(2.36, 128, 0.0) == 2.36 / 127  # no voxel bound


def test_the_extraction_grid_lies_on_the_fusion_lattice():
    from o2recon_core.train.extract import MAX_RESOLUTION, extraction_grid, extraction_voxel

    assert extraction_voxel(1.2, 128, 0.01, lattice_m=0.01) == 0.01  # 121 samples: the lattice, not 0.95 cm
    assert extraction_voxel(0.4, 128, 0.01, lattice_m=0.01) == 0.01 / 3  # a small object: a third of it
    assert extraction_voxel(1.2, 512, 0.01, lattice_m=0.01) == 0.01 / 4  # the paper preset's grid
    assert extraction_voxel(10.0, 128, 0.01, lattice_m=0.01) == 10.0 / (MAX_RESOLUTION - 1)  # no fraction fits
    lattice = Grid(np.array([0.003, -0.41, 1.2]), 0.01, (50, 50, 50))
    for voxel in (0.01, 0.005):
        grid = extraction_grid(np.array([0.2, 0.1, 1.5]), 0.3, voxel, lattice)
        steps = (grid.origin - lattice.origin) / voxel  # whole: every fused voxel is a sample
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
        assert np.all(grid.origin <= np.array([-0.1, -0.2, 1.2]) + 1e-9)  # the whole cube
        assert np.all(grid.origin + (np.array(grid.shape) - 1) * voxel >= np.array([0.5, 0.4, 1.8]) - 1e-9)
    loose = extraction_grid(np.array([0.2, 0.1, 1.5]), 0.3, 0.007, lattice)  # not a fraction: the cube's own corner
    np.testing.assert_allclose(loose.origin, [-0.1, -0.2, 1.2])




def test_smoothing_takes_the_noise_off_the_movable_vertices_and_keeps_the_shape():
    """A 1 cm box of 20 cm side with the sensor's 3 mm of noise: Taubin's steps bring its face
    normals back to the faces' and keep its size (plain Laplacian smoothing shrinks it); the
    pinned vertices do not move."""
    box = trimesh.creation.box((0.2, 0.2, 0.2)).subdivide_to_size(0.01)
    rng = np.random.default_rng(0)
    noisy = box.copy()
    noisy.vertices = box.vertices + rng.normal(0.0, 0.003, box.vertices.shape)
    movable = noisy.vertices[:, 2] > -0.09  # the bottom face pinned
    out = meshlib.smooth_vertices(noisy, movable, 30)

    def flatness(m):  # mean |cos| of the top face's normals with +z, its rim left out
        c = m.triangles_center
        top = (c[:, 2] > 0.09) & np.all(np.abs(c[:, :2]) < 0.07, axis=1)
        return float(np.abs(m.face_normals[top, 2]).mean())

    assert flatness(noisy) < 0.7 and flatness(out) > 0.98
    assert np.array_equal(out.vertices[~movable], noisy.vertices[~movable])
    assert np.allclose(out.vertices[movable].max(axis=0)[:2], 0.1, atol=0.01)  # the size is kept
    assert np.array_equal(meshlib.smooth_vertices(noisy, movable, 0).vertices, noisy.vertices)
