"""One object of `o2recon run-scene` in its own process: `python -m o2recon_core.run.object_task SPEC`.

`run_scene` writes SPEC (WORK/object-<id>/task.json: the scene, the object, its work folder, the
settings, whether to resume) and runs this on an executor; it calls `run.object.run_object`, the
same code as `o2recon run`, and writes the result file the SPEC names: `ok` with the run's
summary, `interrupted` (Ctrl-C or SIGTERM during training: the checkpoint is saved and the next
run-scene resumes it) or `failed` with the error.
"""

from __future__ import annotations

import json
import signal
import sys
import traceback
from pathlib import Path

from o2recon_core.config import config_from_dict
from o2recon_core.contract import FAILED, INTERRUPTED, OK
from o2recon_core.fileio import write_json
from o2recon_core.progress import Reporter
from o2recon_core.run.object import RunOptions, run_object


def options_from_json(data: dict) -> RunOptions:
    """`RunOptions` from the JSON `run_scene` wrote (paths as strings)."""
    sketch = data.get("sketch_dir")
    return RunOptions(sketch_dir=None if sketch is None else Path(sketch), simulate_sketch=bool(data["simulate_sketch"]),
                      inpaint=bool(data["inpaint"]), baseline=bool(data["baseline"]), metrics=bool(data["metrics"]),
                      resume=bool(data["resume"]), force=bool(data.get("force", False)))


def main(argv: list[str]) -> int:
    spec = json.loads(Path(argv[0]).read_text())
    result_path = Path(spec["result"])
    reporter = Reporter(spec.get("progress", "quiet"))
    try:
        summary = run_object(spec["scene"], int(spec["object_id"]), Path(spec["work"]),
                             config_from_dict(spec["config"]), options_from_json(spec["options"]), reporter)
    except BaseException as exc:
        write_json(result_path, {"status": FAILED, "error": f"{type(exc).__name__}: {exc}",
                                 "traceback": traceback.format_exc(limit=8)})
        raise
    finally:
        reporter.close()
    # the run is over: a late SIGINT/SIGTERM (run-scene stopping its pool after a Ctrl-C) must not
    # kill the process before it says so, or the next run-scene would not know to resume
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    write_json(result_path, {"status": INTERRUPTED if summary.get("interrupted") else OK, "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
