"""Tidy against rough simulated sketches on a generated scene: a contact sheet and the IoU figures.

    python benchmarks/sketch_levels.py SCENE --out docs/images/sketch_levels.png [--object ID]

For every usable object at least a fifth hidden it simulates both levels (2 frames, seed 0) and
prints, per level, the mean IoU of the sketches with the hidden part (amodal minus visible), the
share of sketched pixels outside the amodal silhouette (spill) and the share of the hidden part
the sketch misses. The sheet shows one frame of `--object` (default: the most occluded one), its
most hidden sketched frame: the frame with the hidden part outlined, then each level's sketch.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from o2recon_core.fileio import write_image  # noqa: E402
from o2recon_core.inpaint.contact_sheet import (AMODAL_COLOR, SKETCH_COLOR, VISIBLE_COLOR, FrameTiles,  # noqa: E402
                                                outline, render_contact_sheet, tint)
from o2recon_core.inpaint.morphology import mask_iou  # noqa: E402
from o2recon_core.inpaint.sketch import SKETCHERS, hidden_masks, simulate_sketches  # noqa: E402
from o2recon_core.objects import list_objects, load_object_views, suggest_sketch_frames  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402
from o2recon_core.scan.groundtruth import amodal_masks  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--object", type=int, default=None)
    args = p.parse_args()
    scene = open_scene(args.scene)
    objects = sorted((o for o in list_objects(scene) if o.usable and (o.occlusion or 0) >= 0.2),
                     key=lambda o: -o.occlusion)
    figures = {level: {"iou": [], "spill": [], "missed": []} for level in SKETCHERS}
    sheet = None
    for obj in objects:
        frames = suggest_sketch_frames(scene, obj.id, None, 2)  # where `--simulate-sketch` sketches
        views = load_object_views(scene, obj.id, extra_frames=frames)
        amodal = amodal_masks(scene, obj.id, views.frame_ids)
        levels = {level: simulate_sketches(views, amodal, frames, seed=0, level=level) for level in SKETCHERS}
        for level, sketches in levels.items():
            for frame, sketch in sketches.items():
                i = views.frame_ids.index(frame)
                hidden = hidden_masks(views.visible_masks[i], amodal[i])
                figures[level]["iou"].append(mask_iou(sketch, hidden))
                figures[level]["spill"].append(float((sketch & ~amodal[i]).sum() / max(sketch.sum(), 1)))
                figures[level]["missed"].append(float((hidden & ~sketch).sum() / max(hidden.sum(), 1)))
        if sheet is None and (args.object is None or obj.id == args.object) and levels["tidy"]:
            frame = max(levels["tidy"], key=lambda f: levels["tidy"][f].sum())
            i = views.frame_ids.index(frame)
            hidden = hidden_masks(views.visible_masks[i], amodal[i])
            base = outline(outline(views.colors[i], views.visible_masks[i], VISIBLE_COLOR), amodal[i], AMODAL_COLOR)
            tiles = [("frame: visible (yellow), amodal (green)", base)]
            for level, sketches in levels.items():
                s = sketches[frame]
                tiles.append((f"{level}: IoU {mask_iou(s, hidden):.2f} with the hidden part",
                              outline(tint(views.colors[i], s, SKETCH_COLOR), amodal[i], AMODAL_COLOR)))
            sheet = render_contact_sheet([FrameTiles(f"object {obj.id} ({views.label}), frame {frame}", tiles)],
                                         tile_width=320, frames_per_row=1)
        print(f"object {obj.id} ({obj.label}, {obj.occlusion:.0%} hidden): " + ", ".join(
            f"{level} IoU {mask_iou_mean(figures[level]['iou'][-len(levels[level]):]):.2f}" for level in levels))
    for level, f in figures.items():
        print(f"{level}: {len(f['iou'])} sketches, IoU with the hidden part {np.mean(f['iou']):.3f}, "
              f"outside the amodal silhouette {np.mean(f['spill']):.1%}, hidden part missed {np.mean(f['missed']):.1%}")
    if sheet is not None:
        write_image(args.out, sheet)
        print(f"wrote {args.out}")
    return 0


def mask_iou_mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


if __name__ == "__main__":
    raise SystemExit(main())
