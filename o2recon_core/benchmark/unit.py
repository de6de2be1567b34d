"""Entry point of one benchmark unit in its own process: `python -m o2recon_core.benchmark.unit SPEC`.

The runner writes SPEC (output folder, object record, method, settings, where to put the
result) and reads the child's peak memory from `os.wait4`; this side runs the method, scores it
and writes the result atomically. A failure is written as a result too, then re-raised so the
traceback reaches the terminal.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from o2recon_core.benchmark.methods import RunSettings, get_methods
from o2recon_core.benchmark.runner import ObjectRecord, execute_unit
from o2recon_core.fileio import write_json
from o2recon_core.progress import Reporter


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[0]).read_text())
    reporter = Reporter(spec.get("progress", "quiet"))
    result_path = Path(spec["result"])
    try:
        method = get_methods([spec["method"]])[0]
        result = execute_unit(Path(spec["out"]), ObjectRecord(**spec["record"]), method,
                              RunSettings.from_json(spec["settings"]), reporter, spec.get("eval_max_points"))
    except BaseException as exc:
        write_json(result_path, {"status": "failed", "error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        reporter.close()
    write_json(result_path, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
