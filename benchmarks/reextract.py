"""An extraction ablation over a benchmark folder's trained fields, without training again.

    python benchmarks/reextract.py OUT --set fusion.full_weight=1 [--set KEY=VALUE ...] [--methods o2recon]

Every finished unit of `--methods` (default: o2recon) in the benchmark folder OUT keeps its
trained checkpoint in OUT/work/<scene>/<id>/<method>/; this extracts each again with the `--set`
settings (`o2recon extract --set`, e.g. extract.carve=false, fusion.full_weight=3) to
OUT/reextract/<tag>/, scores it with `o2recon evaluate`'s sampling against both ground truths,
and prints, per object and as means, the unit's own figures beside the new ones: gt/visible
recall@2cm and completion (the fidelity rules), gt/complete F@5cm and Chamfer.

Each re-extracted unit is also written as a unit file, OUT/reextract/<tag>/units/<scene>/<id>/<method>.json
(the unit's own record with the new scores, mesh and extraction time `reextract_s`), so the
folder reads like a benchmark folder (e.g. as `priors_ablation.py table`'s baseline). A mesh
already at its target path is scored, not extracted again (re-running resumes); `--force` extracts every one again.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from o2recon_core.benchmark.acceptance import check_lines, compare  # noqa: E402
from o2recon_core.benchmark.suites import get_suite  # noqa: E402
from o2recon_core.provenance import git_commit  # noqa: E402
from o2recon_core.evaluate import evaluate_paths  # noqa: E402
from o2recon_core.fileio import write_json  # noqa: E402
from o2recon_core.train.extract import extract_mesh  # noqa: E402


def figures(visible: dict, complete: dict) -> tuple[float, float, float, float]:
    return visible["at"]["2"]["recall"], visible["completion_cm"], complete["fscore"], complete["chamfer_cm"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="a benchmark folder (o2recon benchmark --out)")
    ap.add_argument("--set", dest="overrides", action="append", required=True, metavar="KEY=VALUE")
    ap.add_argument("--methods", nargs="+", default=["o2recon"])
    ap.add_argument("--suite", default="fidelity", help="whose checks to print for the re-extracted meshes (o2recon only)")
    ap.add_argument("--force", action="store_true", help="extract meshes already extracted with these settings again")
    args = ap.parse_args()
    tag = re.sub(r"[^A-Za-z0-9_.=-]+", "_", ",".join(args.overrides))
    rows, objects, finished = [], [], {"tsdf": {}, "o2recon": {}}
    for unit in sorted(args.out.glob("units/*/*/*.json")):
        result = json.loads(unit.read_text())
        method = unit.stem
        if method not in args.methods or result.get("status") != "ok":
            continue
        scene, oid = unit.parent.parent.name, unit.parent.name
        spec = json.loads((args.out / "work" / scene / oid / method / "unit_spec.json").read_text())["record"]
        mesh = args.out / "reextract" / tag / scene / oid / f"{method}.ply"
        extract_s = None
        if args.force or not mesh.is_file():
            started = time.perf_counter()
            mesh = extract_mesh(args.out / "work" / scene / oid / method, mesh, overrides=args.overrides)
            extract_s = time.perf_counter() - started
        scores = {"visible": evaluate_paths(mesh, args.out / spec["visible_gt"]),
                  "complete": evaluate_paths(mesh, args.out / spec["complete_gt"])}
        write_json(args.out / "reextract" / tag / "units" / scene / oid / f"{method}.json",
                   {**result, **scores, "mesh": str(Path(mesh).resolve()), "reextracted": args.overrides,
                    "reextract_commit": git_commit(), "reextract_s": extract_s})
        new = figures(scores["visible"], scores["complete"])
        key = f"{scene}/{oid}"
        baseline = args.out / "units" / scene / oid / "tsdf.json"
        if method == "o2recon" and baseline.is_file():
            objects.append({"key": key, "label": spec["label"], "occlusion": spec["occlusion"]})
            finished["o2recon"][key] = {**result, **scores}
            finished["tsdf"][key] = json.loads(baseline.read_text())
        old = figures(result["visible"], result["complete"])
        rows.append((f"{scene}/{oid} {method}", spec["label"], old, new))
        print(f"{rows[-1][0]} ({spec['label']}): " + ", ".join(
            f"{name} {a:.3f} -> {b:.3f}" for name, a, b in zip(("recall@2cm", "comp cm", "F@5cm", "CD cm"), old, new))
            + (f"; extracted in {extract_s:.1f} s" if extract_s is not None else ""), flush=True)
    if not rows:
        print(f"{args.out}: no finished unit of {', '.join(args.methods)}")
        return 1
    print("\n| object | category | recall@2cm (gt/visible) | completion cm (gt/visible) | F@5cm | Chamfer cm |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, label, old, new in rows:
        print(f"| {name} | {label} | " + " | ".join(f"{a:.3f} -> {b:.3f}" for a, b in zip(old, new)) + " |")
    old_m, new_m = np.mean([r[2] for r in rows], axis=0), np.mean([r[3] for r in rows], axis=0)
    print(f"| mean of {len(rows)} | | " + " | ".join(f"{a:.3f} -> {b:.3f}" for a, b in zip(old_m, new_m)) + " |")
    print(f"settings: {', '.join(args.overrides)}; meshes in {args.out / 'reextract' / tag}")
    suite = get_suite(args.suite)
    if objects and suite.rules is not None:
        print(f"\n{args.suite} checks on the re-extracted meshes (time and memory: the units' own):")
        print("\n".join(check_lines(compare(objects, finished, suite.rules, suite.min_objects))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
