"""Entry point of one benchmark unit in its own process: `python -m o2recon_core.benchmark.unit SPEC`.

The runner writes SPEC (output folder, object record, method, settings, where to put the
result) and reads the child's peak memory from `os.wait4`; this side runs the method, scores it
and writes the result (`run.executors.unit_main`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from o2recon_core.benchmark.inputs import RunSettings
from o2recon_core.benchmark.methods import get_methods
from o2recon_core.benchmark.runner import ObjectRecord, execute_unit
from o2recon_core.progress import Reporter
from o2recon_core.run.executors import unit_main


def run_unit(spec: dict, reporter: Reporter) -> dict:
    method = get_methods([spec["method"]])[0]
    return execute_unit(Path(spec["out"]), ObjectRecord(**spec["record"]), method,
                        RunSettings.from_json(spec["settings"]), reporter, spec.get("eval_max_points"))


if __name__ == "__main__":
    raise SystemExit(unit_main(sys.argv[1:], run_unit))
