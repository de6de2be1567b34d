"""The in-painting stage for one object: sketches -> depth -> projected masks -> colour -> masks.

`run_inpaint_stage` takes the object's `ObjectViews` and the sketches (by frame id), returns a
copy with in-painted colours and updated masks, saves it into the work folder and writes
`work/inpaint/`: the sketches, in-painted depths (uint16 mm), in-painting masks (sketch or
projected), in-painted colour images and updated masks (one PNG per frame, named by frame id),
`report.json` and `contact_sheet.png`.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np

from o2recon_core import camera
from o2recon_core.camera import Intrinsics
from o2recon_core.fileio import replace_folder, write_image, write_json
from o2recon_core.inpaint.backends import DiffusersInpainter, Inpainter, make_inpainter
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.inpaint.cost import StepMeter
from o2recon_core.inpaint.contact_sheet import (AMODAL_COLOR, PROJECTED_COLOR, SKETCH_COLOR, VISIBLE_COLOR,
                                                FrameTiles, outline, render_contact_sheet, tint)
from o2recon_core.inpaint.depth import DepthInpainting, inpaint_depth, inpaint_upright_depth
from o2recon_core.inpaint.floor import below_floor, estimate_floor
from o2recon_core.inpaint.morphology import dilate, mask_iou, scaled_kernel
from o2recon_core.inpaint.projection import (NO_DEPTH, clean_projected, contradicted, smooth_projected_depth,
                                             source_points, splat_points, unsupported_by)
from o2recon_core.inpaint.prompts import color_prompt, depth_prompt
from o2recon_core.inpaint.trim import trim_sketches
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.scan.seen_through import SeenThrough
from o2recon_core.views import ObjectViews
from o2recon_core.workfolder import claim_work_folder

STAGE = "inpaint"  # progress stages: "inpaint depth", "inpaint masks", "inpaint colour"
SUBFOLDERS = ("sketches", "depth", "masks", "inpainted", "updated")


def variant_name(config: InpaintConfig) -> str:
    """The paper's ablation rows: v1 no in-painting, v2 projected masks, v3 + colour in-painting."""
    if not config.project_masks:
        return "v1"
    return "v3" if config.inpaint_color else "v2"


def _sizes(sizes: tuple[int, ...], width: int, reference: int | None) -> tuple[int, ...]:
    return tuple(scaled_kernel(s, width, reference) for s in sizes)


def _check_sketches(views: ObjectViews, sketches: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    shape = views.visible_masks.shape[1:]
    out = {}
    for frame, mask in sketches.items():
        if int(frame) not in views.frame_ids:
            raise ValueError(f"sketch for frame {frame}, which is not one of the object's views")
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != shape:
            raise ValueError(f"sketch for frame {frame} has shape {mask.shape}, the views {shape}")
        out[int(frame)] = mask
    return out


class _Timer:
    """Wall time per named step, for the report."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = round(self.seconds.get(name, 0.0) + now - self._start, 4)
        self._start = now


def _seen_through_pixels(depth: np.ndarray, region: np.ndarray, K: Intrinsics, pose: np.ndarray,
                         seen: SeenThrough, margin: float) -> np.ndarray:
    """Pixels of `region` whose point at `depth` two of the scan's frames saw through."""
    points, pix = camera.backproject_depth(depth, K, pose, mask=region)
    out = np.zeros(region.shape, bool)
    if len(points):
        empty = seen.empty(points, margin)
        out[pix[empty, 0], pix[empty, 1]] = True
    return out


def _surface_flags(config: InpaintConfig, floor: float | None, up: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """Which source points the surface check applies to (None: all of them)."""
    if config.surface_check == "all":
        return None
    if config.surface_check == "off" or floor is None:
        return np.zeros(len(points), bool)
    return np.abs(points @ up - floor) < config.floor_band_m


def _surface_pixels(config: InpaintConfig, floor: float | None, up: np.ndarray, depth: np.ndarray,
                    visible: np.ndarray, K: Intrinsics, pose: np.ndarray) -> np.ndarray | None:
    """A sketched frame's pixels where the surface check applies: not the object (and at floor height)."""
    if config.surface_check == "off":
        return None
    other = ~visible
    if config.surface_check == "floor":
        if floor is None:
            return None
        points, pix = camera.backproject_depth(depth, K, pose, other)
        near = np.zeros_like(other)
        near[pix[:, 0], pix[:, 1]] = np.abs(points @ up - floor) < config.floor_band_m
        other = near
    return other


def _sketch_supports(views: ObjectViews, sketches: dict[int, np.ndarray],
                     config: InpaintConfig) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per sketched frame, (its sketch OR visible mask grown by the tolerance, its pose): where that
    frame says the object may be, for `unsupported_by`."""
    index = {f: i for i, f in enumerate(views.frame_ids)}
    tolerance = _sizes((config.consensus_tolerance,), views.intrinsics.width, config.kernel_reference_width)
    return {f: (dilate(sketch | views.visible_masks[index[f]], tolerance), views.poses[index[f]])
            for f, sketch in sketches.items()}


def _depth_fill_names(views: ObjectViews, sketches: dict[int, np.ndarray], config: InpaintConfig) -> list[str]:
    """The parametrisations each sketched frame's depth is in-painted in (`config.depth_fill`)."""
    index = {f: i for i, f in enumerate(views.frame_ids)}
    if not all(camera.level_forward(views.poses[index[f]], views.up) is not None for f in sketches):
        return ["depth"]  # a camera looking straight down has no level range
    return {"depth": ["depth"], "upright": ["upright"], "select": ["depth", "upright"]}[config.depth_fill]


def _depth_fills(views: ObjectViews, sketches: dict[int, np.ndarray], backend: Inpainter, config: InpaintConfig,
                 reporter: Reporter) -> dict[int, dict[str, DepthInpainting]]:
    """Per sketched frame, its depth in-painting in each parametrisation `config.depth_fill` asks for."""
    K, index = views.intrinsics, {f: i for i, f in enumerate(views.frame_ids)}
    names = _depth_fill_names(views, sketches, config)
    dilations = _sizes(config.depth_fill_dilations, K.width, config.kernel_reference_width)
    prompt = depth_prompt(views.label)
    fills: dict[int, dict[str, DepthInpainting]] = {}
    step, total = 0, len(sketches) * len(names)
    for n, (frame, sketch) in enumerate(sorted(sketches.items())):
        i, seed = index[frame], config.seed + 1000 * n
        args = (views.depths[i], views.visible_masks[i], sketch)
        fills[frame] = {}
        for name in names:
            fills[frame][name] = (inpaint_depth(*args, backend, prompt, config.depth_samples, seed, dilations)
                                  if name == "depth" else
                                  inpaint_upright_depth(*args, K, views.poses[i], backend, prompt,
                                                        config.depth_samples, seed, dilations, views.up))
            step += 1
            reporter.progress(f"{STAGE} depth", step, total, message=f"frame {frame} ({name})")
    return fills


def _choose_depth_fill(views: ObjectViews, sketches: dict[int, np.ndarray],
                       fills: dict[int, dict[str, DepthInpainting]], config: InpaintConfig) -> dict:
    """The parametrisation whose sketched points the other sketched frames contradict least.

    Each candidate's hidden points (sketch minus visible, with depth) are projected into the
    other sketched frames (`unsupported_by`); the share that lands outside those frames' sketch
    and visible masks is its score. Ties, one sketch, or one candidate: the first ('depth').
    """
    names = list(next(iter(fills.values())))
    if len(names) == 1 or len(sketches) < 2:
        return {"chosen": names[0], "unsupported": None}
    K, index = views.intrinsics, {f: i for i, f in enumerate(views.frame_ids)}
    support = _sketch_supports(views, sketches, config)
    scores = {}
    for name in names:
        bad = total = 0
        for frame, sketch in sketches.items():
            i = index[frame]
            depth = fills[frame][name].depth
            hidden = sketch & ~views.visible_masks[i] & (depth > 0)
            others = [s for f, s in support.items() if f != frame]
            bad += int(unsupported_by(depth, hidden, K, views.poses[i], others).sum())
            total += int(hidden.sum())
        scores[name] = bad / max(total, 1)
    chosen = min(names, key=lambda name: scores[name])  # min keeps the first of equals
    return {"chosen": chosen, "unsupported": {k: round(v, 4) for k, v in scores.items()}}


def _keep_consensus(views: ObjectViews, sketches: dict[int, np.ndarray], masks: np.ndarray, depths: dict,
                    config: InpaintConfig) -> None:
    """Drop from each sketched frame's mask the pixels another sketched frame rules out (in place).

    Judged against the other frames' own sketches (not their already-trimmed masks), so the
    result does not depend on the order of the frames.
    """
    K, index = views.intrinsics, {f: i for i, f in enumerate(views.frame_ids)}
    support = _sketch_supports(views, sketches, config)
    for frame in sketches:
        i = index[frame]
        others = [s for f, s in support.items() if f != frame]
        spill = unsupported_by(depths[frame]["depth"], masks[i] & ~views.visible_masks[i], K, views.poses[i], others)
        depths[frame]["consensus_dropped"] = int(spill.sum())
        masks[i] &= ~spill


def _inpaint_masks(views: ObjectViews, sketches: dict[int, np.ndarray], backend: Inpainter,
                   config: InpaintConfig, reporter: Reporter,
                   timer: _Timer) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Per frame the region to in-paint: the (depth-checked) sketch, or the cleaned projected mask;
    and, when the level-range fill was kept, the depth estimated there (the in-painted depth of a
    sketched frame, the smoothed z-buffer of the projected points elsewhere; 0 = none), else None.

    Only the level-range estimate feeds the depth normal prior: its fronts are vertical by
    construction, the prior the choice accepted; a z-depth fill's surfaces tilt towards the
    camera, which no hidden face has reason to do."""
    K, W = views.intrinsics, views.intrinsics.width
    ref = config.kernel_reference_width
    margin = config.free_space_margin_m
    index = {f: i for i, f in enumerate(views.frame_ids)}
    masks = np.zeros_like(views.visible_masks)
    up = views.up
    floor = estimate_floor(views, up) if config.floor_check else None
    if floor is None and config.floor_check:  # the scan's floor, where the object's frames show none
        floor = views.floor
    details: dict = {"depth": {}, "projection": {}, "floor": floor}
    sources = []
    fills = _depth_fills(views, sketches, backend, config, reporter)
    details["depth_fill"] = _choose_depth_fill(views, sketches, fills, config)
    if details["depth_fill"]["unsupported"]:
        reporter.log("depth fill: " + details["depth_fill"]["chosen"] + " (share of sketched points the other "
                     "sketches rule out: " + ", ".join(f"{k} {v:.3f}" for k, v in
                                                       details["depth_fill"]["unsupported"].items()) + ")")
    depths = np.zeros(views.depths.shape, np.float32) if details["depth_fill"]["chosen"] == "upright" else None
    for frame, sketch in sorted(sketches.items()):
        i = index[frame]
        result = fills[frame][details["depth_fill"]["chosen"]]
        own = sketch.copy()
        if config.free_space_check:  # sketched pixels whose own sensor sees through them or another surface
            other = _surface_pixels(config, floor, up, result.depth, views.visible_masks[i], K, views.poses[i])
            own &= ~((result.depth > 0) & contradicted(result.depth, views.depths[i], margin, other))
        if floor is not None:  # spilled below the object's base, behind an occluder
            own &= ~below_floor(result.depth, own, K, views.poses[i], floor, config.floor_margin_m, up)
        masks[i] = own
        details["depth"][frame] = {"depth": result.depth, "valid_counts": result.valid_counts,
                                   "chosen": result.chosen, "sketch_pixels": int(sketch.sum())}
    if config.sketch_consensus and len(sketches) > 1:
        _keep_consensus(views, sketches, masks, details["depth"], config)
    for frame in sorted(sketches):
        i, depth = index[frame], details["depth"][frame]["depth"]
        details["depth"][frame]["sketch_kept"] = int(masks[i].sum())
        if depths is not None:
            depths[i] = np.where(masks[i] & ~views.visible_masks[i], depth, 0.0)
        lifted = masks[i]
        if config.scan_free_space and views.seen_through is not None:
            # the sketch stays (it is the user's word on this frame); its depth there is a guess,
            # and the points the scan saw through are not projected into the other frames
            empty = _seen_through_pixels(depth, masks[i] & ~views.visible_masks[i], K, views.poses[i],
                                         views.seen_through, margin)
            details["depth"][frame]["seen_through_px"] = int(empty.sum())
            lifted = masks[i] & ~empty
        points, size_m = source_points(depth, lifted | views.visible_masks[i], K, views.poses[i])
        sources.append((points, size_m, _surface_flags(config, floor, up, points)))
    timer.lap("depth_inpainting")
    clean = _sizes(config.clean_dilations, W, ref)
    context = _sizes(config.context_dilations, W, ref)
    targets = [i for i, f in enumerate(views.frame_ids) if f not in sketches]
    max_hole = int(config.max_hole_fraction * K.width * K.height)
    for step, i in enumerate(targets):
        hit = np.zeros(views.visible_masks.shape[1:], bool)
        zbuf = np.full(hit.shape, NO_DEPTH, np.float32)
        sensor = views.depths[i] if config.free_space_check else None
        other = ~views.visible_masks[i] if config.surface_check != "off" else None
        stats = {"behind": 0, "rejected": 0}
        for points, size_m, flags in sources:
            splat = splat_points(points, size_m, K, views.poses[i], sensor, margin, config.max_splat, other, flags)
            hit |= splat.hit
            zbuf = np.minimum(zbuf, splat.zbuf)
            stats["behind"] += splat.behind
            stats["rejected"] += splat.rejected
        masks[i] = clean_projected(hit, zbuf, views.visible_masks[i], sensor, config.majority_min_count,
                                   clean, context, margin, max_hole, config.surface_check == "all")
        if depths is not None:
            depths[i] = smooth_projected_depth(zbuf, masks[i] & ~views.visible_masks[i])
        details["projection"][views.frame_ids[i]] = stats
        reporter.progress(f"{STAGE} masks", step + 1, len(targets), message=f"frame {views.frame_ids[i]}")
    timer.lap("mask_projection")
    return masks, depths, details


def _inpaint_colors(views: ObjectViews, masks: np.ndarray, backend: Inpainter, config: InpaintConfig,
                    reporter: Reporter) -> tuple[np.ndarray, np.ndarray]:
    """In-painted colour images and the kept in-painted pixels (not dark, outside the visible mask)."""
    prompt = color_prompt(views.label)
    images = views.colors.copy()
    kept = np.zeros_like(masks)
    frames = [i for i in range(len(views)) if masks[i].any()]
    for step, i in enumerate(frames):
        visible = views.visible_masks[i]
        masked = np.where(visible[..., None], views.colors[i], 0).astype(np.uint8)
        painted = backend.inpaint(masked, masks[i], prompt, config.seed + i)
        grey = painted.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        kept[i] = masks[i] & ~visible & (grey >= config.dark_threshold)
        images[i][kept[i]] = painted[kept[i]]  # real observations are never overwritten
        reporter.progress(f"{STAGE} colour", step + 1, len(frames), message=f"frame {views.frame_ids[i]}")
    return images, kept


def _frame_tiles(views: ObjectViews, i: int, sketched: bool, mask: np.ndarray, colors: np.ndarray,
                 updated: np.ndarray, amodal: np.ndarray | None, ious: dict | None) -> FrameTiles:
    original = views.colors[i]
    overlay = outline(tint(original, mask, SKETCH_COLOR if sketched else PROJECTED_COLOR),
                      views.visible_masks[i], VISIBLE_COLOR)
    mask_img = np.repeat((updated[i].astype(np.uint8) * 255)[..., None], 3, axis=2)
    if amodal is not None:
        mask_img = outline(mask_img, amodal[i], AMODAL_COLOR)
    title = f"frame {views.frame_ids[i]}" + (" (sketched)" if sketched else "")
    if ious is not None:
        title += f"  IoU {ious['visible']:.2f} -> {ious['updated']:.2f}"
    return FrameTiles(title, [("original", original), ("sketch" if sketched else "projected mask", overlay),
                              ("in-painted", colors[i]), ("updated mask", mask_img)])


def _step_meter(backend: Inpainter, views: ObjectViews, sketches: dict[int, np.ndarray], config: InpaintConfig,
                reporter: Reporter) -> StepMeter | None:
    """A diffusion backend's step counter for this stage (`inpaint/cost.py`), started; else None.
    Planned calls: every depth sample of every fill, and (until the masks are known) every frame."""
    if not isinstance(backend, DiffusersInpainter):
        return None
    calls = {"depth": len(sketches) * len(_depth_fill_names(views, sketches, config)) * config.depth_samples,
             "colour": len(views) if config.inpaint_color else 0}
    backend.meter = StepMeter(reporter, config, str(backend.device), calls)
    backend.meter.start()
    return backend.meter


def _write_frame_folders(out: Path, images: dict[str, dict[int, np.ndarray]]) -> None:
    """The per-frame PNGs, `images[subfolder][frame]`, each folder written beside its old self and
    swapped in whole: the folders show only this run, and a failed run never deletes the previous
    one's files, among them the sketches a re-run may be reading (`--sketch WORK/inpaint/sketches`)."""
    for sub in SUBFOLDERS:
        staging = out / f".{sub}.new"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for frame, image in images.get(sub, {}).items():
            write_image(staging / f"{frame}.png", image)
    for sub in SUBFOLDERS:
        replace_folder(out / f".{sub}.new", out / sub)


def run_inpaint_stage(views: ObjectViews, sketches: dict[int, np.ndarray], work: Path, config: InpaintConfig,
                      reporter: Reporter = QUIET, amodal: np.ndarray | None = None) -> ObjectViews:
    """In-paint one object's views; see the module docstring for what is written under `work`
    (claimed for the stage: `workfolder.claim_work_folder`)."""
    config.validate()
    with claim_work_folder(work):
        return _inpaint_stage(views, sketches, Path(work), config, reporter, amodal)


def _inpaint_stage(views: ObjectViews, sketches: dict[int, np.ndarray], work: Path, config: InpaintConfig,
                   reporter: Reporter, amodal: np.ndarray | None) -> ObjectViews:
    out = work / "inpaint"
    painted = _check_sketches(views, sketches)  # what is written back: the sketches as painted
    trim = trim_sketches(views, painted, config.sketch_trim_rule, config.sketch_trim, config.free_space_margin_m)
    sketches = trim.sketches
    if amodal is not None:
        amodal = np.asarray(amodal, dtype=bool)
        if amodal.shape != views.visible_masks.shape:
            raise ValueError(f"amodal masks {amodal.shape} do not match the views {views.visible_masks.shape}")
    timer = _Timer()
    variant = variant_name(config)
    masks = np.zeros_like(views.visible_masks)
    hidden_depths = None
    colors, kept = views.colors, np.zeros_like(masks)
    details: dict = {"depth": {}, "depth_fill": None, "projection": {}, "floor": None}
    backend_name = "none"
    if config.project_masks and sketches:
        backend = make_inpainter(config)
        backend_name = backend.name
        timer.lap("load_backend")
        reporter.log(f"in-painting {views.label!r} (object {views.object_id}) with the {backend.name} backend, "
                     f"{len(sketches)} sketched frame(s), variant {variant}")
        meter = _step_meter(backend, views, sketches, config, reporter)
        masks, hidden_depths, details = _inpaint_masks(views, sketches, backend, config, reporter, timer)
        if config.inpaint_color:
            if meter is not None:
                meter.enter("colour", int(masks.reshape(len(masks), -1).any(axis=1).sum()))
            colors, kept = _inpaint_colors(views, masks, backend, config, reporter)
            timer.lap("color_inpainting")
            updated = views.visible_masks | kept
        else:
            updated = views.visible_masks | masks
    else:
        reporter.log(f"variant {variant}: no in-painting" if sketches else
                     "no sketches (no frame hides enough of the object to sketch): masks stay as seen")
        updated = views.visible_masks.copy()

    frame_ious: dict[int, dict] = {}
    if amodal is not None:
        for i, f in enumerate(views.frame_ids):
            frame_ious[f] = {"visible": mask_iou(views.visible_masks[i], amodal[i]),
                             "updated": mask_iou(updated[i], amodal[i]), "sketched": f in sketches}
    unsketched = [v for v in frame_ious.values() if not v["sketched"]]
    summary = None
    if unsketched:
        summary = {key: float(np.mean([v[key] for v in unsketched])) for key in ("visible", "updated")}

    images: dict[str, dict[int, np.ndarray]] = {sub: {} for sub in SUBFOLDERS}
    for i, f in enumerate(views.frame_ids):
        if f in sketches:
            images["sketches"][f] = painted[f]
            if f in details["depth"]:
                mm = np.clip(np.round(details["depth"][f]["depth"] * 1000.0), 0, 65535).astype(np.uint16)
                images["depth"][f] = mm
        if masks[i].any():
            images["masks"][f] = masks[i]
        if kept[i].any():
            images["inpainted"][f] = colors[i]
        images["updated"][f] = updated[i]
    _write_frame_folders(out, images)
    sheet = render_contact_sheet([
        _frame_tiles(views, i, f in sketches, masks[i], colors, updated, amodal, frame_ious.get(f))
        for i, f in enumerate(views.frame_ids)])
    write_image(out / "contact_sheet.png", sheet)
    timer.lap("write_outputs")

    info = {**views.info, "stage": STAGE,
            "inpaint": {"variant": variant, "backend": backend_name, "sketched_frames": sorted(sketches),
                        "settings": config.to_dict()}}
    if hidden_depths is not None:  # only behind the pixels the refinement kept
        hidden_depths = np.where(updated & ~views.visible_masks, hidden_depths, 0.0).astype(np.float32)
    result = dataclasses.replace(views, colors=colors, updated_masks=updated, inpainted_depths=hidden_depths,
                                 info=info)
    report = {
        "object_id": views.object_id, "label": views.label, "variant": variant, "backend": backend_name,
        "sketched_frames": sorted(sketches), "timings_s": timer.seconds,
        "selection_rule": views.info.get("selection_rule"),
        "added_for_sketches": views.info.get("added_for_sketches", []),
        "total_s": round(sum(timer.seconds.values()), 3),
        "depth_inpainting": {f: {k: v for k, v in d.items() if k != "depth"} for f, d in details["depth"].items()},
        "sketch_trim": {"rule": trim.rule, "radius_px": trim.radius_px, "background_px": trim.background_px,
                        "kept_px": {f: int(m.sum()) for f, m in sketches.items()}},
        "depth_fill": details["depth_fill"], "projection": details["projection"],
        "up": [float(c) for c in views.up], "up_estimate": views.info.get("up_estimate"), "floor": details["floor"],
        "pixels": {"visible": int(views.visible_masks.sum()), "updated": int(updated.sum())},
        "iou": {"frames": frame_ious, "mean_unsketched": summary},
        "settings": config.to_dict(),
    }
    write_json(out / "report.json", report)
    result.save(work)  # last: complete views mean a finished stage (what a resume reuses)
    reporter.result(stage=STAGE, work=str(work), report=str(out / "report.json"),
                    contact_sheet=str(out / "contact_sheet.png"), variant=variant, backend=backend_name,
                    mean_iou_unsketched=summary)
    return result
