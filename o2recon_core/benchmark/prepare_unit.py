"""One scene of a suite prepared in its own process: `python -m o2recon_core.benchmark.prepare_unit SPEC`.

`runner.prepare_suite` writes SPEC (output folder, the suite, the scene, where to put the result)
for every scene not yet prepared when units run side by side: generating a full-size scene is
minutes of single-threaded work, so scenes are generated as parallel units like the methods'.
This side generates the scene, picks and prepares its objects (`runner.prepare_scene`, the code
of the serial path) and writes their records.
"""

from __future__ import annotations

import sys
from pathlib import Path

from o2recon_core.benchmark.runner import prepare_scene
from o2recon_core.benchmark.suites import SceneSpec, Suite
from o2recon_core.progress import Reporter
from o2recon_core.run.executors import unit_main


def prepare(spec: dict, reporter: Reporter) -> dict:
    records = prepare_scene(Suite.from_json(spec["suite"]), SceneSpec(**spec["scene"]), Path(spec["out"]), reporter)
    return {"status": "ok", "objects": [r.to_json() for r in records]}


if __name__ == "__main__":
    raise SystemExit(unit_main(sys.argv[1:], prepare))
