"""The core's own Python, set up without a terminal: a virtual environment with the core and torch.

No bpy: the preferences' *Set Up the Core* and *Check* drive an `EnvTask` from a timer (`poll`),
headless code and tests call `wait`. Each step is a `CoreJob`, the job runner's subprocess with
its reader threads and its cancel that returns at once, so neither pip nor the import of torch
ever runs on Blender's thread. Re-running the set-up reuses the environment: after a cancel or a
failed download, pip picks up where it stopped.

What pip installs as "the core" is `core_source()`: the wheel of the core that
scripts/build_extension.py puts into the built extension (`core-wheel/`), or, run from a checkout,
the checkout itself (its pyproject.toml). torch comes with it, from pip's configured index or
from the torch index the artist names (where PyTorch keeps its CPU-only or CUDA wheels).
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from .core_path import CORE_ROOT  # first: it makes the shipped o2recon_core importable
from .jobs import CoreJob, JobEvent, core_env

from o2recon_core.errors import ConfigError  # after .core_path, which makes it importable

#: The folder of the built extension that holds the core's wheel (not a manifest wheel: that one
#: is for the core's own environment, not for Blender's Python).
CORE_WHEEL_DIR = "core-wheel"

#: Torch builds the set-up can ask for: "cuda" fails the set-up when pip brought a CPU-only torch.
TORCH_BUILDS = ("cpu", "cuda")

#: pip's `--progress-bar raw` prints one of these per chunk downloaded (pip 24.1 and newer).
_PROGRESS = re.compile(r"^Progress (\d+) of (\d+)$")

#: Imports the core and torch the way the core's subprocess does, and says which torch it found.
PROBE = """\
import json, sys
import o2recon_core, torch
cuda = torch.version.cuda
print(json.dumps({"event": "result", "torch": torch.__version__, "cuda": cuda,
                  "gpu": bool(cuda) and torch.cuda.is_available()}), flush=True)
if sys.argv[1:] == ["cuda"] and not cuda:
    sys.exit(f"torch {torch.__version__} is a CPU-only build: name a torch index with CUDA wheels and set up again")
"""


@dataclass(frozen=True)
class Step:
    """One subprocess of a task, with the label the preferences show while it runs."""

    label: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict, repr=False)


def env_python(env_dir: Path) -> Path:
    """The interpreter of a virtual environment made by `python -m venv env_dir`."""
    return env_dir / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def core_source(root: Path = CORE_ROOT) -> Path:
    """What pip installs as the core: the built extension's wheel, else a checkout's source."""
    wheels = sorted((root / CORE_WHEEL_DIR).glob("o2recon-*.whl"))
    if wheels:
        return wheels[-1]
    if (root / "pyproject.toml").is_file():
        return root
    raise ConfigError(f"{root}: neither a core wheel in {CORE_WHEEL_DIR}/ nor a pyproject.toml; "
                      "rebuild the extension with scripts/build_extension.py")


def pip_env() -> dict[str, str]:
    """pip's environment: the user's (their pip configuration and index) without the Python
    paths of the process that starts it (Blender's, or a test's), so the new environment only
    ever sees what was installed into it."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PIP_USER")}
    env.update(PYTHONUNBUFFERED="1", PYTHONIOENCODING="utf-8")
    return env


def probe_step(python: str, torch_build: str | None = None) -> Step:
    """Can `python` import the core and torch, as the add-on will run them (the shipped core first)?"""
    return Step("Checking the core", [python, "-c", PROBE, *([torch_build] if torch_build else [])], core_env())


def setup_steps(env_dir: Path, torch_build: str = "cpu", torch_index: str = "", torch_version: str = "",
                base_python: str = sys.executable, source: Path | None = None) -> list[Step]:
    """Create `env_dir` (unless it exists), install the core with torch into it, check the result.

    `torch_index` is an extra index that pip also searches (PyTorch's index for the CPU-only or
    the CUDA build); `torch_version` pins torch (empty: the newest the core allows)."""
    if torch_build not in TORCH_BUILDS:
        raise ConfigError(f"torch build {torch_build!r}: expected one of {', '.join(TORCH_BUILDS)}")
    python = str(env_python(env_dir))
    env = pip_env()
    steps = [] if env_python(env_dir).exists() else [
        Step("Creating the environment", [base_python, "-m", "venv", str(env_dir)], env)]
    steps.append(Step("Updating pip", [python, "-m", "pip", "install", "pip>=24.1"], env))  # for its raw progress
    # --no-compile: byte-compiling all of torch takes minutes on a slow machine; Python compiles
    # what the core imports on first use instead.
    install = [python, "-m", "pip", "install", "--progress-bar", "raw", "--no-compile", str(source or core_source()),
               f"torch=={torch_version}" if torch_version else "torch",
               *(["--extra-index-url", torch_index] if torch_index else [])]
    steps.append(Step("Installing the core and torch", install, env))
    steps.append(probe_step(python, torch_build))
    return steps


def pip_progress(line: str) -> float | None:
    """The fraction of the current download in a line of pip's raw progress, else None."""
    match = _PROGRESS.match(line.strip())
    if match is None:
        return None
    done, total = int(match.group(1)), int(match.group(2))
    return min(done / total, 1.0) if total > 0 else None


class EnvTask:
    """Steps run one after another, each a `CoreJob`; the first that fails (or a cancel) ends it."""

    def __init__(self, steps: Sequence[Step]) -> None:
        if not steps:
            raise ValueError("an EnvTask needs at least one step")
        self.steps = list(steps)
        self.index = 0
        self.fraction = 0.0  # of the current step, from pip's download progress
        self.line = ""  # the step's last line of output, for the progress bar's text
        self.result: dict = {}  # the probe's answer: torch version, CUDA build
        self.ok: bool | None = None  # None while running
        self.message = ""
        self._job: CoreJob | None = None

    @property
    def python(self) -> str:
        """The interpreter the task sets up or checks (its probe's)."""
        return self.steps[-1].argv[0]

    @property
    def running(self) -> bool:
        return self.ok is None

    @property
    def progress(self) -> float:
        return (self.index + self.fraction) / len(self.steps)

    @property
    def label(self) -> str:
        return self.steps[self.index].label

    def start(self) -> "EnvTask":
        self._start(0)
        return self

    def _start(self, index: int) -> None:
        self.index, self.fraction, self.line = index, 0.0, ""
        step = self.steps[index]
        self._job = CoreJob(step.argv, env=step.env or None).start()

    def poll(self) -> bool:
        """Take in what the current step said since the last call; True while the task runs."""
        if self._job is not None and self.running:
            for event in self._job.events():
                self._on_event(event)
        return self.running

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the task ends (headless); `timeout`: the longest silence of a step, in s."""
        while self.running:
            assert self._job is not None
            self._job.wait(on_event=self._on_event, timeout=timeout)
        return bool(self.ok)

    def cancel(self) -> None:
        """Stop the running step and return at once; the task ends when it has exited."""
        if self._job is not None and self.running:
            self._job.cancel(grace_s=10.0)

    def _on_event(self, event: JobEvent) -> None:
        if event.kind == "log":
            text = str(event.data.get("message", ""))
            fraction = pip_progress(text)
            if fraction is None:
                self.line = text
            else:
                self.fraction = fraction
        elif event.kind == "result":
            self.result = dict(event.data)
        elif event.kind == "exit":
            self._step_ended()

    def _step_ended(self) -> None:
        assert self._job is not None
        job, step = self._job, self.steps[self.index]
        if job.cancelled:
            self._end(False, f"{step.label}: cancelled")
        elif job.returncode != 0:
            error = str(job.error)
            if step is self.steps[-1]:  # the probe: its error is about the interpreter
                self._end(False, error if self.python in error else f"{self.python}: {error}")
            else:
                self._end(False, f"{step.label}: {error}")
        elif self.index + 1 < len(self.steps):
            self._start(self.index + 1)
        else:
            torch, cuda = self.result.get("torch", "?"), self.result.get("cuda")
            build = f"CUDA {cuda}, GPU {'found' if self.result.get('gpu') else 'not found'}" if cuda else "CPU"
            self._end(True, f"{self.python}: o2recon_core and torch {torch} ({build})")

    def _end(self, ok: bool, message: str) -> None:
        self.ok, self.message = ok, message
