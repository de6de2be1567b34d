"""On the generated small scene, in-painting (classical backend, sketches simulated on the
suggested frames, as `o2recon run --simulate-sketch` does) brings the masks of the frames nobody
sketched closer to the amodal ground truth than the visible masks."""

import json

import numpy as np

from o2recon_core.cli import main
from o2recon_core.inpaint import InpaintConfig, run_inpaint_stage, simulate_sketches
from o2recon_core.inpaint.sketch import sketched_views
from o2recon_core.objects import list_objects, load_object_views
from o2recon_core.scan import open_scene
from o2recon_core.scan.groundtruth import amodal_masks
from sketch_helpers import most_hidden_frames


def test_updated_masks_beat_visible_masks_on_occluded_objects(small_scene, tmp_path):
    scene = open_scene(small_scene)
    summaries = list_objects(scene)
    occluded = [o for o in summaries if o.usable and o.occlusion is not None and o.occlusion >= 0.1]
    assert occluded, "the small scene should hide some objects"
    for obj in occluded:  # where to sketch, found without ground truth: never two neighbouring frames
        first, second = obj.suggested_sketch_frames[:2]
        assert abs(first - second) > 1, obj
    unhidden = [o for o in summaries if o.usable and o.occlusion == 0.0]
    assert unhidden and all(not o.suggested_sketch_frames for o in unhidden)  # nothing cuts the table
    visible, updated = [], []
    for obj in occluded:
        views, sketches, amodal = sketched_views(scene, obj.id, None, None, 2, seed=0)
        if not sketches:
            continue
        work = tmp_path / str(obj.id)
        run_inpaint_stage(views, sketches, work, InpaintConfig(backend="classical"), amodal=amodal)
        mean = json.loads((work / "inpaint" / "report.json").read_text())["iou"]["mean_unsketched"]
        visible.append(mean["visible"])
        updated.append(mean["updated"])
    assert len(visible) >= 2
    assert np.mean(updated) > np.mean(visible) + 0.03, (visible, updated)


def test_inpaint_command_with_sketch_consensus(small_scene, tmp_path):
    scene = open_scene(small_scene)
    obj = max((o for o in list_objects(scene) if o.usable and o.occlusion is not None), key=lambda o: o.occlusion)
    work = tmp_path / "w"
    assert main(["--progress", "quiet", "inpaint", str(small_scene), "--object", str(obj.id), "--work", str(work),
                 "--simulate-sketch", "--sketch-consensus"]) == 0
    report = json.loads((work / "inpaint" / "report.json").read_text())
    assert report["settings"]["sketch_consensus"] is True
    assert sum(d["consensus_dropped"] for d in report["depth_inpainting"].values()) > 0
    assert report["iou"]["mean_unsketched"]["updated"] > report["iou"]["mean_unsketched"]["visible"]


def test_depth_fill_selection_keeps_vertical_fronts_for_a_bookshelf_and_z_depth_for_a_chair(small_scene, tmp_path):
    """Seed 0: the bookshelf (1) behind the sofa, the chair (4) behind the table (docs/inpaint.md)."""
    scene = open_scene(small_scene)
    for object_id, expected in ((1, "upright"), (4, "depth")):  # sketched where most is hidden (gt)
        views = load_object_views(scene, object_id)
        amodal = amodal_masks(scene, object_id, views.frame_ids)
        sketches = simulate_sketches(views, amodal, most_hidden_frames(views, amodal), seed=0)
        ious = {}
        for fill in ("depth", "select"):
            work = tmp_path / f"{object_id}-{fill}"
            # on the sketch as painted: the choice's own effect, as docs/inpaint.md measured it (the
            # trim narrows the bookshelf's masks under both fills, and the gap between them with it)
            run_inpaint_stage(views, sketches, work, InpaintConfig(depth_fill=fill, sketch_trim=0.0), amodal=amodal)
            report = json.loads((work / "inpaint" / "report.json").read_text())
            ious[fill] = report["iou"]["mean_unsketched"]["updated"]
        assert report["depth_fill"]["chosen"] == expected, report["depth_fill"]
        if expected == "upright":
            assert ious["select"] > ious["depth"] + 0.02, ious
        else:
            assert ious["select"] == ious["depth"]
