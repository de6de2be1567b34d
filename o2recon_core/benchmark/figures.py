"""results.png: bar charts of the averages and a grid of rendered objects, drawn with PIL alone.

The objects are drawn by `o2recon_core.figures` from one fixed viewpoint per object (looking at
the centre of the complete ground truth). Columns: input (the fused visible depth points, shaded
by distance), TSDF, ours (the default pipeline `o2recon` where it ran, else the most complete
variant: full, v4, v3, ...), complete ground truth; the method columns name their normal
consistency against the complete ground truth. The bars: F@5cm, Chamfer and the fidelity
figures, then a row of shape figures (normal consistency, made-up precision, hidden recall and
NC).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from o2recon_core.fileio import atomic_path
from o2recon_core.figures import (BG, CELL, COLUMN_COLOURS, label_font, object_camera, point_shade, splat,
                                  surface_points)

BAR_PANEL = (330, 250)
OURS_ORDER = ("o2recon", "full", "v4", "v3", "v2", "v1")
METHOD_COLOURS = [(70, 120, 200), (170, 170, 170), (150, 150, 210), (120, 190, 200), (240, 170, 80),
                  (230, 110, 40), (200, 60, 60)]


def _bar_panel(title: str, names: list[str], values: list[float | None], lower_better: bool) -> Image.Image:
    w, h = BAR_PANEL
    img = Image.new("RGB", (w, h), BG)
    draw = ImageDraw.Draw(img)
    draw.text((10, 6), title + (" (lower better)" if lower_better else " (higher better)"),
              fill=(0, 0, 0), font=label_font(13))
    top, bottom, left = 32, h - 28, 12
    vmax = max([v for v in values if v is not None] + [1e-9]) * 1.15
    slot = (w - 2 * left) / max(len(names), 1)
    for i, (name, value) in enumerate(zip(names, values)):
        x0 = left + i * slot + slot * 0.15
        x1 = left + (i + 1) * slot - slot * 0.15
        if value is not None:
            y = bottom - (bottom - top) * value / vmax
            draw.rectangle([x0, y, x1, bottom], fill=METHOD_COLOURS[i % len(METHOD_COLOURS)])
            draw.text((x0, y - 14), f"{value:.3f}" if value < 1.5 else f"{value:.1f}", fill=(0, 0, 0), font=label_font(11))
        else:
            draw.text((x0, bottom - 14), "n/a", fill=(150, 0, 0), font=label_font(11))
        draw.text((x0, bottom + 6), name, fill=(0, 0, 0), font=label_font(12))
    draw.line([left, bottom, w - left, bottom], fill=(0, 0, 0))
    return img


#: The bars: completion against gt/complete, then fidelity against gt/visible (what the sensor
#: saw, kept: recall@2cm and GT -> mesh completion; a completed mesh's F or Chamfer against the
#: visible part alone would count the completion itself as error).
BAR_FIGURES = (("complete", "fscore", "F@5cm vs complete GT", False),
               ("complete", "chamfer_cm", "Chamfer (cm) vs complete GT", True),
               ("visible", "recall_2cm", "recall@2cm vs visible GT", False),
               ("visible", "completion_cm", "completion (cm) vs visible GT", True))
#: The second row, shape (issue 23): normal consistency and the seen/hidden split's means.
SHAPE_BAR_FIGURES = (("complete", "normal_consistency", "normal consistency vs complete GT", False),
                     ("split", "made_up_precision", "made-up precision@5cm", False),
                     ("split", "hidden_recall", "hidden recall@5cm", False),
                     ("split", "hidden_nc", "hidden NC", False))


def _bars(results: dict) -> Image.Image:
    """Two rows of bar panels: `BAR_FIGURES`, then `SHAPE_BAR_FIGURES`."""
    avg = results["averages"]
    names = list(avg)
    rows = [BAR_FIGURES, SHAPE_BAR_FIGURES]
    canvas = Image.new("RGB", (BAR_PANEL[0] * max(map(len, rows)), BAR_PANEL[1] * len(rows)), BG)
    for r, figures in enumerate(rows):
        for i, (group, key, title, lower) in enumerate(figures):
            values = [avg[n].get(group, {}).get(key) if "n" in avg[n] else None for n in names]
            canvas.paste(_bar_panel(title, names, values, lower), (i * BAR_PANEL[0], r * BAR_PANEL[1]))
    return canvas


def _ours(units: dict) -> str | None:
    return next((m for m in OURS_ORDER if units.get(m, {}).get("status") == "ok"), None)


def _object_row(out: Path, obj: dict) -> Image.Image:
    import trimesh

    gt_path = out / obj["complete_gt"]
    gt = trimesh.load(gt_path, force="mesh", process=False)
    lo, hi = gt.bounds
    K, pose = object_camera((lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2))
    with np.load(out / obj["folder"] / "visible_points.npz") as data:
        visible = data["points"].astype(np.float64)
    cells = [("input (visible depth)", splat(visible, point_shade(visible, pose), COLUMN_COLOURS["input"], K, pose))]
    ours = _ours(obj["units"])
    for title, method, colour in (("TSDF", "tsdf", "tsdf"), (f"ours ({ours})", ours, "ours")):
        unit = obj["units"].get(method) if method else None
        if unit is not None and unit.get("status") == "ok":
            pts, shade = surface_points(out / unit["mesh"], pose)
            nc = unit["complete"].get("normal_consistency")
            cells.append((title if nc is None else f"{title} · NC {nc:.2f}", splat(pts, shade, COLUMN_COLOURS[colour], K, pose)))
        else:
            cells.append((title if method else "ours", np.full((CELL, CELL, 3), BG, np.uint8)))
    pts, shade = surface_points(gt_path, pose)
    cells.append(("complete GT", splat(pts, shade, COLUMN_COLOURS["gt"], K, pose)))
    label_w = 150
    row = Image.new("RGB", (label_w + CELL * len(cells), CELL + 20), BG)
    draw = ImageDraw.Draw(row)
    draw.text((6, CELL // 2 - 10), f"{obj['key']}\n{obj['label']}\nocclusion {obj['occlusion']:.2f}",
              fill=(0, 0, 0), font=label_font(12))
    for i, (title, image) in enumerate(cells):
        row.paste(Image.fromarray(image), (label_w + i * CELL, 20))
        draw.text((label_w + i * CELL + 6, 3), title, fill=(0, 0, 0), font=label_font(12))
    return row


def write_figure(out: Path, results: dict, path: Path, max_objects: int = 3) -> None:
    """Bar charts on top, then up to `max_objects` rows of renders (a category each where there
    are enough); saved as a palette PNG."""
    bars = _bars(results)
    ran = [o for o in results["objects"] if _ours(o["units"]) or "tsdf" in o["units"]]
    # one object of each category first (suite order), so that three rows show three kinds of furniture
    firsts = [o for i, o in enumerate(ran) if o["label"] not in {r["label"] for r in ran[:i]}]
    objects = (firsts + [o for o in ran if o not in firsts])[:max_objects]
    rows = [_object_row(out, o) for o in objects]
    width = max([bars.width] + [r.width for r in rows])
    canvas = Image.new("RGB", (width, bars.height + sum(r.height for r in rows)), BG)
    canvas.paste(bars, (0, 0))
    y = bars.height
    for r in rows:
        canvas.paste(r, (0, y))
        y += r.height
    with atomic_path(path) as tmp:
        canvas.quantize(colors=128).save(tmp, format="PNG", optimize=True)
