"""Timing of the scan readers and object selection at ScanNet's resolutions.

Writes a throw-away scene (colour and labels 1296x968, depth 640x480, blocky objects), then
times open_scene, list_objects and load_object_views, for both the export folder and a .sens.
Run: .venv/bin/python benchmarks/scan_objects.py [--frames 60]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np

from o2recon_core.camera import Intrinsics, look_at
from o2recon_core.objects import list_objects, load_object_views
from o2recon_core.scan import open_scene, write_sens

COLOR_K = Intrinsics(1170.19, 1170.19, 647.75, 483.75, 1296, 968)
DEPTH_K = Intrinsics(577.59, 578.73, 318.91, 242.68, 640, 480)


def _frame(i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    color = rng.integers(0, 255, (968, 1296, 3), dtype=np.uint8)
    depth = np.full((480, 640), 2500, np.uint16)
    inst = np.zeros((968, 1296), np.uint8)
    label = np.zeros((968, 1296), np.uint16)
    for oid in range(1, 16):  # 15 objects drifting across the image
        x = int((oid * 83 + i * 7) % 1000)
        y = int((oid * 57) % 700)
        inst[y:y + 240, x:x + 260] = oid
        label[y:y + 240, x:x + 260] = oid * 3
    angle = i / 10.0
    pose = look_at(np.array([2 * np.cos(angle), 2 * np.sin(angle), 1.5]), np.zeros(3))
    return color, depth, inst, label, pose


def _png(a: np.ndarray) -> bytes:
    return cv2.imencode(".png", a)[1].tobytes()


def write_scene(root: Path, n: int) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    for sub in ("color", "depth", "pose", "instance-filt", "label-filt", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for name, K in (("intrinsic_color.txt", COLOR_K), ("intrinsic_depth.txt", DEPTH_K)):
        M = np.eye(4)
        M[:3, :3] = K.matrix
        np.savetxt(root / "intrinsic" / name, M)
    frames = [_frame(i, rng) for i in range(n)]
    for i, (color, depth, inst, label, pose) in enumerate(frames):
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), color[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{i}.png"), depth)
        cv2.imwrite(str(root / "instance-filt" / f"{i}.png"), inst)
        cv2.imwrite(str(root / "label-filt" / f"{i}.png"), label)
        np.savetxt(root / "pose" / f"{i}.txt", pose)
    sens = root.parent / "raw" / "raw.sens"
    sens.parent.mkdir()
    write_sens(sens, COLOR_K, DEPTH_K, ((c, d, p) for c, d, _, _, p in frames))
    with zipfile.ZipFile(sens.with_name("raw_2d-instance-filt.zip"), "w") as zi, \
            zipfile.ZipFile(sens.with_name("raw_2d-label-filt.zip"), "w") as zl:
        for i, (_, _, inst, label, _) in enumerate(frames):
            zi.writestr(f"instance-filt/{i}.png", _png(inst))
            zl.writestr(f"label-filt/{i}.png", _png(label))
    return root, sens


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        export, sens = write_scene(Path(tmp) / "export", args.frames)
        for name, path in (("export", export), ("sens", sens)):
            t0, c0 = time.perf_counter(), time.process_time()
            scene = open_scene(path)
            t1, c1 = time.perf_counter(), time.process_time()
            objects = list_objects(scene)
            t2, c2 = time.perf_counter(), time.process_time()
            views = load_object_views(scene, max(objects, key=lambda o: o.frames).id)
            t3, c3 = time.perf_counter(), time.process_time()
            print(f"{name}: {args.frames} frames, {len(objects)} objects; open {1000 * (t1 - t0):.0f} ms; "
                  f"list_objects {1000 * (t2 - t1) / args.frames:.1f} ms/frame "
                  f"({1000 * (c2 - c1) / args.frames:.1f} ms CPU); load_object_views {t3 - t2:.2f} s "
                  f"({c3 - c2:.2f} s CPU) for {len(views)} views")


if __name__ == "__main__":
    main()
