"""Synthetic ScanNet-format scenes with exact ground truth: `generate_scene`.

A seeded room with furniture that hides other furniture (layout.py), a hand-held-like camera
path (trajectory.py), an exact ray caster (render.py), a structured-light noise model
(noise.py), and the export layout plus `gt/` (writer.py, groundtruth.py). See docs/synth.md.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from o2recon_core.camera import Intrinsics
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.synth.groundtruth import Occlusion, VisibleSurface
from o2recon_core.synth.labels import LABEL_ID, LABELS
from o2recon_core.synth.layout import Layout, make_layout
from o2recon_core.synth.noise import ColorNoise, DepthNoise, depth_to_millimetres
from o2recon_core.synth.render import Renderer
from o2recon_core.synth.trajectory import camera_path, invalid_frames
from o2recon_core.synth.writer import META, SceneWriter

__all__ = ["generate_scene", "describe_scene", "SynthSettings", "settings_for"]

COLOR_K = Intrinsics(1170.19, 1170.19, 647.75, 483.75, 1296, 968)
DEPTH_K = Intrinsics(577.870605, 577.870605, 319.5, 239.5, 640, 480)


@dataclass(frozen=True)
class SynthSettings:
    color: Intrinsics
    depth: Intrinsics
    n_frames: int
    n_invalid_poses: int
    gt_face_size: float  # edge length of the faces whose visibility is tested, metres


def settings_for(small: bool) -> SynthSettings:
    """ScanNet resolutions by default; --small: 1/4 colour, 1/4 depth, ~1/3 of the frames."""
    if small:
        return SynthSettings(COLOR_K.scaled(324, 242), DEPTH_K.scaled(160, 120), 26, 2, 0.05)
    return SynthSettings(COLOR_K, DEPTH_K, 80, 4, 0.025)


def _nyu40class(label_id: int) -> str:
    return next(row.nyu40class for row in LABELS if row.id == label_id)


def generate_scene(out: Path, seed: int, small: bool = False, noise: bool = True,
                   reporter: Reporter = QUIET) -> Path:
    """Render a scene into `out` (ScanNet export layout + `gt/` + scene_meta.json) and return `out`.

    Same seed, same files. The geometry and camera path do not depend on `noise`: a clean and
    a noisy scene of one seed differ only by the sensor model.
    """
    start = time.monotonic()
    out = Path(out)
    cfg = settings_for(small)
    layout_ss, path_ss, noise_ss = np.random.SeedSequence(seed).spawn(3)
    layout = make_layout(np.random.default_rng(layout_ss))
    path_rng = np.random.default_rng(path_ss)
    poses = camera_path(path_rng, layout.room, cfg.n_frames)
    invalid = set(invalid_frames(path_rng, cfg.n_frames, cfg.n_invalid_poses))
    frame_rngs = [np.random.default_rng(s) for s in noise_ss.spawn(cfg.n_frames)]
    depth_noise, color_noise = DepthNoise(), ColorNoise()

    writer = SceneWriter(out)
    writer.intrinsics(cfg.color, cfg.depth)
    writer.labels()
    renderer = Renderer(layout)
    complete = {obj.instance_id: obj.mesh() for obj in layout.objects}
    for obj_id, mesh in complete.items():
        writer.mesh("complete", obj_id, mesh)
    visible = VisibleSurface(complete, cfg.gt_face_size)
    occlusion = Occlusion()
    depth_range = (depth_noise.min_range_m, depth_noise.max_range_m)

    for i, pose in enumerate(poses):
        hits_c = renderer.cast(cfg.color, pose, amodal=True)
        hits_d = renderer.cast(cfg.depth, pose)
        color = renderer.shade(hits_c)
        depth = hits_d.depth
        if noise:
            depth = depth_noise.apply(depth, hits_d.view_cosine, frame_rngs[i])
            color = color_noise.apply(color, frame_rngs[i])
        written_pose = np.full((4, 4), -np.inf) if i in invalid else pose
        writer.frame(i, color, depth_to_millimetres(depth), written_pose, hits_c.instance, hits_c.label)
        amodal = hits_c.amodal or {}
        for obj_id, mask in amodal.items():
            if mask.any():
                writer.amodal(obj_id, i, mask)
        if i not in invalid:
            occlusion.observe(hits_c.instance, amodal)
            visible.observe(renderer, cfg.depth, pose, depth_range)
        reporter.progress("synth", i + 1, cfg.n_frames, message=f"frame {i}")

    objects = []
    for obj in layout.objects:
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
    writer.meta(_meta(seed, small, noise, cfg, layout, objects, sorted(invalid), depth_noise, color_noise))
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
