"""results.json and results.md from the finished units of a run.

results.json holds every figure (per object, per method, both ground truths), the averages, the
machine, the versions, the settings and the date. results.md lays the averages out like the
paper's Table 1 (methods x {complete GT, visible GT} x {F@5cm, Acc, Comp, CD}) and its ablation
table (v1..v4, full against complete GT, with the paper's numbers beside them), the methods on
tidy against rough simulated sketches (`NAME` against `NAME@rough`), then time and memory and
the per-object figures. The shape section (issue 23: normal consistency, the seen/hidden split)
gives every method's means, per category (mean ± std) and per object. A suite with acceptance
rules (fidelity) starts with them:
PASS/FAIL per check, both methods per object, their means with spread and per category.
"""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

import numpy as np

from o2recon_core.benchmark.acceptance import FIGURES, check_lines, compare, format_figure, spread_text, tabulate
from o2recon_core.benchmark.inputs import RunSettings
from o2recon_core.benchmark.methods import METHODS, rough_name
from o2recon_core.benchmark.runner import ObjectRecord, is_finished, read_unit
from o2recon_core.benchmark.suites import Suite
from o2recon_core.fileio import write_json, write_text
from o2recon_core.provenance import machine_info, versions

GROUND_TRUTHS = ("complete", "visible")
METRICS = ("fscore", "accuracy_cm", "completion_cm", "chamfer_cm")
METRIC_TITLES = {"fscore": "F@5cm ↑", "accuracy_cm": "Acc ↓", "completion_cm": "Comp ↓", "chamfer_cm": "CD ↓",
                 "recall_2cm": "recall@2cm ↑"}
SPLIT_MEANS = ("made_up_share", "made_up_precision", "made_up_nc", "hidden_share", "hidden_recall", "hidden_nc")
#: The shape figures (issue 23) of the shape section, beside Table 1's; titles from `FIGURES`.
SHAPE_FIGURES = ("complete_f2", "complete_nc", "visible_nc", "seen_nc", "made_up_share", "made_up_precision",
                 "hidden_recall", "hidden_nc")
ABLATION = ("v1", "v2", "v3", "v4", "full")
#: The paper's ablation (Table 3) against complete (Scan2CAD) ground truth, 77 ScanNet objects.
PAPER_ABLATION = {"v1": (0.502, 9.73), "v2": (0.511, 8.72), "v3": (0.553, 6.80), "v4": (0.560, 6.51),
                  "full": (0.568, 6.15)}


def _mean(values: list[float]) -> float | None:
    vals = [float(v) for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def collect(out: Path, suite: Suite, records: list[ObjectRecord], methods: list[str],
            not_run: dict[str, str], settings: RunSettings) -> dict:
    """Everything results.json holds, from the unit files on disk made with these settings (a
    unit left by a run with another budget or preset is not mixed in)."""
    objects, finished = [], {m: {} for m in methods}
    for record in records:
        units = {}
        for m in methods:
            unit = None if m in not_run else read_unit(out, record, m)
            if unit is None or unit.get("settings") != settings.to_json():
                continue
            units[m] = unit
            if is_finished(unit, settings, suite.eval_max_points):
                finished[m][record.key] = unit
        objects.append({**record.to_json(), "key": record.key, "units": units})
    # averages over the objects every method that ran has finished, so that rows compare
    ran = [m for m in methods if m not in not_run]
    common = [r.key for r in records if all(r.key in finished[m] for m in ran)]
    averages = {}
    for m in methods:
        if m in not_run:
            averages[m] = {"status": not_run[m]}
            continue
        done = [finished[m][k] for k in common]
        averages[m] = {
            "status": "ok" if len(finished[m]) == len(records) else f"{len(finished[m])} of {len(records)} objects",
            "n": len(done), "finished": len(finished[m]),
            **{gt: {**{k: _mean([u[gt][k] for u in done]) for k in METRICS},
                    "recall_2cm": _mean([u[gt].get("at", {}).get("2", {}).get("recall") for u in done]),
                    "normal_consistency": _mean([u[gt].get("normal_consistency") for u in done])}
               for gt in GROUND_TRUTHS},
            # over the objects where each is defined (made-up precision: where anything is made up)
            "split": {k: _mean([u.get("split", {}).get(k) for u in done]) for k in SPLIT_MEANS},
            "time_s": _mean([u["time_s"] for u in done]),
            "peak_rss_mb": max((u["peak_rss_mb"] for u in done if u.get("peak_rss_mb") is not None), default=None),
        }
    results = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "suite": suite.to_json(), "settings": settings.to_json(), "machine": machine_info(),
        "versions": versions(), "command": " ".join(["o2recon", *sys.argv[1:]]) if sys.argv else None,
        "methods": {m: {"summary": METHODS[m].summary, **METHODS[m].details} for m in methods if m in METHODS},
        "not_run": not_run, "objects": objects, "averaged_over": common, "averages": averages,
    }
    results["shape"] = tabulate(objects, finished, ran)
    if suite.rules is not None:
        results["comparison"] = compare(objects, finished, suite.rules, suite.min_objects)
    return results


def _fmt(value: float | None, metric: str) -> str:
    if value is None:
        return "–"
    return f"{value:.3f}" if metric in ("fscore", "recall_2cm") else f"{value:.2f}"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _pair_cells(figures: dict, pair: tuple[str, str]) -> list[str]:
    """One "baseline / candidate" cell per figure."""
    return [" / ".join(format_figure(k, figures[m][k]) for m in pair) for k in FIGURES]


def _comparison(comp: dict) -> list[str]:
    """The acceptance section: the checks, then both methods per object, their means, per category."""
    pair = (comp["rules"]["baseline"], comp["rules"]["candidate"])
    titles = [title for title, _ in FIGURES.values()]
    lines = [f"## Acceptance: `{pair[1]}` against `{pair[0]}`", "",
             *[f"- {line}" for line in check_lines(comp)], "",
             f"### Per object (cells: {pair[0]} / {pair[1]})", "",
             "gt/visible: recall@2cm and completion (GT -> mesh mean distance); gt/complete: F-scores and "
             "Chamfer; time = the method alone, peak RSS = the unit's process (method and scoring).", "",
             _row(["Object", "category", "occlusion", *titles]), _row(["---"] * (3 + len(titles)))]
    for row in comp["objects"]:
        lines.append(_row([row["key"], row["label"], f"{row['occlusion']:.2f}", *_pair_cells(row, pair)]))
    lines += ["", f"### Means over the {len(comp['objects'])} objects: mean ± std (min–max)", "",
              _row(["figure", *pair]), _row(["---"] * 3)]
    for key, title in zip(FIGURES, titles):
        lines.append(_row([title, *[spread_text(key, comp["means"][m][key]) for m in pair]]))
    lines += ["", f"### Per category (means; cells: {pair[0]} / {pair[1]})", "",
              _row(["category", "n", *titles]), _row(["---"] * (2 + len(titles)))]
    for label, cat in comp["categories"].items():
        lines.append(_row([label, str(cat["n"]), *_pair_cells(cat, pair)]))
    return lines + [""]


def _load(run: dict) -> str:
    """"load 1.2 at start, 2.3 at end" (1-minute load averages), or nothing where unknown."""
    load = run.get("load_average") or {}
    if not load.get("start") or not load.get("end"):
        return ""
    return f" · load {load['start'][0]:.1f} at start, {load['end'][0]:.1f} at end"


def _ran_by(run: dict) -> str:
    """" on Ray (2 node(s), 32 CPUs, 1 CPU per unit)" or " on the local pool (2 at a time)"."""
    chosen, used = run.get("execution") or {}, run.get("executor") or {}
    if chosen.get("executor") == "ray" and used.get("executor") == "ray":
        return (f" on Ray ({len(used['nodes'])} node(s), {used['cpus']:g} CPUs, "
                f"{chosen['cpus_per_unit']} CPU(s) per unit)")
    return f" on the local pool ({run['jobs']} at a time)" if "jobs" in run else ""


def markdown(results: dict) -> str:
    avg, suite, m = results["averages"], results["suite"], results["machine"]
    methods = list(avg)
    iterations = results["settings"]["iterations"] or "the preset's"
    lines = [f"# o2recon benchmark: suite `{suite['name']}`", "",
             f"{results['date']} · {m['cpu']}, {m['cores']} cores, {m['ram_gb']} GB RAM"
             f"{_load(results.get('run', {}))} · "
             f"python {results['versions']['python']}, torch {results['versions']['torch']}, "
             f"commit {results['versions']['git_commit']} · "
             f"preset `{results['settings']['preset']}`, {iterations} iterations, "
             f"device `{results['settings']['device']}`", "",
             f"{suite['description']}. Objects with occlusion >= {suite['min_occlusion']}; "
             f"{len(results['objects'])} objects; averages over the {len(results['averaged_over'])} objects "
             "that every method run has finished (n). Distances in cm, F-score at 5 cm.", "",
             *(_comparison(results["comparison"]) if "comparison" in results else []),
             "## Reconstruction (layout of the paper's Table 1)", "",
             _row(["Method", *[f"{gt} {METRIC_TITLES[k]}" for gt in GROUND_TRUTHS for k in METRICS], "n"]),
             _row(["---"] * (2 + len(GROUND_TRUTHS) * len(METRICS)))]
    for name in methods:
        a = avg[name]
        if "n" not in a:
            lines.append(_row([name, *([a["status"]] + ["–"] * (len(GROUND_TRUTHS) * len(METRICS) - 1)), "0"]))
            continue
        lines.append(_row([name, *[_fmt(a[gt][k], k) for gt in GROUND_TRUTHS for k in METRICS], str(a["n"])]))

    ladder = [v for v in ABLATION if v in avg]
    if ladder:
        lines += ["", "## Ablation against complete ground truth (paper's Table 3 beside it)", "",
                  _row(["", *ladder]), _row(["---"] * (1 + len(ladder)))]
        for key, title in (("fscore", "F@5cm ↑"), ("chamfer_cm", "CD ↓")):
            cells = [avg[v]["status"] if "n" not in avg[v] else _fmt(avg[v]["complete"][key], key) for v in ladder]
            lines.append(_row([f"ours {title}", *cells]))
        for i, (key, title) in enumerate((("fscore", "F@5cm"), ("chamfer_cm", "CD"))):
            lines.append(_row([f"paper {title}", *[_fmt(PAPER_ABLATION[v][i], key) for v in ladder]]))

    lines += _shape(results["shape"]) if results.get("shape", {}).get("objects") else []
    lines += _sketch_levels(avg)

    units = [u for o in results["objects"] for u in o["units"].values()]
    run = results.get("run", {})
    lines += ["", "## Time and memory per object", "",
              f"Unit processes (method + scoring + interpreter start) took {sum(u['process_s'] for u in units):.0f} s "
              f"in all; this invocation ran {run.get('ran', '?')} unit(s){_ran_by(run)}, reused {run.get('skipped', '?')}"
              + (f" and took {run['wall_s']:.0f} s" if "wall_s" in run else "") + "; "
              f"{len(results.get('runs', []))} invocation(s) built this folder "
              f"({sum(r['wall_s'] for r in results.get('runs', [])):.0f} s in all). "
              "Time = the method alone (in-painting + training + extraction for the learned ones); "
              "memory = peak resident set of the unit's process.", "",
              _row(["Method", "mean time (s)", "peak memory (MB)", "n"]), _row(["---"] * 4)]
    for name in methods:
        a = avg[name]
        if "n" in a:
            mem = "–" if a["peak_rss_mb"] is None else f"{a['peak_rss_mb']:.0f}"
            t = "–" if a["time_s"] is None else f"{a['time_s']:.1f}"
            lines.append(_row([name, t, mem, str(a["n"])]))

    run_methods = [n for n in methods if "n" in avg[n]]
    lines += ["", "## Per object (complete GT F@5cm / CD cm)", "",
              _row(["Object", "label", "occlusion", *run_methods]), _row(["---"] * (3 + len(run_methods)))]
    for obj in results["objects"]:
        cells = []
        for name in run_methods:
            u = obj["units"].get(name)
            if u is None:
                cells.append("–")
            elif u.get("status") != "ok":
                cells.append("failed")
            else:
                cells.append(f"{u['complete']['fscore']:.3f} / {u['complete']['chamfer_cm']:.2f}")
        lines.append(_row([obj["key"], obj["label"], f"{obj['occlusion']:.2f}", *cells]))
    return "\n".join(lines) + "\n"


def _mean_std(key: str, spread: dict[str, float | None]) -> str:
    if spread["mean"] is None:
        return "–"
    return f"{format_figure(key, spread['mean'])} ± {format_figure(key, spread['std'])}"


def _shape(shape: dict) -> list[str]:
    """The shape figures of every method: means, per category (mean ± std over the objects), per object."""
    methods = list(shape["means"])
    titles = [FIGURES[k][0] for k in SHAPE_FIGURES]
    lines = ["", "## Shape: normal consistency and the seen/hidden split", "",
             "NC = mean |cos| between nearest-neighbour normals, both directions (gt/visible→mesh NC: the GT side "
             "alone, as recall and completion are); made-up = mesh samples 2 cm or "
             "more from gt/visible (share of the mesh; P@5cm = share of them within 5 cm of gt/complete); hidden = "
             "gt/complete samples 2 cm or more from gt/visible (R@5cm = share within 5 cm of the mesh; hidden NC = "
             "their |cos| to the nearest mesh normal). Against gt/complete unless named; – = not defined (nothing "
             "made up or hidden) or not measured (docs/evaluation.md).", "",
             f"### Means over the {len(shape['objects'])} objects: mean ± std", "",
             _row(["Method", *titles]), _row(["---"] * (1 + len(titles)))]
    for m in methods:
        lines.append(_row([m, *[_mean_std(k, shape["means"][m][k]) for k in SHAPE_FIGURES]]))
    lines += ["", "### Per category: mean ± std", "", _row(["category", "n", "Method", *titles]),
              _row(["---"] * (3 + len(titles)))]
    for label, cat in shape["categories"].items():
        for m in methods:
            lines.append(_row([label, str(cat["n"]), m, *[_mean_std(k, cat[m][k]) for k in SHAPE_FIGURES]]))
    lines += ["", "### Per object", "", _row(["Object", "label", "Method", *titles]), _row(["---"] * (3 + len(titles)))]
    for row in shape["objects"]:
        for m in methods:
            lines.append(_row([row["key"], row["label"], m, *[format_figure(k, row[m][k]) for k in SHAPE_FIGURES]]))
    return lines


def _sketch_levels(avg: dict) -> list[str]:
    """Each method that ran on both levels of simulated sketches: tidy / rough per figure."""
    pairs = [(m, rough_name(m)) for m in avg if "n" in avg[m] and "n" in avg.get(rough_name(m), {})]
    if not pairs:
        return []
    # completion against gt/complete, fidelity (what the sensor saw, kept) against gt/visible
    figures = [("complete", "fscore"), ("complete", "chamfer_cm"), ("visible", "recall_2cm"), ("visible", "completion_cm")]
    lines = ["", "## Simulated sketches: tidy / rough", "",
             "tidy: the hidden silhouette grown by 0.5-2 % of the image width; rough: offset, thin parts "
             "missed, 5-10 % of the object's width of spill (docs/inpaint.md).", "",
             _row(["Method", *[f"{gt} {METRIC_TITLES[k]}" for gt, k in figures], "n"]),
             _row(["---"] * (2 + len(figures)))]
    for tidy, rough in pairs:
        cells = [" / ".join(_fmt(avg[m][gt].get(k), k) for m in (tidy, rough)) for gt, k in figures]
        lines.append(_row([tidy, *cells, str(min(avg[tidy]["n"], avg[rough]["n"]))]))
    return lines


def write_reports(out: Path, results: dict) -> None:
    write_json(out / "results.json", results)
    write_text(out / "results.md", markdown(results))
