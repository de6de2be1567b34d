"""The learned shape prior (priors/shape_grid.py, shape_net.py, learned.py): the evidence grid of
a ray-cast box, the network's shapes and weights files, the targets' place (never where the
sensor saw), the trainer's term, and a tiny run of the training script (scripts/train_shape_prior.py).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from test_priors import box_views

from o2recon_core.errors import ConfigError
from o2recon_core.train.shape_prior import FREE, SURFACE, UNKNOWN, sdf_from_occupancy, shape_targets, unseen_voxels
from o2recon_core.priors.shape_grid import CHANNELS, evidence_grid, occupancy_grid, voxel_index
from o2recon_core.priors.shape_net import PACKAGED_WEIGHTS, ShapeCompletionNet, from_pretrained, save_weights
from o2recon_core.progress import QUIET
from o2recon_core.config import make_config
from o2recon_core.train.trainer import Trainer

#: A cabinet 0.6 x 0.5 x 0.9 m on the floor, seen from the -y side (box_views' cameras).
CABINET = [((-0.3, -0.25, 0.0), (0.3, 0.25, 0.9))]
ROOT = Path(__file__).resolve().parents[1]


def _views():
    return box_views(CABINET, n_views=6, width=64, height=48, arc_deg=60.0)


def _channel_at(grid: np.ndarray, views, world_point) -> dict[str, bool]:
    ijk, inside = voxel_index(views.to_normalized(np.array([world_point])))
    assert inside.all()
    i, j, k = ijk[0]
    return {name: bool(grid[c, i, j, k]) for c, name in enumerate(CHANNELS)}


def test_evidence_grid_of_a_box_seen_from_one_side() -> None:
    views = _views()
    grid = evidence_grid(views)
    assert grid.shape == (4, 32, 32, 32) and grid.dtype == np.float32
    front = _channel_at(grid, views, (0.0, -0.25, 0.45))  # the seen face
    assert front["surface"] and not front["free"] and not front["unknown"]
    camera_side = _channel_at(grid, views, (0.0, -0.55, 0.45))  # between the cameras and the face
    assert camera_side["free"] and not camera_side["surface"]
    assert camera_side["hull"]  # silhouettes from one side cannot tell: the evidence must
    assert not _channel_at(grid, views, (0.45, 0.0, 0.45))["hull"]  # beside the box's silhouette
    inside = _channel_at(grid, views, (0.0, 0.0, 0.45))  # behind the face: nobody saw it
    assert inside["unknown"] and inside["hull"] and not inside["free"]
    # every voxel is exactly one of surface, free, unknown
    assert np.array_equal(grid[:3].sum(axis=0), np.ones((32, 32, 32)))


def test_occupancy_grid_of_a_box_mesh_is_its_volume() -> None:
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.25))  # centred: faces off the voxel boundaries
    occ = occupancy_grid(box.vertices + 0.01, box.faces, resolution=16, supersample=2)
    assert occ.shape == (16, 16, 16)
    assert abs(occ.sum() * (2 / 16) ** 3 - box.volume) < 0.01 * box.volume
    assert occ[8, 8, 8] == 1.0 and occ[0, 0, 0] == 0.0


def test_network_maps_evidence_to_logits_of_the_same_grid() -> None:
    model = ShapeCompletionNet(base=4)
    out = model(torch.rand(2, 4, 16, 16, 16))
    assert out.shape == (2, 16, 16, 16)
    assert ShapeCompletionNet().parameter_count() < 1_000_000


def test_weights_round_trip_through_a_local_file(tmp_path) -> None:
    torch.manual_seed(0)
    model = ShapeCompletionNet(base=4).eval()
    path = tmp_path / "prior.pt"
    save_weights(model, path, {"trained_on": "a test"})
    loaded = from_pretrained(path)
    x = torch.rand(1, 4, 8, 8, 8)
    with torch.no_grad():
        assert torch.allclose(model(x), loaded(x))
    assert loaded.metadata == {"trained_on": "a test"}
    with pytest.raises(ConfigError, match="no shape-prior weights"):
        from_pretrained(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ConfigError, match="junk.pt: not shape-prior weights"):
        from_pretrained(tmp_path / "junk.pt")


def test_the_shipped_weights_load_and_say_what_was_held_out() -> None:
    model = from_pretrained(PACKAGED_WEIGHTS)
    assert model.parameter_count() < 1_000_000
    assert model.metadata["held_out_variants"]["chair"] == "spindle"
    assert not set(model.metadata["training_seeds"]) & (set(range(0, 11)) | set(range(20, 30)))
    assert PACKAGED_WEIGHTS.stat().st_size < 5_000_000


def _confident_model() -> ShapeCompletionNet:
    """A random tiny network told that everything is occupied (confidence ~1 everywhere)."""
    torch.manual_seed(0)
    model = ShapeCompletionNet(base=4).eval()
    with torch.no_grad():
        model.out.weight.zero_()
        model.out.bias.fill_(4.0)
    return model


def test_targets_never_land_where_the_sensor_saw() -> None:
    views = _views()
    report: dict = {}
    targets = shape_targets(views, "given", 0.0, 0.16, 1.0, torch.device("cpu"), report, QUIET,
                            model=_confident_model())
    assert targets is not None and report["shape_prior"]["status"] == "on"
    x, target, weight = targets.sample(5000, torch.Generator().manual_seed(0))
    grid = evidence_grid(views)
    ijk, inside = voxel_index(x.numpy())
    assert inside.all() and (weight > 0.9).all() and (target < 0).all()
    i, j, k = ijk.T
    assert (grid[UNKNOWN, i, j, k] == 1).all()
    assert not grid[SURFACE, i, j, k].any() and not grid[FREE, i, j, k].any()
    assert unseen_voxels(grid, 1.0, margin=3)[i, j, k].all()  # never within the truncation of seen surface
    # a stricter share of unseen hull than this object has: off, and said so
    report = {}
    assert shape_targets(views, "given", 1.0, 0.16, 1.0, torch.device("cpu"), report, QUIET,
                         model=_confident_model()) is None
    assert report["shape_prior"]["status"].startswith("off")


def test_sdf_from_occupancy_is_negative_inside_and_clipped() -> None:
    occ = np.zeros((8, 8, 8), bool)
    occ[2:6, 2:6, 2:6] = True
    sdf = sdf_from_occupancy(occ, 0.25, 0.3)
    assert sdf[3, 3, 3] < 0 < sdf[0, 0, 0] and sdf[0, 0, 0] == pytest.approx(0.3)
    assert sdf[2, 3, 3] == pytest.approx(-0.125) and sdf[1, 3, 3] == pytest.approx(0.125)


def test_trainer_adds_the_shape_prior_term_and_reports_it(tmp_path) -> None:
    weights = tmp_path / "prior.pt"
    save_weights(_confident_model(), weights)
    views = _views()
    cfg = make_config("fast", [f"priors.shape_prior={weights}", "priors.planes=false", "schedule.iters=2",
                               "fit_bounds=false"])
    trainer = Trainer(views, cfg, tmp_path / "on")
    assert "shape_prior" in trainer.step()
    report = json.loads((tmp_path / "on" / "priors" / "priors.json").read_text())["shape_prior"]
    assert report["status"] == "on" and report["unknown_share_of_hull"] > 0.1
    off = Trainer(views, make_config("fast", ["priors.planes=false", "schedule.iters=1", "fit_bounds=false"]),
                  tmp_path / "off")
    assert "shape_prior" not in off.step()
    with pytest.raises(ConfigError, match="priors.shape_prior = .*missing.pt.*no such weights file"):
        make_config("fast", [f"priors.shape_prior={tmp_path / 'missing.pt'}"]).validate()


def test_a_tiny_training_run_writes_loadable_weights(tmp_path) -> None:
    spec = importlib.util.spec_from_file_location("train_shape_prior", ROOT / "scripts" / "train_shape_prior.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    views = _views()
    evidence = evidence_grid(views).astype(np.uint8)
    box = trimesh.creation.box(bounds=np.array(CABINET[0]))
    occupancy = occupancy_grid(views.to_normalized(box.vertices), box.faces).astype(np.float16)
    (tmp_path / "grids").mkdir()
    for seed, variant in ((100, "drawers"), (101, "doors"), (171, "drawers")):  # train, held-out shape, held-out seed
        np.savez(tmp_path / "grids" / f"seed-{seed:04d}.npz", evidence=evidence[None], occupancy=occupancy[None],
                 seed=np.array([seed]), object_id=np.array([1]), label=np.array(["cabinet"]),
                 variant=np.array([variant]))
    losses = script.train(tmp_path, tmp_path / "out.pt", minutes=1.0, base=4, seed=0, max_epochs=4)
    assert len(losses) == 4 and losses[-1] < losses[0]
    model = from_pretrained(tmp_path / "out.pt")
    assert model.metadata["training_seeds"] == [100] and model.metadata["training_objects"] == 1
    assert model.metadata["epochs"] == 4
    with pytest.raises(SystemExit, match="benchmark"):
        script.parse_seeds(["18-21"])
