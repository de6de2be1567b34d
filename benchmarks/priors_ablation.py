"""The priors' ablation: chosen objects of a prepared fidelity folder, `o2recon` with and without them.

    .venv/bin/python benchmarks/priors_ablation.py run SOURCE OUT OBJECT... [--set loss.symmetry=0 ...]
    .venv/bin/python benchmarks/priors_ablation.py table BASELINE VARIANT... [--tsdf SOURCE]

`run` links SOURCE's prepared `scenes/<scene>` and `objects/<scene>/<id>` (e.g. /work/bench/fidelity,
never written) into OUT, then runs the benchmark's `o2recon` units of OBJECT (`synth-000/4`, ...)
there one at a time, with the `--set` overrides (what `o2recon run --set` takes), scored as the
fidelity suite scores (gt/complete and gt/visible, all surface samples). `table` prints, per
folder and object, F@5cm and Chamfer against gt/complete and recall@2cm / completion against
gt/visible, each variant's mean change from BASELINE and how many objects got better or worse
by more than 0.02 F (and TSDF's figures from SOURCE's units with `--tsdf`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from o2recon_core.benchmark.inputs import RunSettings
from o2recon_core.benchmark.runner import ObjectRecord, run_units
from o2recon_core.progress import Reporter

MARGIN = 0.02


def _link_tree(src: Path, dst: Path) -> None:
    """Hard links of every file (cheap, and atomic writes in OUT replace a link, never the source)."""
    for root, _, files in os.walk(src):
        target = dst / Path(root).relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for name in files:
            if not (target / name).exists():
                os.link(Path(root) / name, target / name)


def run(source: Path, out: Path, keys: list[str], overrides: list[str]) -> int:
    records = []
    for key in keys:
        scene, oid = key.split("/")
        _link_tree(source / "scenes" / scene, out / "scenes" / scene)
        _link_tree(source / "objects" / scene / oid, out / "objects" / scene / oid)
        records.append(ObjectRecord(**json.loads((out / "objects" / scene / oid / "object.json").read_text())))
    pairs = dict(item.split("=", 1) for item in overrides)
    summary = run_units(records, ["o2recon"], RunSettings(preset="fast", train_overrides=pairs), out.resolve(),
                        Reporter("bar"))
    return 1 if summary.failed else 0


def _unit(folder: Path, key: str, method: str = "o2recon") -> dict | None:
    path = folder / "units" / key / f"{method}.json"
    if not path.is_file():
        return None
    unit = json.loads(path.read_text())
    return unit if unit.get("status") == "ok" else None


def _figures(unit: dict) -> tuple[float, float, float, float]:
    c, v = unit["complete"], unit["visible"]
    return c["fscore"], c["chamfer_cm"], v["at"]["2"]["recall"], v["completion_cm"]


def table(baseline: Path, variants: list[Path], tsdf: Path | None) -> None:
    keys = sorted({f"{p.parent.name}/{p.name}" for p in (baseline / "units").glob("*/*")
                   if _unit(baseline, f"{p.parent.name}/{p.name}")})
    print("| folder | object | F@5cm | CD cm | vis R@2cm | vis comp cm |")
    print("|---|---|---|---|---|---|")
    rows = ([("tsdf (" + tsdf.name + ")", tsdf, "tsdf")] if tsdf else []) + [(baseline.name, baseline, "o2recon")] + \
        [(v.name, v, "o2recon") for v in variants]
    for name, folder, method in rows:
        for key in keys:
            unit = _unit(folder, key, method)
            if unit:
                f, cd, r2, comp = _figures(unit)
                print(f"| {name} | {key} | {f:.3f} | {cd:.2f} | {r2:.3f} | {comp:.2f} |")
    for variant in variants:
        common = [k for k in keys if _unit(variant, k)]
        if not common:
            continue
        base = [_figures(_unit(baseline, k)) for k in common]  # type: ignore[arg-type]
        new = [_figures(_unit(variant, k)) for k in common]  # type: ignore[arg-type]
        d = [n[0] - b[0] for n, b in zip(new, base)]
        mean = lambda rows, i: sum(r[i] for r in rows) / len(rows)  # noqa: E731
        print(f"{variant.name} vs {baseline.name} over {len(common)} object(s): mean F@5cm {mean(base, 0):.3f} -> "
              f"{mean(new, 0):.3f} ({sum(d) / len(d):+.3f}), CD {mean(base, 1):.2f} -> {mean(new, 1):.2f} cm, "
              f"vis R@2cm {mean(base, 2):.3f} -> {mean(new, 2):.3f}; better {sum(x > MARGIN for x in d)}, "
              f"worse {sum(x < -MARGIN for x in d)} (by > {MARGIN} F), worst {min(d):+.3f}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("source", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("objects", nargs="+")
    r.add_argument("--set", dest="overrides", action="append", default=[])
    t = sub.add_parser("table")
    t.add_argument("baseline", type=Path)
    t.add_argument("variants", type=Path, nargs="*")
    t.add_argument("--tsdf", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.command == "run":
        return run(args.source, args.out, args.objects, args.overrides)
    table(args.baseline, args.variants, args.tsdf)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
