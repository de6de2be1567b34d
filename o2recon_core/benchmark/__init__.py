"""Benchmark: fixed suites of generated scenes, every method on the same objects, tables and a figure.

`run_benchmark` is what `o2recon benchmark` calls: run (or resume) the suite's units, then write
results.json, results.md and results.png from whatever has finished.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

from o2recon_core.benchmark.inputs import RunSettings
from o2recon_core.benchmark.suites import get_suite
from o2recon_core.progress import Reporter
from o2recon_core.run.executors import Execution


def _previous_runs(out: Path) -> list[dict]:
    try:
        return list(json.loads((out / "results.json").read_text()).get("runs", []))
    except (OSError, ValueError):
        return []


def run_benchmark(suite_name: str, out: Path, methods: list[str] | None, settings: RunSettings, reporter: Reporter,
                  force: bool = False, isolate: bool = True, report_only: bool = False,
                  execution: Execution | None = None) -> dict:
    """Run the suite's unfinished units (none with `report_only`) of `methods` (None: the suite's)
    through `execution` (default: one local unit at a time) and write the reports; returns
    results.json's content."""
    from o2recon_core.benchmark.figures import write_figure
    from o2recon_core.benchmark.report import collect, write_reports
    from o2recon_core.benchmark.runner import run_suite
    from o2recon_core.provenance import load_average
    from o2recon_core.workfolder import claim_work_folder

    start, load_start = time.monotonic(), load_average()
    suite = get_suite(suite_name)
    methods = list(methods or suite.methods)
    if settings.clip_path is not None:
        from o2recon_core.train.semantic import check_clip_folder

        check_clip_folder(Path(settings.clip_path))  # before hours of other methods, not at `full`
    if settings.preset == "fast":
        # the suite's budget shapes the fast preset (--iterations still wins); --preset extended
        # or paper runs its own 50k-iteration schedule
        settings = replace(settings, iterations=settings.iterations or suite.iterations,
                           train_overrides={**suite.train_overrides, **settings.train_overrides})
    out = Path(out).resolve()
    with claim_work_folder(out):  # one benchmark per output folder; its units claim their own
        execution = execution or Execution()
        summary = run_suite(suite, methods, settings, out, reporter, force=force, isolate=isolate,
                            report_only=report_only, execution=execution)
        results = collect(out, suite, summary.records, summary.methods, summary.not_run, settings)
        load = {"start": load_start, "end": load_average()}
        results["machine"]["load_average"] = load
        results["run"] = {"date": results["date"], "command": results["command"], "ran": summary.ran,
                          "skipped": summary.skipped, "failed": summary.failed, "jobs": execution.jobs,
                          "execution": execution.to_json(), "executor": summary.executor, "prepared": summary.prepared,
                          "load_average": load,
                          "wall_s": round(time.monotonic() - start, 1)}
        results["runs"] = _previous_runs(out) + [results["run"]]  # every invocation that built this folder
        write_reports(out, results)
        write_figure(out, results, out / "results.png")
        reporter.log(f"{summary.ran} unit(s) run, {summary.skipped} reused, {summary.failed} failed; "
                     f"results in {out / 'results.md'}")
    return results
