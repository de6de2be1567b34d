"""Reconstruction speed: field evaluation with autograd vs finite-difference gradients, and
seconds per training iteration for each preset, on an analytic sphere (no scene needed).

    .venv/bin/python benchmarks/bench_train.py [--threads 2] [--points 8192] [--iters 10]

Prints one line per measurement. Other processes on the machine distort the figures: the load
average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from recon_helpers import sphere_views  # noqa: E402

from o2recon_core.train.config import make_config  # noqa: E402
from o2recon_core.train.trainer import Trainer  # noqa: E402


def bench_field(points: int, repeats: int) -> None:
    """Forward + loss backward through SDF, gradient and colour, as one training step does."""
    for cascade in (True, False):
        for method in ("autograd", "finite_difference"):
            cfg = make_config("paper", {"field.gradient": method, "field.sdf.cascade": cascade})
            fld = cfg.field.build()
            fld.sdf.set_stage(2)
            x = torch.rand(points, 3) * 2 - 1
            d = torch.nn.functional.normalize(torch.randn(points, 3), dim=-1)

            def run() -> None:
                q = fld.query(x, d)
                loss = q.color.sum() + (q.gradient.norm(dim=-1) - 1).abs().mean() + q.sdf.abs().mean()
                loss.backward()

            run()
            t = time.perf_counter()
            for _ in range(repeats):
                run()
            dt = (time.perf_counter() - t) / repeats
            name = "cascade(stage 2)" if cascade else "plain 8x256"
            print(f"field {name:17s} {method:17s} {points} pts: {dt * 1e3:8.1f} ms/step "
                  f"({points / dt / 1e3:7.1f} kpts/s)")


def bench_presets(iters: int) -> None:
    views = sphere_views(n_views=8, width=160, height=120)
    for preset in ("fast", "paper"):
        cfg = make_config(preset, {"schedule.iters": iters, "checkpoint_every": 0, "log_every": 10 ** 9})
        with tempfile.TemporaryDirectory() as work:
            tr = Trainer(views, cfg, Path(work))
            tr.step()  # warm-up
            t = time.perf_counter()
            for _ in range(iters):
                tr.step()
            dt = (time.perf_counter() - t) / iters
        full = make_config(preset).schedule.iters
        print(f"preset {preset:6s}: {dt:6.3f} s/iter -> {full} iters ~ {dt * full / 60:7.1f} min")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2,
                    help="torch threads; on a crowded machine 1 can be much faster than 2")
    ap.add_argument("--points", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--skip-field", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads {args.threads}, load average {os.getloadavg()[0]:.1f}, torch {torch.__version__}")
    if not args.skip_field:
        bench_field(args.points, args.repeats)
    bench_presets(args.iters)
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
