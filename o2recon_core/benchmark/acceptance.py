"""Acceptance checks of a suite that compares a candidate method with a baseline (issue 11).

The fidelity suite asks whether the default pipeline completes hidden parts without losing what
the sensor saw, at a bounded cost:

- fidelity, every object, against gt/visible: recall@2cm at least the baseline's minus
  `recall_drop`; completion (GT -> mesh mean distance) at most the baseline's plus
  `completion_rise_cm` (lower is better, so only a loss counts against it);
- completion, the means, against gt/complete: F@5cm at least the baseline's plus `fscore_gain`;
  Chamfer at most `chamfer_ratio` times the baseline's;
- cost, every candidate unit: the method's own time at most `max_time_s`, the unit process's peak
  resident set at most `max_rss_mib`;
- coverage: every suite object finished by both methods, at least the suite's minimum, of at
  least `min_categories` categories.

The shape figures of issue 23 (normal consistency, the seen/hidden split) are carried beside
them for both methods, not checked yet. `tabulate` lays any methods' figures out the same way
(the report's shape section, every method). Everything here is a pure function of the finished
units, so the checks are tested on made-up results; the runner and the report only call
`compare` and `tabulate`.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np

#: Per-unit figures the comparison keeps: key -> (title, path into the unit's JSON).
FIGURES: dict[str, tuple[str, tuple[str, ...]]] = {
    "visible_recall_2cm": ("gt/visible recall@2cm ↑", ("visible", "at", "2", "recall")),
    "visible_completion_cm": ("gt/visible Comp cm ↓", ("visible", "completion_cm")),
    "complete_f2": ("F@2cm ↑", ("complete", "at", "2", "fscore")),
    "complete_f5": ("F@5cm ↑", ("complete", "at", "5", "fscore")),
    "complete_f10": ("F@10cm ↑", ("complete", "at", "10", "fscore")),
    "complete_chamfer_cm": ("CD cm ↓", ("complete", "chamfer_cm")),
    "complete_nc": ("NC ↑", ("complete", "normal_consistency")),
    "visible_nc": ("gt/visible NC ↑", ("visible", "normal_consistency")),
    # the GT side alone, like recall@2cm and completion: how the seen surface turns, which a
    # completed mesh's invented back (paired with the seen front the other way) does not spoil
    "seen_nc": ("gt/visible→mesh NC ↑", ("visible", "normal_consistency_directions", "gt_to_pred")),
    "made_up_share": ("made-up share", ("split", "made_up_share")),
    "made_up_precision": ("made-up P@5cm ↑", ("split", "made_up_precision")),
    "hidden_recall": ("hidden R@5cm ↑", ("split", "hidden_recall")),
    "hidden_nc": ("hidden NC ↑", ("split", "hidden_nc")),
    "time_s": ("time s", ("time_s",)),
    "peak_rss_mib": ("peak RSS MiB", ("peak_rss_mb",)),
}


@dataclass(frozen=True)
class Rules:
    """The thresholds of issue 11 for `candidate` against `baseline`."""

    baseline: str
    candidate: str
    recall_drop: float = 0.02
    completion_rise_cm: float = 0.2
    fscore_gain: float = 0.08
    chamfer_ratio: float = 0.75
    max_time_s: float = 300.0
    max_rss_mib: float = 2e9 / 2 ** 20  # 2 GB; ru_maxrss is counted in KiB
    min_categories: int = 3


def format_figure(key: str, value: float | None) -> str:
    """Scores with 3 decimals, centimetres with 2, seconds and MiB whole."""
    if value is None:
        return "–"
    if key.endswith("_cm"):
        return f"{value:.2f}"
    if key in ("time_s", "peak_rss_mib"):
        return f"{value:.0f}" if value >= 10 else f"{value:.1f}"
    return f"{value:.3f}"


def unit_figures(unit: dict) -> dict[str, float | None]:
    """Every figure of `FIGURES` of one finished unit; None where the unit lacks it."""
    out: dict[str, float | None] = {}
    for key, (_, path) in FIGURES.items():
        value = unit
        for part in path:
            value = value.get(part) if isinstance(value, dict) else None
        out[key] = None if value is None else float(value)
    return out


def spread_of(values: list[float | None]) -> dict[str, float | None]:
    vals = np.array([v for v in values if v is not None], dtype=np.float64)
    if len(vals) == 0:
        return {"mean": None, "std": None, "min": None, "max": None}
    return {"mean": float(vals.mean()), "std": float(vals.std()), "min": float(vals.min()), "max": float(vals.max())}


def _every_object(name: str, rows: list[dict], method: str, key: str, bound: Callable[[dict], float],
                  higher_better: bool, what: str) -> dict:
    """Passes when `method`'s `key` is on the good side of `bound(row)` on every object (and there are any)."""
    margins = []  # (margin, row): >= 0 passes, None = not measured
    for row in rows:
        value = row[method][key]
        limit = bound(row)
        margins.append((None if value is None else (value - limit if higher_better else limit - value), row))
    failing = [row["key"] for margin, row in margins if margin is None or margin < -1e-12]
    detail = f"{len(rows) - len(failing)}/{len(rows)} objects {what}"
    measured = [(m, row) for m, row in margins if m is not None]
    if measured:
        _, row = min(measured, key=lambda mr: mr[0])
        detail += (f"; worst {row['key']}: {format_figure(key, row[method][key])}, "
                   f"bound {format_figure(key, bound(row))}")
    if len(measured) < len(margins):
        detail += f"; not measured on {len(margins) - len(measured)}"
    return {"name": name, "passed": bool(rows) and not failing, "detail": detail, "failing": failing}


def _on_means(name: str, means: dict, rules: Rules, key: str, bound: Callable[[float], float],
              higher_better: bool, what: str) -> dict:
    """Passes when the candidate's mean `key` is on the good side of `bound(baseline's mean)`."""
    base, cand = means[rules.baseline][key]["mean"], means[rules.candidate][key]["mean"]
    if base is None or cand is None:
        return {"name": name, "passed": False, "detail": "no object finished by both methods", "failing": []}
    limit = bound(base)
    passed = cand >= limit - 1e-12 if higher_better else cand <= limit + 1e-12
    detail = (f"mean {format_figure(key, cand)} against {rules.baseline}'s {format_figure(key, base)} "
              f"({what}: at {'least' if higher_better else 'most'} {format_figure(key, limit)})")
    return {"name": name, "passed": passed, "detail": detail, "failing": []}


def checks(rows: list[dict], means: dict, rules: Rules, n_suite: int, min_objects: int) -> list[dict]:
    """Every rule of `Rules`, in the issue's order, each {"name", "passed", "detail", "failing"}."""
    base, cand = rules.baseline, rules.candidate
    categories = sorted({row["label"] for row in rows})
    coverage_ok = len(rows) == n_suite and len(rows) >= min_objects and len(categories) >= rules.min_categories
    return [
        _every_object("fidelity recall@2cm", rows, cand, "visible_recall_2cm",
                      lambda row: row[base]["visible_recall_2cm"] - rules.recall_drop, True,
                      f"within {rules.recall_drop:g} of {base} (gt/visible)"),
        _every_object("fidelity completion", rows, cand, "visible_completion_cm",
                      lambda row: row[base]["visible_completion_cm"] + rules.completion_rise_cm, False,
                      f"at most {rules.completion_rise_cm:g} cm above {base} (gt/visible)"),
        _on_means("completion F@5cm", means, rules, "complete_f5", lambda b: b + rules.fscore_gain, True,
                  f"{base} + {rules.fscore_gain:g}"),
        _on_means("completion Chamfer", means, rules, "complete_chamfer_cm", lambda b: b * rules.chamfer_ratio,
                  False, f"{rules.chamfer_ratio:g} x {base}"),
        _every_object("cost time", rows, cand, "time_s", lambda row: rules.max_time_s, False,
                      f"at most {rules.max_time_s:g} s ({cand})"),
        _every_object("cost memory", rows, cand, "peak_rss_mib", lambda row: rules.max_rss_mib, False,
                      f"at most {rules.max_rss_mib:.0f} MiB ({rules.max_rss_mib * 2 ** 20 / 1e9:g} GB) "
                      f"peak RSS ({cand})"),
        {"name": "objects", "passed": coverage_ok, "failing": [],
         "detail": f"{len(rows)} of {n_suite} suite objects finished by both methods (at least {min_objects}), "
                   f"{len(categories)} categories (at least {rules.min_categories}): {', '.join(categories)}"},
    ]


def tabulate(objects: list[dict], finished: dict[str, dict[str, dict]], methods: Sequence[str]) -> dict:
    """Every method's figures on the objects all of them finished (`finished`: method -> object
    key -> unit): "objects" (rows), "means" (method -> figure -> spread) and "categories"
    (label -> {"n", method -> figure -> spread}); JSON-ready."""
    rows = []
    for obj in objects:
        units = [finished.get(m, {}).get(obj["key"]) for m in methods]
        if all(u is not None for u in units):
            rows.append({"key": obj["key"], "label": obj["label"], "occlusion": obj["occlusion"],
                         **{m: unit_figures(u) for m, u in zip(methods, units)}})
    by_label: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_label[row["label"]].append(row)
    return {"objects": rows,
            "means": {m: {k: spread_of([row[m][k] for row in rows]) for k in FIGURES} for m in methods},
            "categories": {label: {"n": len(group), **{m: {k: spread_of([r[m][k] for r in group]) for k in FIGURES}
                                                       for m in methods}}
                           for label, group in sorted(by_label.items())}}


def compare(objects: list[dict], finished: dict[str, dict[str, dict]], rules: Rules, min_objects: int) -> dict:
    """Both methods' figures on the objects both finished (`finished`: method -> object key -> unit),
    their means with spread, the means per category, and every check; JSON-ready."""
    pair = (rules.baseline, rules.candidate)
    table = tabulate(objects, finished, pair)
    categories = {label: {"n": cat["n"], **{m: {k: s["mean"] for k, s in cat[m].items()} for m in pair}}
                  for label, cat in table["categories"].items()}
    results = checks(table["objects"], table["means"], rules, len(objects), min_objects)
    return {"rules": asdict(rules), "objects": table["objects"], "means": table["means"], "categories": categories,
            "checks": results, "passed": all(c["passed"] for c in results)}


def spread_text(key: str, spread: dict[str, float | None]) -> str:
    """"mean ± std (min–max)" of one figure."""
    if spread["mean"] is None:
        return "–"
    mean, std, low, high = (format_figure(key, spread[k]) for k in ("mean", "std", "min", "max"))
    return f"{mean} ± {std} ({low}–{high})"


def summary_lines(comparison: dict) -> list[str]:
    """The means with spread of both methods, then the checks: what the terminal shows at the end."""
    rules = comparison["rules"]
    base, cand = rules["baseline"], rules["candidate"]
    lines = [f"{cand} against {base} on {len(comparison['objects'])} objects; "
             f"mean ± std (min–max), {base} | {cand}:"]
    width = max(len(title) for title, _ in FIGURES.values())
    for key, (title, _) in FIGURES.items():
        m = comparison["means"]
        lines.append(f"  {title:<{width}}  {spread_text(key, m[base][key])} | {spread_text(key, m[cand][key])}")
    return lines + check_lines(comparison)


def check_lines(comparison: dict) -> list[str]:
    """One "PASS name: detail" line per check, then the verdict: for results.md and the terminal."""
    lines = [f"{'PASS' if c['passed'] else 'FAIL'} {c['name']}: {c['detail']}" for c in comparison["checks"]]
    n_pass = sum(c["passed"] for c in comparison["checks"])
    rules = comparison["rules"]
    lines.append(f"{'PASS' if comparison['passed'] else 'FAIL'}: {n_pass} of {len(comparison['checks'])} checks "
                 f"of {rules['candidate']} against {rules['baseline']} passed")
    return lines
