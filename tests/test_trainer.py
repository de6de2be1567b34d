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
from o2recon_core.config import config_from_dict, config_to_dict, make_config, schedule_for
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.train.bounds import fit_bounding_sphere
from o2recon_core.train.callbacks import learning_rate, stage_at
from o2recon_core.train.checkpoint import load_checkpoint_state
from o2recon_core.train.config import RayConfig
from o2recon_core.train.extract import extract_mesh
from o2recon_core.train.rays import RaySampler
from o2recon_core.train.trainer import Trainer

TINY = {
    "rays.rays_per_iter": 16, "renderer.n_samples": 4, "renderer.n_depth_samples": 4,
    "renderer.n_importance": 4, "renderer.up_sample_steps": 1, "schedule.stage1_iters": 3,
    "schedule.warmup_iters": 2, "checkpoint_every": 0, "log_every": 1,
}


def tiny_config(iters: int, **extra):
    return make_config("fast", {**TINY, "schedule.iters": iters, **extra})


def test_learning_rate_schedules():
    cfg = make_config("extended")
    assert math.isclose(learning_rate(cfg, 0), 2e-4 / 5000)
    assert math.isclose(learning_rate(cfg, 10000), 2e-4)
    assert math.isclose(learning_rate(cfg, 20000), 1e-4) and math.isclose(learning_rate(cfg, 45000), 5e-5)
    cos = make_config("extended", {"schedule.decay": "cosine"})
    assert math.isclose(learning_rate(cos, 5000), 2e-4)
    assert math.isclose(learning_rate(cos, 50000), 2e-4 * 0.05)
    assert stage_at(cfg, 19999) == 1 and stage_at(cfg, 20000) == 2
    assert stage_at(make_config("extended", ["field.sdf.cascade=false"]), 30000) == 1
    paper = make_config("paper")  # "initial learning rate 2e-4, x0.5 every 20k": no warm-up
    assert [learning_rate(paper, i) for i in (0, 19999, 20000, 40000)] == [2e-4, 2e-4, 1e-4, 5e-5]


def test_paper_preset_is_the_papers_losses_and_schedule(tmp_path):
    from o2recon_core.cli import PRESET_NAMES
    from o2recon_core.config import Config, PRESETS

    assert set(PRESET_NAMES) == set(PRESETS)
    paper, extended = make_config("paper"), make_config("extended")
    assert dataclasses.replace(extended, preset="x") == dataclasses.replace(Config(), preset="x")
    w = paper.loss  # the paper's weights: colour, normal, depth 1, eikonal 0.1, silhouette 5, no depth SDF terms
    assert (w.color, w.normal, w.depth, w.eikonal, w.silhouette, w.sdf, w.free_space, w.observed_sdf) == (
        1.0, 1.0, 1.0, 0.1, 5.0, 0.0, 0.0, 0.0)
    assert (w.normal_warmup, w.depth_normals) == (0, False)
    assert (paper.schedule.warmup_iters, paper.schedule.decay) == (0, "step")
    s = paper.schedule
    assert (s.iters, s.stage1_iters, s.lr, s.step_every, s.step_gamma) == (50000, 20000, 2e-4, 20000, 0.5)
    assert (paper.semantic.start, paper.semantic.every, paper.semantic.weight, paper.rays.rays_per_iter) == (
        10000, 5, 1.0, 512)
    # only the losses and the schedule differ from `extended`
    differ = {k for k, v in config_to_dict(paper)["loss"].items() if config_to_dict(extended)["loss"][k] != v}
    assert differ == {"sdf", "free_space", "normal_warmup", "depth_normals"}
    for section in ("field", "renderer", "rays", "semantic", "inpaint"):
        assert getattr(paper, section) == getattr(extended, section)
    # without a normal model `paper` trains no normal term; `fast` (unchanged) trains it from depth
    views = sphere_views(n_views=3, width=16, height=12)
    small = {**TINY, "schedule.iters": 1}
    terms = Trainer(views, make_config("paper", small), tmp_path / "p").step()
    assert {"color", "silhouette", "eikonal", "depth"} <= set(terms)
    assert not {"normal", "sdf", "free_space"} & set(terms)
    fast_terms = Trainer(views, tiny_config(1, **{"loss.normal_warmup": 0}), tmp_path / "f").step()
    assert {"normal", "sdf", "free_space"} <= set(fast_terms)


def test_schedule_scales_with_the_budget():
    o = schedule_for("fast", 500)
    assert o["schedule.iters"] == 500 and o["schedule.stage1_iters"] == 250 and o["schedule.step_every"] == 200
    assert make_config("fast", o).semantic.start == 100
    assert schedule_for("extended", 50000)["schedule.stage1_iters"] == 20000
    assert schedule_for("paper", 5000)["schedule.stage1_iters"] == 2000 and "schedule.warmup_iters" not in \
        schedule_for("paper", 5000)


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
    # the field's own level set: a sphere is a turned solid (priors/turned.py), whose SDF would stand in
    trainer = Trainer(views, tiny_config(0, **{"loss.turned": 0}), tmp_path)
    trainer.save_checkpoint()
    out = extract_mesh(tmp_path, tmp_path / "m.ply", resolution=40, keep_unseen=True, views=views, keep_observed=False)
    mesh = trimesh.load(out, process=False)
    center, scale = trainer.views.center, trainer.views.scale  # the fitted bounding sphere
    # the world grid's vertices, taken into the turned frame, lie on the field's zero level set
    x = torch.as_tensor(trainer.views.to_normalized(mesh.vertices), dtype=torch.float32)
    with torch.no_grad():
        on_surface = trainer.field.sdf_only(x).abs().numpy() * scale
    voxel = 2.0 * scale / 39  # 40 samples along the sphere's cube
    assert np.percentile(on_surface, 99) < 0.05 * voxel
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
    """The semantic term itself reaches the weights: the same seeded run without it ends elsewhere,
    and the semantic loss alone has a gradient in both the colour network and the SDF."""
    from tiny_clip import build_tiny_clip

    clip = build_tiny_clip(tmp_path / "clip")
    views = sphere_views(n_views=3, width=16, height=12)
    semantic = {"semantic.clip_path": str(clip), "semantic.start": 1, "semantic.every": 1,
                "semantic.scale": 1.0, "semantic.size": 32, "semantic.n_samples": 4}
    trainers = {name: Trainer(views, tiny_config(2, **semantic, **{"semantic.weight": weight}), tmp_path / name)
                for name, weight in (("with", 1.0), ("without", 0.0))}
    assert trainers["without"].semantic is None
    for trainer in trainers.values():
        assert "semantic" not in trainer.step()  # before `start`: both runs are the same run
    weights = {name: t.field.state_dict() for name, t in trainers.items()}
    assert all(torch.equal(weights["with"][k], weights["without"][k]) for k in weights["with"])

    logged = {name: tr.step() for name, tr in trainers.items()}  # the same rays; only "with" adds the term
    assert "semantic" in logged["with"] and "semantic" not in logged["without"]
    for part in ("color", "sdf"):
        a, b = (getattr(trainers[n].field, part).state_dict() for n in ("with", "without"))
        assert any(not torch.equal(a[k], b[k]) for k in a), part  # the semantic gradient moved them

    t = trainers["with"]
    t.optimizer.zero_grad(set_to_none=True)
    alone = t.semantic.loss()
    assert math.isfinite(float(alone.detach())) and 0.0 <= float(alone.detach()) <= 4.0
    alone.backward()
    for part in (t.field.color, t.field.sdf):
        grads = [p.grad for p in part.parameters() if p.grad is not None]
        assert grads and any(bool(g.abs().sum() > 0) for g in grads), type(part).__name__
