"""Synthetic ScanNet-format scenes with exact ground truth: `generate_scene`.

A seeded room with furniture that hides other furniture (layout.py), a hand-held-like camera
path (trajectory.py), an exact ray caster (render.py), a structured-light noise model
(noise.py), and the export layout plus `gt/` (writer.py, groundtruth.py). See docs/synth.md.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

from o2recon_core.progress import QUIET, Reporter
from o2recon_core.synth.frames import ScenePlan, default_workers, render_frames
from o2recon_core.synth.labels import LABEL_ID, LABELS
from o2recon_core.synth.layout import Layout
from o2recon_core.synth.noise import ColorNoise, DepthNoise
from o2recon_core.synth.settings import SynthSettings, settings_for
from o2recon_core.synth.shapes import is_curved
from o2recon_core.synth.writer import META, SceneWriter

__all__ = ["generate_scene", "describe_scene", "curved_object_ids", "SynthSettings", "settings_for"]


def _nyu40class(label_id: int) -> str:
    return next(row.nyu40class for row in LABELS if row.id == label_id)


def generate_scene(out: Path, seed: int, small: bool = False, noise: bool = True,
                   reporter: Reporter = QUIET, workers: int | None = None) -> Path:
    """Render a scene into `out` (ScanNet export layout + `gt/` + scene_meta.json) and return `out`.

    Same seed, same files, whatever `workers` (processes rendering frames; default: every core
    for a full-size scene, one for a small one). The geometry and camera path do not depend on
    `noise`: a clean and a noisy scene of one seed differ only by the sensor model.
    """
    start = time.monotonic()
    out = Path(out)
    plan = ScenePlan.from_seed(seed, small, noise)
    cfg = plan.settings
    writer = SceneWriter(out)
    writer.intrinsics(cfg.color, cfg.depth)
    writer.labels()
    complete = plan.complete_meshes()
    for obj_id, mesh in complete.items():
        writer.mesh("complete", obj_id, mesh)
    visible, occlusion = render_frames(
        plan, out, complete, default_workers(small) if workers is None else workers,
        lambda done, total: reporter.progress("synth", done, total))

    objects = []
    for obj in plan.layout.objects:
        oid = obj.instance_id
        if visible.seen_fraction(oid) > 0:  # no file for an object no frame saw (an empty PLY loads as a Scene)
            writer.mesh("visible", oid, visible.visible_mesh(oid))
        label_id = LABEL_ID[obj.category]
        objects.append({
            "id": oid, "label": obj.category, "label_id": label_id, "category": obj.category, "variant": obj.variant,
            "nyu40class": _nyu40class(label_id),
            "world_box": obj.bounds().tolist(), "position": obj.position.tolist(), "yaw": float(obj.yaw),
            "occlusion": round(occlusion.ratio(oid), 4), "seen_surface": round(visible.seen_fraction(oid), 4),
            "frames_visible": occlusion.frames.get(oid, 0),
        })
    writer.meta(_meta(seed, small, noise, cfg, plan.layout, objects, sorted(plan.invalid), DepthNoise(), ColorNoise()))
    reporter.result(scene=str(out), frames=cfg.n_frames, objects=objects, seconds=round(time.monotonic() - start, 2))
    return out


def _meta(seed: int, small: bool, noise: bool, cfg: SynthSettings, layout: Layout, objects: list[dict],
          invalid: list[int], depth_noise: DepthNoise, color_noise: ColorNoise) -> dict:
    room = layout.room
    return {
        "generator": "o2recon synth",
        "seed": seed,
        "settings": {
            "small": small, "noise": noise, "n_frames": cfg.n_frames, "invalid_pose_frames": invalid,
            "color_intrinsics": asdict(cfg.color), "depth_intrinsics": asdict(cfg.depth),
            "gt_face_size_m": cfg.gt_face_size,
            "depth_noise": depth_noise.settings() if noise else None,
            "color_noise": color_noise.settings() if noise else None,
        },
        "room": {"size": [room.width, room.depth, room.height], "background_instance": 0},
        "objects": objects,
        "gt": {
            "complete": "gt/complete/<id>.ply: closed mesh of the union of the object's parts (world, metres)",
            "visible": "gt/visible/<id>.ply: faces of the subdivided complete mesh seen unoccluded by a valid depth frame within range (absent if none)",
            "amodal": "gt/amodal/<id>/<frame>.png: uint8 0/255 full silhouette on the instance-image grid, frames where non-empty",
        },
    }


def describe_scene(scene: Path, seconds: float | None = None) -> str:
    """One paragraph for people: frames, resolutions, noise, and each object with how hidden it is."""
    meta = json.loads((Path(scene) / META).read_text())
    st = meta["settings"]
    c, d = st["color_intrinsics"], st["depth_intrinsics"]
    took = f" in {seconds:.1f} s" if seconds is not None else ""
    objs = "; ".join(f"{o['id']} {o['label']} (hidden {100 * o['occlusion']:.0f}% of its in-view silhouette, "
                     f"{100 * o['seen_surface']:.0f}% of its surface seen, in {o['frames_visible']} frames)"
                     for o in meta["objects"])
    return (f"Wrote {scene}{took}: seed {meta['seed']}, {st['n_frames']} frames "
            f"({len(st['invalid_pose_frames'])} with invalid poses), colour {c['width']}x{c['height']}, "
            f"depth {d['width']}x{d['height']}, sensor noise {'on' if st['noise'] else 'off'}. "
            f"{len(meta['objects'])} objects: {objs}. Ground truth in {Path(scene) / 'gt'}.")


def curved_object_ids(scene: Path) -> set[int]:
    """Ids of a generated scene's curved objects (round or soft variants, by its scene_meta.json);
    none for a scan that is not a generated scene."""
    path = Path(scene) / META
    if not path.is_file():
        return set()
    return {int(o["id"]) for o in json.loads(path.read_text())["objects"]
            if is_curved(o.get("category", o["label"]), o.get("variant", ""))}
