"""The sketch trim on exact, tidy and rough simulated sketches: mask IoU against the amodal masks.

    python benchmarks/sketch_trim.py SCENE:OBJECT [SCENE:OBJECT ...] --work DIR [--json PATH]
        [--levels exact tidy rough] [--trims none fixed spill]

For each object it simulates the three levels of sketch on the frames `--simulate-sketch` uses
(the first 2 suggested, seed 0) and runs the in-painting stage (classical backend, defaults) with
no trim (`sketch_trim=0`), the old fixed trim (`sketch_trim_rule=fixed`: 3 % of the width) and
the default (`spill`), as `o2recon inpaint SCENE --object ID --simulate-sketch LEVEL --set
inpaint.sketch_trim...` does. It prints, per object and level and per trim: the mean IoU of the
unsketched frames' updated masks with the amodal masks, the share of the hidden part (amodal
minus visible) the trimmed sketches keep, the trim's radius and whether reconstruction gets the
same input as with no trim (then the trim cannot cost F@5cm); then the means per level.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from o2recon_core.inpaint import InpaintConfig  # noqa: E402
from o2recon_core.inpaint.sketch import SKETCHERS, hidden_masks, simulate_sketches  # noqa: E402
from o2recon_core.objects import suggest_sketch_frames  # noqa: E402
from o2recon_core.run.object import inpaint_views, load_views  # noqa: E402
from o2recon_core.scan import open_scene  # noqa: E402
from o2recon_core.scan.groundtruth import amodal_masks  # noqa: E402
from o2recon_core.views import ObjectViews  # noqa: E402

TRIMS = {"none": {"sketch_trim": 0.0}, "fixed": {"sketch_trim_rule": "fixed"}, "spill": {}}


def measure(scene_path: Path, object_id: int, work: Path, levels: list[str], trims: list[str]) -> dict:
    """{level: {trim: figures}} for one object."""
    scene = open_scene(scene_path)
    frames = suggest_sketch_frames(scene, object_id, None, InpaintConfig().sketch_views)
    views = load_views(scene, object_id, extra_frames=frames)
    amodal = amodal_masks(scene, object_id, views.frame_ids)
    out: dict = {}
    for level in levels:
        sketches = simulate_sketches(views, amodal, frames, InpaintConfig().seed, level)
        hidden = {f: hidden_masks(views.visible_masks[i], amodal[i]) for i, f in enumerate(views.frame_ids)
                  if f in sketches}
        out[level] = {}
        untrimmed = None
        for name in trims:
            overrides = TRIMS[name]
            folder = work / f"{scene_path.name}-{object_id}" / f"{level}-{name}"
            result = inpaint_views(views, sketches, folder, InpaintConfig(**overrides), amodal=amodal)
            untrimmed = result if name == "none" else untrimmed
            report = json.loads((folder / "inpaint" / "report.json").read_text())
            mean = report["iou"]["mean_unsketched"]
            kept = sum(int(np.asarray(_kept_mask(folder, f) & h).sum()) for f, h in hidden.items())
            out[level][name] = {"iou": None if mean is None else mean["updated"],
                                "visible_iou": None if mean is None else mean["visible"],
                                "hidden_kept": kept / max(sum(int(h.sum()) for h in hidden.values()), 1),
                                "radius_px": report["sketch_trim"]["radius_px"],
                                "same_as_none": None if untrimmed is None else _same_input(result, untrimmed)}
    return out


def _same_input(a: ObjectViews, b: ObjectViews) -> bool:
    """Whether two in-painted views give reconstruction the same input (masks, colours, depths):
    then the trim cannot change the mesh, and its F@5cm loss against no trim is 0 by construction."""
    same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("updated_masks", "colors", "depths"))
    if a.inpainted_depths is None or b.inpainted_depths is None:
        return same and a.inpainted_depths is b.inpainted_depths
    return same and np.array_equal(a.inpainted_depths, b.inpainted_depths)


def _kept_mask(folder: Path, frame: int) -> np.ndarray:
    """The sketched frame's in-painting mask as the stage kept it (trimmed, depth-checked)."""
    from PIL import Image

    path = folder / "inpaint" / "masks" / f"{frame}.png"
    return np.asarray(Image.open(path)) > 0 if path.is_file() else np.zeros((1, 1), bool)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("objects", nargs="+", help="SCENE:OBJECT_ID")
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--levels", nargs="+", choices=list(SKETCHERS), default=list(SKETCHERS))
    p.add_argument("--trims", nargs="+", choices=list(TRIMS), default=list(TRIMS))
    args = p.parse_args()
    results = {}
    for item in args.objects:
        scene, _, oid = item.rpartition(":")
        key = f"{Path(scene).name}/{oid}"
        results[key] = measure(Path(scene), int(oid), args.work, args.levels, args.trims)
        for level, row in results[key].items():
            cells = [f"{t} IoU {r['iou']:.3f} hidden kept {r['hidden_kept']:.1%} r {r['radius_px']}px"
                     + ("" if r["same_as_none"] is None or t == "none" else
                        f" ({'the same input as' if r['same_as_none'] else 'another input than'} no trim)")
                     for t, r in row.items()]
            print(f"{key} {level}: " + ", ".join(cells), flush=True)
    print("\nmean IoU of the unsketched frames' masks with the amodal masks (hidden part kept by the sketch)")
    print("| level | " + " | ".join(args.trims) + " |")
    print("|---|" + "---|" * len(args.trims))
    for level in args.levels:
        cells = []
        for t in args.trims:
            rows = [r[level][t] for r in results.values()]
            cells.append(f"{np.mean([r['iou'] for r in rows]):.3f} ({np.mean([r['hidden_kept'] for r in rows]):.1%})")
        print(f"| {level} | " + " | ".join(cells) + " |")
    if "none" in args.trims:
        for t in args.trims:
            if t != "none":
                for level in args.levels:
                    same = [k for k, r in results.items() if r[level][t]["same_as_none"]]
                    print(f"{t}, {level} sketches: the same in-painted input as no trim on {len(same)} of "
                          f"{len(results)} objects" + ("" if len(same) == len(results) else
                          f" (not: {', '.join(k for k in results if k not in same)})"))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
