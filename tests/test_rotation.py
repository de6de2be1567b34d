"""Done when, rotation: the same scene turned y-up with a 30 degree yaw (poses and ground truth
turned together) reconstructs like the z-up original: the up found within 2 degrees, the
in-painting IoU within 0.03 and F@5cm within 0.05 (same seed). `benchmarks/rotation.py` gives
the figures for 5 objects."""

from __future__ import annotations

import json

import numpy as np
import pytest

from o2recon_core.config import make_config, schedule_for
from o2recon_core.demo import pick_object
from o2recon_core.run.object import RunOptions, run_object
from o2recon_core.scan import open_scene
from o2recon_core.synth.rotate import rotate_scene, y_up_with_yaw

pytestmark = pytest.mark.acceptance  # two runs of a small scene: ~3.5 min alone, too long for CI


def test_a_turned_scan_reconstructs_like_the_original(small_scene, tmp_path):
    T = y_up_with_yaw(30.0)
    turned = rotate_scene(small_scene, tmp_path / "turned", T)
    obj = pick_object(open_scene(small_scene))
    config = make_config("fast", schedule_for("fast", 60))
    out = {}
    for name, scene in (("z", small_scene), ("y", turned)):
        work = tmp_path / name
        summary = run_object(scene, obj.id, work, config, RunOptions(simulate_sketch=True, baseline=False))
        views = json.loads((work / "views.json").read_text())
        report = json.loads((work / "inpaint" / "report.json").read_text())
        out[name] = {"up": np.asarray(views["info"]["up"]), "iou": report["iou"]["mean_unsketched"]["updated"],
                     "f5": summary["metrics"]["o2recon"]["complete"]["fscore"], "floor": report["floor"]}
    for name, true_up in (("z", [0.0, 0.0, 1.0]), ("y", T[:3, 2])):
        assert np.degrees(np.arccos(np.clip(out[name]["up"] @ true_up, -1, 1))) < 2.0, out
        assert out[name]["floor"] is not None, out  # the floor check ran in both worlds
    assert abs(out["y"]["iou"] - out["z"]["iou"]) < 0.03, out
    assert abs(out["y"]["f5"] - out["z"]["f5"]) < 0.05, out
