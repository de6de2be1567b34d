"""Timing and checks of `o2recon room` on a generated scene (issue 24).

Builds the room of SCENE (generate one with `o2recon synth OUT --seed 0`, full size) and prints
the seconds of each step (reading the frames, fusing the background, the planes and their fill,
each object), the load average, and per object its bounding box against gt/visible and how much
of its old footprint in the scan frame showing it most the background covers once it is moved
away. With --picture, the room from an overview camera, as built and with some objects moved.
Run: nice -n 10 .venv/bin/python benchmarks/room.py SCENE --out ROOM [--picture room.png]
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import numpy as np
import trimesh

from o2recon_core.mesh import rasterize_first_hits
from o2recon_core.progress import Reporter
from o2recon_core.room import build_room
from o2recon_core.room.picture import draw_room
from o2recon_core.scan import open_scene
from o2recon_core.scan.groundtruth import visible_mesh_path


def footprint_share(scene, background: trimesh.Trimesh, object_id: int) -> float:
    """Share of the object's pixels (valid depth) in the frame showing it most that the background
    mesh, rendered without the object, covers."""
    best, best_px = None, 0
    for fid in scene.frame_ids:
        px = int(((scene.to_depth_grid(scene.instance(fid)) == object_id) & (scene.depth(fid) > 0)).sum())
        if px > best_px:
            best, best_px = fid, px
    frame = scene.rgbd(best)
    footprint = (frame.instance == object_id) & (frame.depth > 0)
    _, face = rasterize_first_hits(np.asarray(background.vertices), np.asarray(background.faces),
                                    frame.intrinsics, frame.pose, stride=1)
    return float((face[footprint] >= 0).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--picture", type=Path, default=None)
    args = parser.parse_args()
    load_start = os.getloadavg()
    start = time.monotonic()
    summary = build_room(args.scene, args.out, reporter=Reporter("quiet"))
    wall = time.monotonic() - start
    t = summary["timings"]
    print(f"{args.scene}: {summary['frames']} frames, {len(summary['meshes']) - 1} objects; "
          f"load average {load_start[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end, {os.cpu_count()} cores")
    for key in ("frames_s", "background_fusion_s", "planes_s"):
        print(f"  {key:22s} {t[key]:6.1f} s")
    for name, seconds in t["objects"].items():
        print(f"  object {name:15s} {seconds:6.1f} s")
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  total                  {t['total_s']:6.1f} s (wall {wall:.1f} s), peak memory {peak_mib:.0f} MiB")
    for p in summary["planes"]:
        print(f"  {p['kind']:5s} {p['normal']} {p['offset']:+.3f}: {p['cells']} cells, {p['seen']} seen, "
              f"{p['hidden_by_objects']} hidden by objects, {p['filled']} filled")
    scene = open_scene(args.scene)
    background = trimesh.load(args.out / "background.ply", process=False)
    print("  object               faces  box vs gt/visible (cm, worst side)  old footprint covered")
    for m in summary["meshes"][1:]:
        gt_path = visible_mesh_path(scene, m["id"])
        if gt_path is None:
            box = "no ground truth"
        else:
            gt = trimesh.load(gt_path, process=False)
            error = max(np.abs(np.asarray(m["bbox_min"]) - gt.bounds[0]).max(),
                        np.abs(np.asarray(m["bbox_max"]) - gt.bounds[1]).max())
            box = f"{100 * error:5.1f}"
        print(f"  {m['name']:18s} {m['faces']:7d}  {box:>36s}  {footprint_share(scene, background, m['id']):20.3f}")
    if args.picture is not None:
        facing = scene.poses[scene.frame_ids[0]][:3, 2]
        draw_room(args.out, args.picture, facing=facing, title=f"{scene.name}: the room as meshes")
        moved = {m["name"]: np.array([0.0, -1.0, 0.0]) for m in summary["meshes"][1:] if m["label"] in ("sofa", "cabinet")}
        draw_room(args.out, args.picture.with_name(args.picture.stem + "_moved.png"), moved=moved, facing=facing,
                  title=f"{', '.join(moved)} moved 1 m towards the camera")
        print(f"  pictures: {args.picture}, {args.picture.with_name(args.picture.stem + '_moved.png')}")


if __name__ == "__main__":
    main()
