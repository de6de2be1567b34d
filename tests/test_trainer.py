"""Schedule, settings, checkpoint + resume determinism, stale resumes, interruption, mesh extraction
in world."""

import dataclasses
import math
import os
import signal

import numpy as np
import pytest
import torch
import trimesh

from recon_helpers import CENTER, RADIUS, sphere_views

from o2recon_core.camera import look_at
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.train.bounds import fit_bounding_sphere
from o2recon_core.train.checkpoint import load_checkpoint_state
from o2recon_core.train.config import RayConfig, config_from_dict, config_to_dict, make_config, schedule_for
from o2recon_core.train.rays import RaySampler
from o2recon_core.train.extract import extract_mesh, field_mesh
from o2recon_core.train.trainer import Trainer, learning_rate, stage_at

TINY = {
    "rays.rays_per_iter": 16, "renderer.n_samples": 4, "renderer.n_depth_samples": 4,
    "renderer.n_importance": 4, "renderer.up_sample_steps": 1, "schedule.stage1_iters": 3,
    "schedule.warmup_iters": 2, "checkpoint_every": 0, "log_every": 1,
}


def tiny_config(iters: int, **extra):
    return make_config("fast", {**TINY, "schedule.iters": iters, **extra})


def test_learning_rate_schedules():
    cfg = make_config("paper")
    assert math.isclose(learning_rate(cfg, 0), 2e-4 / 5000)
    assert math.isclose(learning_rate(cfg, 10000), 2e-4)
    assert math.isclose(learning_rate(cfg, 20000), 1e-4) and math.isclose(learning_rate(cfg, 45000), 5e-5)
    cos = make_config("paper", {"schedule.decay": "cosine"})
    assert math.isclose(learning_rate(cos, 5000), 2e-4)
    assert math.isclose(learning_rate(cos, 50000), 2e-4 * 0.05)
    assert stage_at(cfg, 19999) == 1 and stage_at(cfg, 20000) == 2
    assert stage_at(make_config("paper", ["field.sdf.cascade=false"]), 30000) == 1


def test_schedule_scales_with_the_budget():
    o = schedule_for("fast", 500)
    assert o["schedule.iters"] == 500 and o["schedule.stage1_iters"] == 250 and o["schedule.step_every"] == 200
    assert make_config("fast", o).semantic.start == 100
    assert schedule_for("paper", 50000)["schedule.stage1_iters"] == 20000


def test_settings_overrides_and_round_trip():
    cfg = make_config("fast", ["renderer.n_samples=24", "field.sdf.cascade=no", "semantic.clip_path=/m",
                               "field.sdf.coarse_skip=2,3", "schedule.decay=cosine"])
    assert cfg.renderer.n_samples == 24 and cfg.field.sdf.cascade is False
    assert cfg.semantic.clip_path == "/m" and cfg.field.sdf.coarse_skip == (2, 3)
    assert config_from_dict(config_to_dict(cfg)) == cfg
    for bad in (["nope=1"], ["renderer.nope=1"], ["renderer.n_samples=abc"], ["schedule.decay=linear"],
                ["renderer"]):
        with pytest.raises(ConfigError):
            make_config("fast", bad)
    with pytest.raises(ConfigError):
        make_config("slow")


def _state(trainer: Trainer):
    return {k: v.clone() for k, v in trainer.field.state_dict().items()}


SMALL_GRID = {"field.sdf.fine": "grid", "field.sdf.grid_levels": 2, "field.sdf.grid_max_res": 24}


@pytest.mark.parametrize("fine", [{}, SMALL_GRID], ids=["mlp", "grid"])
def test_resume_gives_the_same_state_as_training_straight(tmp_path, fine):
    views = sphere_views(n_views=3, width=16, height=12)
    straight = Trainer(views, tiny_config(5, **fine), tmp_path / "a")
    straight.train()
    first = Trainer(views, tiny_config(2, **fine), tmp_path / "b")
    first.train()
    assert load_checkpoint_state(tmp_path / "b" / "train" / "checkpoint.pt")["iteration"] == 2
    resumed = Trainer(views, tiny_config(5, **fine, **{"inpaint.depth_samples": 2}),  # not a training setting
                      tmp_path / "b")
    result = resumed.train(resume=True)
    assert result.iteration == 5 and resumed.field.sdf.stage == 2
    a, b = _state(straight), _state(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)
    assert len(sa) == len(list(straight.field.parameters()))  # the fine level trained after the resume too
    assert straight.rng.bit_generator.state == resumed.rng.bit_generator.state


def test_the_grid_trains_at_a_scaled_learning_rate(tmp_path):
    views = sphere_views(n_views=3, width=16, height=12)
    trainer = Trainer(views, tiny_config(1, **SMALL_GRID, **{"field.grid_lr_scale": 20}), tmp_path)
    trainer.step()
    mlp, grid = trainer.optimizer.param_groups
    assert grid["params"] == [trainer.field.sdf.fine_encoding.table]
    assert math.isclose(mlp["lr"], learning_rate(trainer.config, 0)) and math.isclose(grid["lr"], 20 * mlp["lr"])


def test_resume_refuses_a_different_network(tmp_path):
    views = sphere_views(n_views=3, width=16, height=12)
    Trainer(views, tiny_config(1), tmp_path).train()
    with pytest.raises(ConfigError):
        Trainer(views, tiny_config(2, **{"field.sdf.cascade": False, "field.sdf.plain_hidden": 16,
                                         "field.sdf.plain_layers": 2, "field.sdf.plain_skip": ""}),
                tmp_path).train(resume=True)


def test_resume_refuses_other_views_or_another_normalisation(tmp_path):
    views = sphere_views(n_views=3, width=16, height=12)
    Trainer(views, tiny_config(1), tmp_path).train()
    one_pixel = dataclasses.replace(views, updated_masks=views.updated_masks.copy())
    one_pixel.updated_masks[0, 0, 0] = not one_pixel.updated_masks[0, 0, 0]
    fewer = dataclasses.replace(views, frame_ids=views.frame_ids[:2], poses=views.poses[:2],
                                colors=views.colors[:2], depths=views.depths[:2],
                                visible_masks=views.visible_masks[:2], updated_masks=views.updated_masks[:2])
    turned = dataclasses.replace(views, rotation=look_at([0, 0, 0], [1.0, 0.2, 0.3])[:3, :3].T)
    for changed, extra, what in ((one_pixel, {}, "masks"), (fewer, {}, "on 3 frames .0, 1, 2., this run has 2 frames"),
                                 (views, {"fit_bounds": False}, "normalisation"), (turned, {}, "rotation")):
        with pytest.raises(ConfigError, match=rf"checkpoint\.pt: cannot resume: .*{what}"):
            Trainer(changed, tiny_config(2, **extra), tmp_path).train(resume=True)
    assert load_checkpoint_state(tmp_path / "train" / "checkpoint.pt")["iteration"] == 1  # left as it was


def test_sigterm_finishes_the_iteration_saves_and_stops(tmp_path):
    views = sphere_views(n_views=3, width=16, height=12)
    trainer = Trainer(views, tiny_config(50), tmp_path)
    step = trainer.step

    def step_then_signal():
        out = step()
        if trainer.iteration == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    trainer.step = step_then_signal
    result = trainer.train()
    assert result.interrupted and result.iteration == 2
    assert load_checkpoint_state(result.checkpoint)["iteration"] == 2
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_extract_untrained_sphere_lands_in_world_coordinates(tmp_path):
    # in a turned object frame: the mesh must still come back to world coordinates exactly
    frame = look_at([0, 0, 0], [0.3, 1.0, -0.4])[:3, :3].T
    views = dataclasses.replace(sphere_views(n_views=4, width=24, height=18), rotation=frame)
    trainer = Trainer(views, tiny_config(0), tmp_path)
    trainer.save_checkpoint()
    out = extract_mesh(tmp_path, tmp_path / "m.ply", resolution=40, keep_unseen=True, views=views, keep_observed=False)
    mesh = trimesh.load(out, process=False)
    normalised = field_mesh(trainer.field, 1.0, 40)
    center, scale = trainer.views.center, trainer.views.scale  # the fitted bounding sphere
    np.testing.assert_allclose(mesh.vertices, normalised.vertices @ frame * scale + center, atol=1e-5)
    np.testing.assert_allclose(trainer.views.rotation, frame)  # the bounding sphere keeps the frame
    # the geometric init is a rough sphere of radius 0.5 (normalised) around the object centre
    r = np.linalg.norm(np.asarray(mesh.vertices) - center, axis=1)
    assert abs(np.median(r) - 0.5 * scale) < 0.25 * 0.5 * scale
    assert np.linalg.norm(mesh.vertices.mean(0) - center) < 0.3 * scale
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    culled = trimesh.load(extract_mesh(tmp_path, tmp_path / "c.ply", resolution=40, views=views, keep_observed=False),
                          process=False)
    assert 0 < len(culled.faces) < len(mesh.faces)  # the far side / bottom no camera sees is gone


def test_bounding_sphere_holds_the_hidden_half():
    views = sphere_views(n_views=6, width=48, height=36, hide_right_half=True)
    fitted = fit_bounding_sphere(views)
    assert np.linalg.norm(fitted.center - CENTER) < 0.05
    assert RADIUS <= fitted.scale < 1.4 * RADIUS  # the whole ball, not the room
    assert fitted.info["bounds"]["visible_scale"] == views.scale
    # every updated-mask ray now hits the unit sphere of the normalised frame
    for i in range(len(views)):
        b = RaySampler(fitted, RayConfig()).batch(i, np.flatnonzero(views.updated_masks[i]))
        closest = b.origins - (b.origins * b.dirs).sum(-1, keepdim=True) * b.dirs
        assert (closest.norm(dim=-1) < 1.0).all()


def test_extract_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(O2ReconError, match="no checkpoint"):
        extract_mesh(tmp_path, views=sphere_views(n_views=2, width=8, height=6))


def test_semantic_step_with_a_tiny_clip(tmp_path):
    from tiny_clip import build_tiny_clip

    clip = build_tiny_clip(tmp_path / "clip")
    views = sphere_views(n_views=3, width=16, height=12)
    cfg = tiny_config(2, **{"semantic.clip_path": str(clip), "semantic.start": 1, "semantic.every": 1,
                            "semantic.scale": 1.0, "semantic.size": 32, "semantic.n_samples": 4})
    trainer = Trainer(views, cfg, tmp_path / "w")
    assert "semantic" not in trainer.step()  # before `start`
    before = {k: v.clone() for k, v in trainer.field.color.state_dict().items()}
    logged = trainer.step()
    assert math.isfinite(logged["semantic"]) and 0.0 <= logged["semantic"] <= 4.0
    assert any(not torch.equal(before[k], v) for k, v in trainer.field.color.state_dict().items())
