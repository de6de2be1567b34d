"""Scene generation speed: a default (ScanNet resolution) and a --small scene.

    .venv/bin/python benchmarks/bench_synth.py [--seed 0] [--skip-default] [--workers N]

Prints, per scene: wall and CPU seconds, frames, seconds per frame, MB written, and the CPU
seconds spent in the stages (ray casting, shading, noise, visibility ground truth, file
writing), measured by wrapping those functions. Other processes on the machine distort wall
times (the load average is printed with them), CPU times much less: compare those. To check
that a speed-up changed no scene, generate one before and after and run
`benchmarks/compare_outputs.py BEFORE AFTER`.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from o2recon_core import synth
from o2recon_core.synth import generate_scene
from o2recon_core.synth.groundtruth import VisibleSurface
from o2recon_core.synth.noise import ColorNoise, DepthNoise
from o2recon_core.synth.render import Renderer
from o2recon_core.synth.writer import SceneWriter

STAGES: dict[str, tuple[type, str]] = {
    "ray casting": (Renderer, "cast"),
    "shading": (Renderer, "shade"),
    "depth noise": (DepthNoise, "apply"),
    "colour noise": (ColorNoise, "apply"),
    "visibility gt": (VisibleSurface, "observe"),
    "frame files": (SceneWriter, "frame"),
    "amodal files": (SceneWriter, "amodal"),
    "mesh files": (SceneWriter, "mesh"),
}


@contextmanager
def stage_timers() -> Iterator[dict[str, float]]:
    """Temporarily wrap the stage functions to sum their CPU time."""
    totals: dict[str, float] = defaultdict(float)
    saved = []
    for name, (cls, attr) in STAGES.items():
        original: Callable = getattr(cls, attr)
        saved.append((cls, attr, original))

        def timed(*args, _orig=original, _name=name, **kwargs):
            t = time.process_time()
            try:
                return _orig(*args, **kwargs)
            finally:
                totals[_name] += time.process_time() - t

        setattr(cls, attr, timed)
    try:
        yield totals
    finally:
        for cls, attr, original in saved:
            setattr(cls, attr, original)


def folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def bench(seed: int, small: bool, workers: int) -> None:
    """One process with the stage breakdown; then, with `workers` > 1, the wall time the frame
    workers give (their CPU is spent in other processes, so no breakdown)."""
    cfg = synth.settings_for(small)
    name = "small" if small else "default"
    for n in (1, workers) if workers > 1 else (1,):
        with tempfile.TemporaryDirectory() as tmp, stage_timers() as totals:
            out = Path(tmp) / "scene"
            wall, cpu = time.perf_counter(), time.process_time()
            generate_scene(out, seed=seed, small=small, workers=n)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            mb = folder_mb(out)
        print(f"{name:8s} colour {cfg.color.width}x{cfg.color.height} depth {cfg.depth.width}x{cfg.depth.height}, "
              f"{n} process{'es' if n > 1 else ''}: {wall:.1f} s wall, {cpu:.1f} s CPU in this process, "
              f"{cfg.n_frames} frames, {wall / cfg.n_frames:.2f} s/frame, {mb:.1f} MB written "
              f"(load average {os.getloadavg()[0]:.1f})")
        if n == 1:
            print("         CPU: " + ", ".join(f"{k} {v:.1f} s" for k, v in totals.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-default", action="store_true", help="time only the --small scene")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="frame workers for the second timing of each scene (default: every core)")
    args = ap.parse_args()
    bench(args.seed, small=True, workers=args.workers)
    if not args.skip_default:
        bench(args.seed, small=False, workers=args.workers)


if __name__ == "__main__":
    main()
