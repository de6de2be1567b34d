"""What carving costs (`fusion/carve.py`), and what it changes, on a trained work folder.

    python benchmarks/bench_carve.py WORK [--resolution N] [--gt-complete PLY] [--gt-visible PLY]

Times the two parts extraction adds: gathering every usable frame of the scan as pooled depth
(`scan/seen_through.py`, done once when the object's views are loaded) and the carve itself at
the extraction grid. Then extracts the mesh with and without carving (to WORK/bench-carve/) and,
given the ground truth, scores both with `o2recon evaluate`'s sampling.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from o2recon_core.evaluate import evaluate_paths, summary_line  # noqa: E402
from o2recon_core.fusion.blend import keep_observed  # noqa: E402
from o2recon_core.fusion.carve import carve_seen_through  # noqa: E402
from o2recon_core.fusion.tsdf import fuse_views  # noqa: E402
from o2recon_core.objects import ObjectSelection, depth_reader  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402
from o2recon_core.scan.seen_through import gather_seen_through  # noqa: E402
from o2recon_core.train.checkpoint import load_field  # noqa: E402
from o2recon_core.train.extract import extract_mesh, field_volume, object_grid  # noqa: E402
from o2recon_core.views import ObjectViews  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--gt-complete", type=Path, default=None)
    ap.add_argument("--gt-visible", type=Path, default=None)
    args = ap.parse_args()
    views = ObjectViews.load(args.work)
    scene = open_scene(views.scene_path)
    t0 = time.perf_counter()
    jump = views.info.get("selection", {}).get("edge_jump", ObjectSelection().edge_jump)
    seen = gather_seen_through(scene.frame_ids, depth_reader(scene, jump), scene.poses, scene.depth_intrinsics)
    gather_s = time.perf_counter() - t0
    views = dataclasses.replace(views, seen_through=seen)
    trained = load_field(args.work)
    cfg = trained.config
    volume = fuse_views(views, cfg.fusion.voxel_m, free_space_m=cfg.fusion.free_space_m)
    grid = object_grid(trained, cfg, volume, args.resolution)
    sdf = field_volume(trained, grid)
    sdf, _ = keep_observed(sdf, grid, volume, cfg.fusion.full_weight)
    t0 = time.perf_counter()
    _, share = carve_seen_through(sdf, grid, seen, cfg.extract.carve_margin_m)
    carve_s = time.perf_counter() - t0
    print(f"evidence: {len(seen.frame_ids)} frames at {seen.intrinsics.width}x{seen.intrinsics.height}, "
          f"{seen.depths.nbytes / 2 / 2**20:.1f} MiB in views.npz; gathered in {gather_s:.1f} s")
    print(f"carve at {'x'.join(map(str, grid.shape))} ({grid.voxel_size * 100:.2f} cm): {carve_s:.1f} s, "
          f"{share:.2%} of the grid carved")
    out = args.work / "bench-carve"
    out.mkdir(exist_ok=True)
    for name, carve in (("carved", True), ("not-carved", False)):
        path = extract_mesh(args.work, out / f"{name}.ply", args.resolution,
                            views=views if carve else dataclasses.replace(views, seen_through=None))
        for label, gt in (("complete", args.gt_complete), ("visible", args.gt_visible)):
            if gt is not None:
                print(f"{name:>10} vs gt/{label}: {summary_line(evaluate_paths(path, gt))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
