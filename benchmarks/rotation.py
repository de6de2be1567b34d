"""Does a turned scan reconstruct like the original? z-up scenes against y-up copies.

For each seed: generate the small scene, turn a copy y-up with a yaw (`synth/rotate.py`: poses
and ground truth turned together, images untouched), and run the most hidden object through
`o2recon run --simulate-sketch` (the pipeline's `run_object`) on both. Reported per object: the
estimated up's error against the truly turned z and the in-painting's mean IoU on the
non-sketched frames (every object first: no training needed), then F@5cm / Chamfer against
gt/complete (object by object). Resumable: finished units are kept in OUT/results.json.

Run: python benchmarks/rotation.py --out /tmp/rotation --seeds 0 1 2 3 4 [--iters 600]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from o2recon_core.config import Config, make_config, schedule_for
from o2recon_core.demo import pick_object
from o2recon_core.fileio import write_json
from o2recon_core.run.object import RunOptions, prepare_views, run_object
from o2recon_core.scan import open_scene
from o2recon_core.synth import generate_scene
from o2recon_core.synth.rotate import rotate_scene, y_up_with_yaw


def _views_unit(scene_dir: Path, object_id: int, work: Path, true_up: np.ndarray) -> dict:
    """Object views and in-painting (cheap): the up's error and the in-painting's IoU."""
    views = prepare_views(open_scene(scene_dir), object_id, work, RunOptions(simulate_sketch=True), Config())
    report = json.loads((work / "inpaint" / "report.json").read_text())
    up = views.up
    return {"up": up.tolist(), "up_method": views.info["up_estimate"]["method"], "floor": report["floor"],
            "up_error_deg": float(np.degrees(np.arccos(np.clip(up @ true_up, -1, 1)))),
            "iou": report["iou"]["mean_unsketched"]["updated"], "frames": views.frame_ids}


def _train_unit(scene_dir: Path, object_id: int, work: Path, iters: int | None) -> dict:
    """The whole run (views again, in-painting, training, mesh): F@5cm and Chamfer vs gt/complete."""
    config = make_config("fast", schedule_for("fast", iters) if iters else None)
    summary = run_object(scene_dir, object_id, work, config, RunOptions(simulate_sketch=True, baseline=False))
    metrics = summary["metrics"]["o2recon"]["complete"]
    return {"f5": metrics["fscore"], "chamfer_cm": metrics["chamfer_cm"], "seconds": summary["timings"]["total_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--yaw", type=float, default=30.0, help="degrees about the original z")
    parser.add_argument("--iters", type=int, default=None, help="training iterations (default: the fast preset's)")
    args = parser.parse_args()
    T = y_up_with_yaw(args.yaw)
    path = args.out / "results.json"
    fresh = {"yaw_deg": args.yaw, "iters": args.iters, "objects": {}}
    results = json.loads(path.read_text()) if path.is_file() else fresh
    units = []
    for seed in args.seeds:  # first the cheap part for every object, then training, object by object
        base = args.out / f"seed{seed}"
        scene_dir = base / "z-up"
        if not (scene_dir / "scene_meta.json").is_file():
            generate_scene(scene_dir, seed, small=True)
        if not (base / "y-up" / "scene_meta.json").is_file():
            rotate_scene(scene_dir, base / "y-up", T)
        obj = pick_object(open_scene(scene_dir))
        entry = results["objects"].setdefault(str(seed), {"object_id": obj.id, "label": obj.label,
                                                          "occlusion": obj.occlusion})
        for name, folder, true_up in (("z-up", scene_dir, np.array([0.0, 0.0, 1.0])),
                                      ("y-up", base / "y-up", T[:3, 2])):
            if name not in entry:
                entry[name] = _views_unit(folder, obj.id, base / f"views-{name}", true_up)
                write_json(path, results)
            u = entry[name]
            print(f"seed {seed} {obj.label} ({obj.occlusion:.0%} hidden) {name}: up error {u['up_error_deg']:.2f} deg "
                  f"({u['up_method']}), IoU {u['iou']:.3f}", flush=True)
            units.append((entry[name], folder, obj.id, base / f"work-{name}", f"seed {seed} {name}"))
    for u, folder, object_id, work, name in units:
        if "f5" not in u:
            u.update(_train_unit(folder, object_id, work, args.iters))
            write_json(path, results)
        print(f"{name}: F@5cm {u['f5']:.3f}, Chamfer {u['chamfer_cm']:.2f} cm ({u['seconds']:.0f} s)", flush=True)
    rows = [o for o in results["objects"].values() if "z-up" in o and "y-up" in o]
    print(f"{len(rows)} objects: max up error {max(o['y-up']['up_error_deg'] for o in rows):.2f} deg, "
          f"max |dIoU| {max(abs(o['y-up']['iou'] - o['z-up']['iou']) for o in rows):.3f}, max |dF@5cm| "
          f"{max(abs(o['y-up']['f5'] - o['z-up']['f5']) for o in rows):.3f}")


if __name__ == "__main__":
    main()
