"""The quick-start demo: generate a scene, complete its most hidden object, score and show it.

`o2recon demo OUT` is what a new user runs first: every stage of the pipeline on the embedded
defaults (classical in-painting with simulated sketches, the `fast` preset), ending with the
metrics of the completed mesh and of the visible-only TSDF baseline against both ground truths,
and a picture (`OUT/comparison.png`) of input, baseline, result and ground truth side by side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from o2recon_core.config import Config
from o2recon_core.errors import O2ReconError
from o2recon_core.fileio import atomic_path
from o2recon_core.progress import Reporter

SCENE_DIR = "scene"
COMPARISON_PNG = "comparison.png"


def pick_object(scene: Any) -> Any:
    """The most hidden object that can be reconstructed and has complete ground truth."""
    from o2recon_core.objects import list_objects
    from o2recon_core.scan.groundtruth import complete_mesh_path

    candidates = [o for o in list_objects(scene)
                  if o.usable and o.occlusion is not None and complete_mesh_path(scene, o.id) is not None]
    if not candidates:
        raise O2ReconError(f"{scene.path}: no object is seen in enough frames and has ground truth")
    return max(candidates, key=lambda o: (o.occlusion, -o.id))


def run_demo(out: Path, seed: int, small: bool, config: Config, reporter: Reporter) -> dict[str, Any]:
    """Generate (or reuse) the scene under `out`, complete its most hidden object, draw the result
    (`out` claimed meanwhile: `workfolder.claim_work_folder`)."""
    from o2recon_core.workfolder import claim_work_folder

    with claim_work_folder(out):
        return _run_demo(Path(out), seed, small, config, reporter)


def _run_demo(out: Path, seed: int, small: bool, config: Config, reporter: Reporter) -> dict[str, Any]:
    from o2recon_core.contract import checkpoint_path, object_work
    from o2recon_core.run.object import RunOptions, run_object
    from o2recon_core.scan import open_scene
    from o2recon_core.synth import generate_scene

    scene_dir = out / SCENE_DIR
    if not (scene_dir / "scene_meta.json").is_file():
        reporter.log(f"generating a {'small ' if small else ''}scene (seed {seed}) in {scene_dir}")
        generate_scene(scene_dir, seed, small=small, reporter=reporter)
    scene = open_scene(scene_dir)
    obj = pick_object(scene)
    reporter.log(f"completing object {obj.id} ({obj.label}, {obj.occlusion:.0%} of its silhouette hidden)")
    work = object_work(out, obj.id)
    resume = checkpoint_path(work).is_file()  # an interrupted demo continues where it stopped
    summary = run_object(scene_dir, obj.id, work, config, RunOptions(simulate_sketch=True, resume=resume), reporter)
    if summary.get("interrupted"):
        return summary
    summary["occlusion"] = obj.occlusion
    summary["comparison"] = str(draw_comparison(scene, obj.id, summary, out / COMPARISON_PNG))
    summary["contact_sheet"] = str(work / "inpaint" / "contact_sheet.png")
    return summary


def draw_comparison(scene: Any, object_id: int, summary: dict[str, Any], path: Path) -> Path:
    """Input points, TSDF, O2-Recon and complete ground truth from one viewpoint, in one PNG."""
    import trimesh

    from o2recon_core.camera import backproject_depth
    from o2recon_core.figures import CELL, COLUMN_COLOURS, object_camera, point_shade, splat, surface_points
    from o2recon_core.scan.groundtruth import complete_mesh_path
    from o2recon_core.views import ObjectViews

    gt_path = complete_mesh_path(scene, object_id)
    lo, hi = trimesh.load(gt_path, force="mesh", process=False).bounds
    K, pose = object_camera((lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2))
    views = ObjectViews.load(summary["work"])
    visible = np.concatenate([backproject_depth(d, views.intrinsics, p, m)[0]
                              for d, p, m in zip(views.depths, views.poses, views.visible_masks)])
    cells = [("input (visible depth)", splat(visible, point_shade(visible, pose), COLUMN_COLOURS["input"], K, pose))]
    for title, key, colour in (("TSDF baseline", "tsdf_mesh", "tsdf"), ("O2-Recon", "mesh", "ours")):
        if summary.get(key):
            pts, shade = surface_points(Path(summary[key]), pose)
            cells.append((title, splat(pts, shade, COLUMN_COLOURS[colour], K, pose)))
    pts, shade = surface_points(gt_path, pose)
    cells.append(("complete ground truth", splat(pts, shade, COLUMN_COLOURS["gt"], K, pose)))
    canvas = Image.new("RGB", (CELL * len(cells), CELL + 20), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, (title, image) in enumerate(cells):
        canvas.paste(Image.fromarray(image), (i * CELL, 20))
        draw.text((i * CELL + 6, 3), title, fill=(0, 0, 0))
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG", optimize=True)
    return path
