"""Where a figure came from: the machine and the software versions, recorded with every result."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np


def machine_info() -> dict:
    """CPU model, core count and RAM, read from /proc where it exists."""
    cpu = platform.processor() or platform.machine()
    ram_gb = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                ram_gb = round(int(line.split()[1]) / 1024 ** 2, 1)
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cores": cores, "ram_gb": ram_gb, "os": platform.platform()}


def load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages: whether others shared the machine while it measured."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # not on every platform
        return None


def versions() -> dict:
    import torch

    try:
        o2recon = metadata.version("o2recon")
    except metadata.PackageNotFoundError:
        o2recon = "not installed"
    return {"python": sys.version.split()[0], "torch": torch.__version__, "numpy": np.__version__,
            "o2recon": o2recon, "git_commit": git_commit()}


def git_commit() -> str | None:
    """The checkout's commit, with "+dirty" when tracked files differ from it (None outside git)."""
    here = Path(__file__).parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "."], cwd=here.parent,
                               capture_output=True, timeout=30).returncode == 1
    except (OSError, subprocess.SubprocessError):
        return None
    return (commit + ("+dirty" if dirty else "")) if commit else None
