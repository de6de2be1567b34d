"""Reconstruction speed: field evaluation with autograd vs finite-difference gradients,
seconds per training iteration for each preset, and for the fast preset's stage 2 with each fine
level (`field.sdf.fine` mlp / grid), on an analytic sphere (no scene needed).

    .venv/bin/python benchmarks/bench_train.py [--threads 2] [--points 8192] [--iters 10]
        [--skip-field] [--skip-presets]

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
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from recon_helpers import sphere_views  # noqa: E402

from o2recon_core.config import make_config  # noqa: E402
from o2recon_core.train.trainer import Trainer  # noqa: E402
from o2recon_core.views import ObjectViews  # noqa: E402


def bench_field(points: int, repeats: int) -> None:
    """Forward + loss backward through SDF, gradient and colour, as one training step does."""
    for cascade in (True, False):
        for method in ("autograd", "finite_difference"):
            cfg = make_config("extended", {"field.gradient": method, "field.sdf.cascade": cascade})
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


def seconds_per_iter(views: ObjectViews, preset: str, iters: int, overrides: dict[str, Any] | None = None
                     ) -> tuple[float, Trainer]:
    cfg = make_config(preset, {"schedule.iters": iters, "checkpoint_every": 0, "log_every": 10 ** 9,
                               **(overrides or {})})
    with tempfile.TemporaryDirectory() as work:
        tr = Trainer(views, cfg, Path(work))
        tr.step()  # warm-up
        t = time.perf_counter()
        for _ in range(iters):
            tr.step()
        return (time.perf_counter() - t) / iters, tr


def bench_presets(views: ObjectViews, iters: int) -> None:
    for preset in ("fast", "extended"):
        dt, _ = seconds_per_iter(views, preset, iters)
        full = make_config(preset).schedule.iters
        print(f"preset {preset:6s}: {dt:6.3f} s/iter -> {full} iters ~ {dt * full / 60:7.1f} min")


def bench_fine_levels(views: ObjectViews, iters: int) -> None:
    """The fast preset in stage 2 (from the first iteration: stage 1 never evaluates the fine level)."""
    for fine in ("mlp", "grid"):
        dt, tr = seconds_per_iter(views, "fast", iters, {"field.sdf.fine": fine, "schedule.stage1_iters": 0})
        n = sum(p.numel() for p in tr.field.parameters())
        print(f"fast, stage 2, fine={fine:4s}: {dt:6.3f} s/iter ({n / 1e6:5.2f} M parameters)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2,
                    help="torch threads; on a crowded machine 1 can be much faster than 2")
    ap.add_argument("--points", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--skip-field", action="store_true")
    ap.add_argument("--skip-presets", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads {args.threads}, load average {os.getloadavg()[0]:.1f}, torch {torch.__version__}")
    if not args.skip_field:
        bench_field(args.points, args.repeats)
    views = sphere_views(n_views=8, width=160, height=120)
    if not args.skip_presets:
        bench_presets(views, args.iters)
    bench_fine_levels(views, args.iters)
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
