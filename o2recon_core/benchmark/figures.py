"""results.png: bar charts of the averages and a grid of rendered objects, drawn with PIL alone.

No GPU, no OpenGL, no plotting library: meshes are sampled into points (trimesh) and splatted
with a z-buffer from one fixed viewpoint per object (azimuth -60 deg, elevation 30 deg, looking
at the centre of the complete ground truth, z-up), Lambert-shaded by the sampled face normals.
The input column shows the fused visible depth points, shaded by distance. Columns: input
(visible points), TSDF, ours (the default pipeline `o2recon` where it ran, else the most
complete variant: full, v4, v3, ...), complete ground truth; the method columns name their
normal consistency against the complete ground truth. The bars: F@5cm, Chamfer and the fidelity
figures, then a row of shape figures (normal consistency, made-up precision, hidden recall and
NC).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from o2recon_core.camera import Intrinsics, look_at, project
from o2recon_core.fileio import atomic_path

CELL = 220
BAR_PANEL = (330, 250)
BG = (255, 255, 255)
OURS_ORDER = ("o2recon", "full", "v4", "v3", "v2", "v1")
COLUMN_COLOURS = {"input": (120, 120, 120), "tsdf": (70, 120, 200), "ours": (230, 130, 40), "gt": (80, 160, 90)}
METHOD_COLOURS = [(70, 120, 200), (170, 170, 170), (150, 150, 210), (120, 190, 200), (240, 170, 80),
                  (230, 110, 40), (200, 60, 60)]
SAMPLES = 40_000


def label_font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


def object_camera(center: np.ndarray, radius: float, size: int = CELL) -> tuple[Intrinsics, np.ndarray]:
    """The fixed viewpoint: the object's bounding sphere fills ~85% of a size x size image."""
    az, el = np.radians(-60.0), np.radians(30.0)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    distance = 3.0 * radius
    half_angle = np.arcsin(min(radius / distance, 0.99))
    f = 0.85 * (size / 2) / np.tan(half_angle)
    return Intrinsics(f, f, (size - 1) / 2, (size - 1) / 2, size, size), look_at(center + distance * direction, center)


def splat(points: np.ndarray, shade: np.ndarray, colour: tuple[int, int, int] | np.ndarray, K: Intrinsics,
          pose: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """Nearest-point-wins splat of points with per-point shade in [0, 1] and one colour, or one
    per point ((N, 3)); returns (H, W, 3) uint8."""
    image = np.full((K.height, K.width, 3), BG, np.uint8)
    if len(points) == 0:
        return image
    uv, z = project(points, K, pose)
    offsets = [(du, dv) for du in range(-radius_px, radius_px + 1) for dv in range(-radius_px, radius_px + 1)]
    u = np.concatenate([np.rint(uv[:, 0]) + du for du, _ in offsets])
    v = np.concatenate([np.rint(uv[:, 1]) + dv for _, dv in offsets])
    zz, ss = np.tile(z, len(offsets)), np.tile(shade, len(offsets))
    ok = (zz > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    pix = (v[ok] * K.width + u[ok]).astype(np.int64)
    order = np.lexsort((zz[ok], pix))
    first = np.unique(pix[order], return_index=True)[1]
    nearest = order[first]
    flat = image.reshape(-1, 3)
    colours = np.broadcast_to(np.asarray(colour, np.float64).reshape(-1, 3), (len(points), 3))
    source = np.tile(np.arange(len(points)), len(offsets))[ok][nearest]
    rgb = colours[source] * (0.25 + 0.75 * np.clip(ss[ok][nearest], 0, 1))[:, None]
    flat[pix[nearest]] = np.clip(rgb, 0, 255).astype(np.uint8)
    return image


def surface_points(path: Path, pose: np.ndarray, count: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples of a mesh with their Lambert shade for a headlight at the camera; a point
    cloud file gives its points, shaded by distance."""
    import trimesh

    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        points = np.asarray(loaded.vertices, np.float64)
        return points, point_shade(points, pose)
    points, faces = trimesh.sample.sample_surface(loaded, count, seed=0)
    to_cam = pose[:3, 3] - points
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    return points, np.abs(np.sum(loaded.face_normals[faces] * to_cam, axis=1))


def point_shade(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Nearer points brighter: the input points have no normals."""
    d = np.linalg.norm(points - pose[:3, 3], axis=1)
    span = max(float(d.max() - d.min()), 1e-6) if len(d) else 1.0
    return 1.0 - (d - (d.min() if len(d) else 0.0)) / span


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
