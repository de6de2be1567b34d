"""`run_object` and the `train` / `extract` / `run` / `inpaint` commands on a generated scene."""

import json

import pytest
import torch
import trimesh

from o2recon_core.cli import main
from o2recon_core.config import make_config
from o2recon_core.run.object import RunOptions, run_object
from o2recon_core.synth import generate_scene
from o2recon_core.views import ObjectViews

TINY = ["rays.rays_per_iter=32", "renderer.n_samples=4", "renderer.n_depth_samples=4", "renderer.n_importance=0",
        "schedule.stage1_iters=2", "checkpoint_every=0", "extract.resolution=32"]
OCCLUDED = 4  # the generator's seed-0 chair, about half hidden


@pytest.mark.slow
def test_run_object_writes_mesh_metrics_and_baseline(small_scene, tmp_path):
    config = make_config("fast", TINY + ["schedule.iters=3"])
    summary = run_object(small_scene, OCCLUDED, tmp_path, config, RunOptions(simulate_sketch=True, glb=True))
    assert summary["iterations"] == 3 and not summary["interrupted"]
    mesh = trimesh.load(summary["mesh"], process=False)
    assert len(mesh.faces) > 0 and (tmp_path / "mesh.glb").is_file()
    saved = json.loads((tmp_path / "metrics.json").read_text())
    seen = saved["observation"]  # the observed/completed shares (a 3-iteration field: no agreement to ask for)
    assert 0 < seen["completed_share"] < 1 and 0 <= seen["agreement_vs_visible"] <= 1
    for method in ("o2recon", "tsdf"):
        for kind in ("complete", "visible"):
            m = saved["metrics"][method][kind]
            assert 0.0 <= m["fscore"] <= 1.0 and m["chamfer_cm"] > 0
    assert set(summary["timings"]) >= {"train_s", "extract_s", "total_s"} and summary["peak_rss_mib"] > 0
    views = ObjectViews.load(tmp_path)
    assert views.info["stage"] == "inpaint" and (views.updated_masks.sum() > views.visible_masks.sum())


def test_train_and_extract_commands(small_scene, tmp_path, capsys):
    work = tmp_path / "w"
    assert main(["--progress", "quiet", "run", str(small_scene), "--object", str(OCCLUDED), "--work", str(work),
                 "--no-inpaint", "--no-metrics", "--iters", "2", *sum([["--set", s] for s in TINY], [])]) == 0
    assert main(["--progress", "json", "train", str(work), "--iters", "4", "--resume",
                 *sum([["--set", s] for s in TINY], [])]) == 0
    assert not (work / "metrics.json").exists() and not (work / "tsdf.ply").exists()
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert any(e["event"] == "log" and "resumed" in e["message"] for e in lines)
    assert [e for e in lines if e["event"] == "result"][-1]["iteration"] == 4
    views = ObjectViews.load(work)  # one mask pixel changes (as a re-run of in-painting would): no resume
    views.updated_masks[0, 0, 0] = not views.updated_masks[0, 0, 0]
    views.save(work)
    assert main(["--progress", "quiet", "train", str(work), "--iters", "6", "--resume",
                 *sum([["--set", s] for s in TINY], [])]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {work / 'train' / 'checkpoint.pt'}: cannot resume: the views' masks")
    assert err.count("\n") == 1
    assert main(["--progress", "quiet", "extract", str(work)]) == 2  # nor a mesh from the field and other views
    assert "not trained on these views" in capsys.readouterr().err
    views.updated_masks[0, 0, 0] = not views.updated_masks[0, 0, 0]  # the views it was trained on again
    views.save(work)
    out = tmp_path / "m.obj"
    assert main(["--progress", "quiet", "extract", str(work), "--out", str(out), "--resolution", "24",
                 "--keep-unseen"]) == 0
    assert len(trimesh.load(out, process=False).faces) > 0
    capsys.readouterr()
    uncarved = tmp_path / "uncarved.obj"  # a trained setting changed for one extraction
    assert main(["--progress", "json", "extract", str(work), "--out", str(uncarved), "--resolution", "24",
                 "--keep-unseen", "--set", "extract.carve=false"]) == 0
    said = [e.get("message", "") for e in map(json.loads, capsys.readouterr().out.splitlines())]
    assert not any(m.startswith("carved") for m in said), said
    assert main(["--progress", "quiet", "extract", str(work), "--out", str(uncarved), "--set", "nope=1"]) == 2
    assert "unknown setting 'nope'" in capsys.readouterr().err
    product = tmp_path / "p.ply"  # an artist's mesh: a face budget and a textured GLB beside it
    assert main(["--progress", "quiet", "extract", str(work), "--out", str(product), "--resolution", "24",
                 "--keep-unseen", "--faces", "200", "--glb"]) == 0
    assert len(trimesh.load(product, process=False).faces) <= 200 and (tmp_path / "p.glb").is_file()
    assert main(["--progress", "quiet", "extract", str(work), "--out", str(out), "--glb"]) == 2
    assert "--faces and --glb make a .ply" in capsys.readouterr().err
    assert main(["--progress", "quiet", "extract", str(tmp_path / "empty"), "--out", str(out)]) == 2
    if not torch.cuda.is_available():  # a clear error, not a crash, where there is no GPU
        assert main(["--progress", "quiet", "train", str(work), "--device", "cuda"]) == 2


class _StageReached(Exception):
    pass


def test_inpaint_settings_reach_the_stage_from_run_and_inpaint(small_scene, tmp_path, monkeypatch, capsys):
    import o2recon_core.inpaint as inpaint

    def stage(views, sketches, work, config, reporter, amodal):
        raise _StageReached(config, views)

    monkeypatch.setattr(inpaint, "run_inpaint_stage", stage)
    common = [str(small_scene), "--object", str(OCCLUDED), "--work", str(tmp_path), "--simulate-sketch",
              "--views", "3", "--sketch-consensus"]
    for command in (["run", *common, "--set", "renderer.n_samples=4"], ["inpaint", *common]):
        with pytest.raises(_StageReached) as reached:
            main(["--progress", "quiet", *command, "--set", "inpaint.depth_samples=2",
                  "--set", "inpaint.sketch_views=1", "--set", "inpaint.model_path=/models/sd",
                  "--min-frames", "4", "--set", "selection.max_views=30"])
        config, views = reached.value.args
        assert config.depth_samples == 2 and config.sketch_consensus  # a --set and a flag
        assert config.sketch_views == 1 and str(config.model_path) == "/models/sd"  # --set wins over --views
        selection = views.info["selection"]  # the frame selection's settings reach the views
        assert (selection["min_frames"], selection["small_scan_fraction"], selection["max_views"]) == (4, 1.0, 30)
    for command, bad, message in ((["run", *common], "inpaint.nope=1", "unknown setting 'inpaint.nope'"),
                                  (["inpaint", *common], "renderer.n_samples=4",
                                   "takes inpaint.KEY=VALUE or selection.KEY=VALUE only")):
        assert main(["--progress", "quiet", *command, "--set", bad]) == 2
        assert message in capsys.readouterr().err


@pytest.mark.acceptance
def test_fast_preset_completes_the_hidden_part_better_than_the_baselines(small_scene, tmp_path):
    """Acceptance: the full pipeline beats TSDF and the no-in-painting trainer on gt/complete.

    Over training seeds 0-2, because one run's F@5cm moves by up to 0.13 with the seed
    (docs/reconstruction.md); measured means 0.524 / 6.09 cm against 0.511 / 9.08 (no
    in-painting) and 0.522 / 9.14 (TSDF). Six fast trainings, about 2.5 min each on a quiet 2-core machine.
    """
    ours, plain, seen = [], [], []
    for seed in range(3):
        config = make_config("fast", [f"seed={seed}"])
        full = run_object(small_scene, OCCLUDED, tmp_path / f"full{seed}", config,
                          RunOptions(simulate_sketch=True, baseline=seed == 0))["metrics"]
        if seed == 0:
            tsdf = full["tsdf"]
        ours.append(full["o2recon"]["complete"])
        seen.append(full["o2recon"]["visible"]["recall"])
        plain.append(run_object(small_scene, OCCLUDED, tmp_path / f"plain{seed}", config,
                                RunOptions(inpaint=False, baseline=False))["metrics"]["o2recon"]["complete"])
    mean = lambda runs, key: sum(r[key] for r in runs) / len(runs)  # noqa: E731
    assert mean(ours, "fscore") > max(tsdf["complete"]["fscore"], mean(plain, "fscore"))
    assert mean(ours, "chamfer_cm") < min(tsdf["complete"]["chamfer_cm"], mean(plain, "chamfer_cm"))
    # against gt/visible the completed part counts as inaccurate; what was seen must stay covered
    assert min(seen) > tsdf["visible"]["recall"] - 0.02


@pytest.mark.acceptance
def test_fast_preset_completes_a_cabinet_behind_a_sofa(tmp_path):
    """Acceptance on the seed 1 scene's cabinet (id 1, 56% hidden behind a sofa), training seeds 0-1.

    The in-painting keeps its level-range depth fill there and the normal prior uses it; measured
    0.588 / 8.51 and 0.565 / 8.60 cm against 0.402 / 17.71 and 0.405 / 17.41 without in-painting
    and TSDF 0.391 / 17.88 (docs/reconstruction.md). Four fast trainings: 22 min measured with a demo beside it.
    """
    scene = generate_scene(tmp_path / "scene1", seed=1, small=True, noise=True)
    ours, plain, seen = [], [], []
    for seed in range(2):
        config = make_config("fast", [f"seed={seed}"])
        full = run_object(scene, 1, tmp_path / f"full{seed}", config,
                          RunOptions(simulate_sketch=True, baseline=seed == 0))
        report = json.loads((tmp_path / f"full{seed}" / "inpaint" / "report.json").read_text())
        assert report["depth_fill"]["chosen"] == "upright"
        if seed == 0:
            tsdf = full["metrics"]["tsdf"]
        ours.append(full["metrics"]["o2recon"]["complete"])
        seen.append(full["metrics"]["o2recon"]["visible"]["recall"])
        plain.append(run_object(scene, 1, tmp_path / f"plain{seed}", config,
                                RunOptions(inpaint=False, baseline=False))["metrics"]["o2recon"]["complete"])
    for key, better in (("fscore", max), ("chamfer_cm", min)):
        values = [r[key] for r in ours]
        assert all(better(v, tsdf["complete"][key], *[p[key] for p in plain]) == v for v in values), (key, ours, plain)
    assert min(seen) > tsdf["visible"]["recall"] - 0.02


@pytest.mark.acceptance
@pytest.mark.parametrize("seed, object_id, label, variant", [
    (0, 1, "cabinet", "drawers"),  # drawer fronts 1-1.8 cm proud with 1-2 cm gaps and bar handles
    (5, 1, "bookshelf", "books"),  # open shelves of 2 cm boards: failed before extraction used the fusion's lattice
])
def test_completion_keeps_what_the_sensor_saw_on_a_thin_structure_object(tmp_path, seed, object_id, label, variant):
    """Acceptance, issue 11's fidelity rule on thin-structure objects at ScanNet's resolution:
    the full-size seed 0 scene's chest of drawers (about half hidden behind a sofa) and the seed 5
    scene's open bookshelf (48% hidden; the full suite's tightest, synth-005/1: recall@2cm 0.809
    against TSDF's 0.796). Against gt/visible the default pipeline's mesh keeps TSDF fusion's
    recall@2cm (within 0.02) and its completion distance (within 0.2 cm). Each: one full-size
    scene (~1.5-4 min of CPU) and one fast training."""
    scene = generate_scene(tmp_path / "scene", seed=seed, small=False, noise=True)
    meta = json.loads((scene / "scene_meta.json").read_text())
    target = next(o for o in meta["objects"] if o["id"] == object_id)
    assert target["label"] == label and target["variant"] == variant and target["occlusion"] > 0.4
    metrics = run_object(scene, object_id, tmp_path / "work", make_config("fast"),
                         RunOptions(simulate_sketch=True))["metrics"]
    ours, tsdf = metrics["o2recon"]["visible"], metrics["tsdf"]["visible"]
    assert ours["at"]["2"]["recall"] >= tsdf["at"]["2"]["recall"] - 0.02, (ours["at"]["2"], tsdf["at"]["2"])
    assert ours["completion_cm"] <= tsdf["completion_cm"] + 0.2, (ours["completion_cm"], tsdf["completion_cm"])
