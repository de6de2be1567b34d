"""One object's run folders: a fresh one per run, promotion to `result/`, stopped runs to resume.

A run works in `<object>/.run-<ns>/`; only a finished run becomes `<object>/result/`, with
renames only. A run that stopped early (cancelled, failed, or Blender crashed) keeps its folder
when the core saved a training checkpoint there, so it can continue with the core's `--resume`;
any other leftover is removed when the object next runs. No bpy here.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from . import core_path  # noqa: F401  (before anything imports o2recon_core)

from o2recon_core.contract import checkpoint_path

PREFIX = ".run-"


def new_run(object_dir: Path) -> Path:
    return object_dir / f"{PREFIX}{time.time_ns()}"


def has_checkpoint(run: Path) -> bool:
    return checkpoint_path(run).is_file()


def runs(object_dir: Path) -> list[Path]:
    return sorted(object_dir.glob(f"{PREFIX}*")) if object_dir.is_dir() else []


def resumable_run(object_dir: Path) -> Path | None:
    """The stopped run with the newest checkpoint, or None."""
    stopped = [r for r in runs(object_dir) if has_checkpoint(r)]
    return max(stopped, key=lambda r: checkpoint_path(r).stat().st_mtime) if stopped else None


def clean_runs(object_dir: Path, keep: Path | None = None) -> None:
    """Remove every run folder of the object but `keep` (the one about to resume)."""
    for run in runs(object_dir):
        if run != keep:
            shutil.rmtree(run, ignore_errors=True)


def promote(run: Path, result: Path) -> None:
    """Replace `result` by `run` with renames only, so a reader never sees a mixture."""
    old = result.with_name(f".old-{result.name}-{time.time_ns()}")
    if result.exists():
        result.rename(old)
    run.rename(result)
    shutil.rmtree(old, ignore_errors=True)


def keep_if_resumable(run: Path) -> bool:
    """After a run stopped early: keep its folder when it holds a checkpoint, else remove it."""
    if has_checkpoint(run):
        return True
    shutil.rmtree(run, ignore_errors=True)
    return False
