"""Where units run: a pool of isolated processes on this machine, or Ray tasks on one or many.

A unit is one `python -m MODULE ARGS...` process that writes its result as JSON to a known path
(a benchmark unit: `benchmark.unit`; one object of `o2recon run-scene`: `run.object_task`). Both
executors start that same process, so a unit behaves the same wherever it runs:

- its own memory, measured: the peak resident set size of the process, from `os.wait4`
  (torch's CPU tensors included, which tracemalloc would miss);
- its own threads: OMP/MKL set to the unit's CPUs, so parallel units share the cores instead of
  oversubscribing them;
- its own GPU: a unit of a CUDA run declares one, Ray sets CUDA_VISIBLE_DEVICES for the task and
  the process inherits it.

`local` runs up to `jobs` units at once here. `ray` submits every unit as a Ray task declaring
its CPUs (and GPU); Ray places each on a node with room for it. With `address` it joins a running
cluster (`ray start --head` on one machine, `ray start --address HEAD:6379` on the others);
without, it starts a Ray instance on this machine and stops it at the end. The process then runs
on whichever node the task landed on, so every node needs o2recon installed and must see the
same paths (the output or work folder, the scenes): docs/benchmark.md, "Several machines".

Why Ray rather than a scheduler of our own: placing units by declared CPUs and GPUs over several
machines, noticing a node that died and re-running its task, and carrying results back are what
Ray is built and maintained for; a home-made version would be a worse copy of it. The local pool
stays because it needs nothing installed and measures exactly what it ran.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Protocol, Sequence

from o2recon_core.contract import FAILED
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.progress import QUIET, Reporter

ExecutorName = Literal["local", "ray"]
EXECUTORS: tuple[ExecutorName, ...] = ("local", "ray")

#: The local Ray instance's object store: units pass only small JSON results through it.
LOCAL_OBJECT_STORE_BYTES = 200 * 1024 ** 2


def local_cores() -> int:
    """Cores this process may use (the affinity mask where there is one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclass(frozen=True)
class Execution:
    """How units run: what `--executor`, `--jobs`, `--address` and `--unit-cpus` chose."""

    executor: ExecutorName = "local"
    jobs: int = 1  # local: units at once; both: the default CPUs of a unit (this machine's cores / jobs)
    address: str | None = None  # ray only: a running cluster ("HOST:PORT", "auto", "ray://...")
    unit_cpus: int | None = None  # CPUs (threads) each unit declares; None: cores / jobs

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.executor!r}; choose one of: {', '.join(EXECUTORS)}")
        if self.jobs < 1:
            raise ConfigError(f"--jobs {self.jobs}: at least one unit must run at a time")
        if self.unit_cpus is not None and self.unit_cpus < 1:
            raise ConfigError(f"--unit-cpus {self.unit_cpus}: a unit needs at least one CPU")
        if self.address is not None and self.executor != "ray":
            raise ConfigError("--address names a Ray cluster; it needs --executor ray")

    def threads(self) -> int | None:
        """The threads a unit is given, None where a lone local unit keeps torch's own choice."""
        if self.unit_cpus is not None:
            return self.unit_cpus
        if self.executor == "local" and self.jobs == 1:
            return None
        return max(1, local_cores() // self.jobs)

    def cpus(self) -> int:
        """The CPUs a unit declares to the scheduler."""
        return self.threads() or local_cores()

    def to_json(self) -> dict[str, Any]:
        return {"executor": self.executor, "jobs": self.jobs, "address": self.address,
                "unit_cpus": self.unit_cpus, "cpus_per_unit": self.cpus()}


@dataclass(frozen=True)
class Task:
    """One unit: `python -m module *args`, which writes its result as JSON to `result`."""

    key: str  # for the log lines
    module: str
    args: tuple[str, ...]
    result: Path
    cpus: int = 1
    gpus: int = 0
    threads: int | None = None  # OMP/MKL threads of the process; None: leave the environment alone
    stdout_to_stderr: bool = False  # keep stdout for JSON lines: a unit's output goes to stderr


@dataclass
class Outcome:
    """What a finished unit left: its result file (or a failure saying why there is none)."""

    task: Task
    result: dict[str, Any]
    exit_code: int
    process_s: float
    peak_rss_mb: float | None
    node: str = field(default_factory=socket.gethostname)


OnStart = Callable[[Task], None]
OnDone = Callable[[Outcome], None]


class Executor(Protocol):
    name: ExecutorName

    def run(self, tasks: Sequence[Task], on_start: OnStart, on_done: OnDone) -> None:
        """Run every task, calling `on_start` as each is started (or queued) and `on_done` as
        each ends, in the order they end. On Ctrl-C the running units are stopped (they get
        SIGTERM: a training saves its checkpoint) and KeyboardInterrupt is re-raised."""
        ...

    def describe(self) -> dict[str, Any]:
        """What ran the units, for the results files."""
        ...


# --- the unit process (the same on every executor) ----------------------------------------------

def _spawn(task: Task) -> subprocess.Popen:
    task.result.unlink(missing_ok=True)  # a result left by an earlier run must not be read as this one's
    env = dict(os.environ)
    if task.threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(task.threads)
    stdout = sys.stderr if task.stdout_to_stderr else None
    return subprocess.Popen([sys.executable, "-m", task.module, *task.args], env=env, stdout=stdout)


def _outcome(task: Task, code: int, usage: Any, process_s: float) -> Outcome:
    """The unit's result file, with its exit code, wall time and peak RSS."""
    try:
        result = json.loads(task.result.read_text())
    except (OSError, ValueError):
        result = {"status": FAILED, "error": f"unit process exited with status {code} and left no result"}
    return Outcome(task, result, code, process_s, usage.ru_maxrss / 1024.0)


def _wait(proc: subprocess.Popen) -> tuple[int, Any]:
    """Reap `proc` ourselves (Popen.wait would discard its resource usage)."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage


def run_task_here(task: Task) -> Outcome:
    """One unit on this machine, start to end (what a Ray task does on its node)."""
    start = time.perf_counter()
    proc = _spawn(task)
    try:
        code, usage = _wait(proc)
    except BaseException:  # a cancelled Ray task: stop the unit, never orphan it
        proc.terminate()
        _wait(proc)
        raise
    return _outcome(task, code, usage, time.perf_counter() - start)


# --- local pool ----------------------------------------------------------------------------------

class LocalPool:
    """Up to `jobs` unit processes at once on this machine."""

    name: ExecutorName = "local"

    def __init__(self, jobs: int) -> None:
        self.jobs = max(1, int(jobs))

    def run(self, tasks: Sequence[Task], on_start: OnStart, on_done: OnDone) -> None:
        pending = deque(tasks)
        running: dict[int, tuple[Task, float, subprocess.Popen]] = {}
        try:
            while pending or running:
                while pending and len(running) < self.jobs:
                    task = pending.popleft()
                    on_start(task)
                    proc = _spawn(task)
                    running[proc.pid] = (task, time.perf_counter(), proc)
                pid, status, usage = os.wait4(-1, 0)
                if pid not in running:  # some other child of this process
                    continue
                task, started, proc = running.pop(pid)
                proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
                on_done(_outcome(task, proc.returncode, usage, time.perf_counter() - started))
        except KeyboardInterrupt:
            for _, _, proc in running.values():
                proc.terminate()
                proc.wait()
            raise

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "jobs": self.jobs, "nodes": [socket.gethostname()]}


# --- Ray -----------------------------------------------------------------------------------------

def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'o2recon[ray]' (or pip install 'ray>=2.40')") from None
    return ray


class RayExecutor:
    """Every unit a Ray task that declares its CPUs and GPUs; Ray decides where and when."""

    name: ExecutorName = "ray"

    def __init__(self, ray: Any, address: str | None, started: bool) -> None:
        self.ray, self.address, self.started = ray, address, started

    def run(self, tasks: Sequence[Task], on_start: OnStart, on_done: OnDone) -> None:
        # a node lost mid-unit runs it once more elsewhere; a unit that fails by itself is not retried
        remote = self.ray.remote(max_retries=1, retry_exceptions=False)(run_task_here)
        refs: dict[Any, Task] = {}
        for task in tasks:
            refs[remote.options(num_cpus=task.cpus, num_gpus=task.gpus).remote(task)] = task
            on_start(task)
        try:
            while refs:
                (ref,), _ = self.ray.wait(list(refs), num_returns=1)
                task = refs.pop(ref)
                on_done(self._get(ref, task))
        except KeyboardInterrupt:
            for ref in refs:  # raises KeyboardInterrupt in the task, which stops its unit process
                self.ray.cancel(ref)
            for ref in refs:
                with contextlib.suppress(Exception):
                    self.ray.get(ref, timeout=60)
            raise

    def _get(self, ref: Any, task: Task) -> Outcome:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # the worker or its node died: no result came back
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return Outcome(task, {"status": FAILED, "error": f"Ray task failed: {first}"}, -1, 0.0, None, "?")

    def describe(self) -> dict[str, Any]:
        nodes = [n for n in self.ray.nodes() if n.get("Alive")]
        total = self.ray.cluster_resources()
        return {"executor": self.name, "address": self.address or "local (started for this run)",
                "nodes": sorted(n.get("NodeManagerHostname", "?") for n in nodes),
                "cpus": total.get("CPU", 0), "gpus": total.get("GPU", 0), "ray": self.ray.__version__}


@contextlib.contextmanager
def signal_handlers_kept() -> Iterator[None]:
    """Restore SIGINT's and SIGTERM's handlers on the way out: `ray.init` installs its own in the
    driver and `ray.shutdown` leaves them, so a later training in this process would stop by
    Ray's rules instead of finishing its iteration and saving (train/trainer.py)."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def open_executor(execution: Execution, reporter: Reporter = QUIET) -> Iterator[Executor]:
    """The executor `execution` names; a Ray instance started here is stopped on the way out."""
    if execution.executor == "local":
        yield LocalPool(execution.jobs)
        return
    ray = _import_ray()
    with signal_handlers_kept():
        yield from _ray_executor(ray, execution, reporter)


def _ray_executor(ray: Any, execution: Execution, reporter: Reporter) -> Iterator[Executor]:
    started = False
    if not ray.is_initialized():  # a caller (or a test) that already joined a cluster keeps it
        try:
            if execution.address:
                ray.init(address=execution.address, log_to_driver=True)
            else:
                ray.init(num_cpus=local_cores(), include_dashboard=False,
                         object_store_memory=LOCAL_OBJECT_STORE_BYTES, log_to_driver=True)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise O2ReconError(f"cannot start or reach Ray{f' at {execution.address}' if execution.address else ''}: "
                               f"{exc}") from exc
        started = True
    executor = RayExecutor(ray, execution.address, started)
    info = executor.describe()
    reporter.log(f"Ray: {len(info['nodes'])} node(s), {info['cpus']:g} CPU(s), {info['gpus']:g} GPU(s); "
                 f"{execution.cpus()} CPU(s) per unit")
    try:
        yield executor
    finally:
        if started:
            ray.shutdown()


def runs_alone(execution: Execution) -> bool:
    """One local unit at a time: its process may draw its own progress on this terminal."""
    return execution.executor == "local" and execution.jobs == 1


def unit_progress(execution: Execution, mode: str) -> str:
    """The progress mode of a unit process: the caller's for a lone local unit, otherwise quiet
    (interleaved bars would be noise, and a remote unit's output is not this terminal's)."""
    return mode if runs_alone(execution) else "quiet"


def unit_main(argv: Sequence[str], work: Callable[[dict[str, Any], Reporter], dict[str, Any]]) -> int:
    """The body of a unit process: read SPEC (`argv[0]`), run `work` on it with a reporter in the
    spec's progress mode, write what it returns to the spec's `result` atomically. A failure is
    written as a result too, then re-raised so that its traceback reaches the terminal."""
    from o2recon_core.fileio import write_json

    spec = json.loads(Path(argv[0]).read_text())
    reporter = Reporter(spec.get("progress", "quiet"))
    result_path = Path(spec["result"])
    try:
        result = work(spec, reporter)
    except BaseException as exc:
        write_json(result_path, {"status": FAILED, "error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        reporter.close()
    write_json(result_path, result)
    return 0


def unit_task(key: str, module: str, spec: Path, result: Path, execution: Execution, device: str) -> Task:
    """The task of one unit whose process reads `spec` and writes `result`: its CPUs from
    `execution`, one GPU when `device` is CUDA."""
    return Task(key=key, module=module, args=(str(spec),), result=result, cpus=execution.cpus(),
                gpus=1 if str(device).startswith("cuda") else 0, threads=execution.threads(),
                stdout_to_stderr=not runs_alone(execution))
