"""The executors: the local process pool and Ray run the same unit processes with the same results.

The pool's mechanics are tested with the standard library's `json.tool` as the unit (it copies its
spec to its result file), so no training runs here; the benchmark's real `tsdf` units then go
through both executors and must score identically and resume across them. The Ray tests start a
local Ray instance (2 CPUs, no dashboard) once for this file and stop it at the end.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from o2recon_core.benchmark.inputs import RunSettings
from o2recon_core.benchmark.runner import run_units, unit_path
from o2recon_core.errors import ConfigError
from o2recon_core.fileio import write_json
from o2recon_core.progress import QUIET
from o2recon_core.run.executors import Execution, LocalPool, Task, open_executor, signal_handlers_kept, unit_task
from test_benchmark import _prepared_object


def _copy_tasks(tmp_path: Path, n: int) -> list[Task]:
    """n units that each write their spec back as their result; the last one has no spec and fails."""
    tasks = []
    for i in range(n):
        spec, result = tmp_path / f"spec{i}.json", tmp_path / f"result{i}.json"
        if i < n - 1:
            write_json(spec, {"status": "ok", "unit": i})
        tasks.append(Task(key=f"unit {i}", module="json.tool", args=(str(spec), str(result)), result=result,
                          threads=1, stdout_to_stderr=True))
    return tasks


def _run(executor, tasks: list[Task]) -> tuple[list[str], dict]:
    started, done = [], {}
    executor.run(tasks, lambda t: started.append(t.key), lambda o: done.setdefault(o.task.key, o))
    return started, done


def _check_copies(tasks: list[Task], started: list[str], done: dict) -> None:
    assert sorted(started) == sorted(done) == sorted(t.key for t in tasks)
    for i, task in enumerate(tasks[:-1]):
        outcome = done[task.key]
        assert outcome.result == {"status": "ok", "unit": i} and outcome.exit_code == 0
        assert outcome.peak_rss_mb > 5 and outcome.process_s > 0 and outcome.node
    failed = done[tasks[-1].key]
    assert failed.exit_code != 0 and failed.result["status"] == "failed"
    assert "exited with status" in failed.result["error"]


def test_local_pool_runs_every_unit_and_reports_its_process(tmp_path: Path) -> None:
    tasks = _copy_tasks(tmp_path, 4)
    (tmp_path / "result0.json").write_text('{"status": "stale"}')  # an earlier run's file is never read as new
    started, done = _run(LocalPool(jobs=2), tasks)
    _check_copies(tasks, started, done)


def test_execution_settings_are_checked_and_give_each_unit_its_share() -> None:
    assert Execution(jobs=1).threads() is None  # one local unit keeps torch's own thread count
    assert Execution(jobs=2, unit_cpus=3).threads() == 3 and Execution(jobs=2, unit_cpus=3).cpus() == 3
    assert Execution(executor="ray").cpus() >= 1
    task = unit_task("k", "m", Path("spec"), Path("res"), Execution(jobs=2), "cuda:0")
    assert task.gpus == 1 and task.stdout_to_stderr and task.threads >= 1
    alone = unit_task("k", "m", Path("spec"), Path("res"), Execution(), "cpu")
    assert alone.gpus == 0 and not alone.stdout_to_stderr
    for bad, message in ((dict(executor="slurm"), "unknown executor"), (dict(jobs=0), "--jobs 0"),
                         (dict(unit_cpus=0), "--unit-cpus 0"), (dict(address="head:6379"), "needs --executor ray")):
        with pytest.raises(ConfigError, match=message):
            Execution(**bad)


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    with signal_handlers_kept():  # ray.init's handlers would outlive it and break later tests' Ctrl-C
        ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024 ** 2)
        yield ray
        ray.shutdown()


@pytest.mark.slow  # starting Ray takes 10-30 s
def test_ray_runs_the_same_units_as_tasks(tmp_path: Path, ray_instance) -> None:
    tasks = _copy_tasks(tmp_path, 3)
    with open_executor(Execution(executor="ray"), QUIET) as executor:
        started, done = _run(executor, tasks)
        info = executor.describe()
    _check_copies(tasks, started, done)
    assert info["executor"] == "ray" and info["cpus"] == 2 and len(info["nodes"]) == 1
    assert ray_instance.is_initialized()  # an instance the caller started is the caller's to stop


@pytest.mark.slow
def test_benchmark_units_score_the_same_on_ray_and_resume_on_the_pool(tmp_path: Path, ray_instance) -> None:
    records = [_prepared_object(tmp_path / "ray", 3), _prepared_object(tmp_path / "ray", 5)]
    on_ray = run_units(records, ["tsdf"], RunSettings(), tmp_path / "ray", QUIET,
                       execution=Execution(executor="ray", jobs=2))
    assert (on_ray.ran, on_ray.failed) == (2, 0) and on_ray.executor["executor"] == "ray"
    local = [_prepared_object(tmp_path / "local", 3), _prepared_object(tmp_path / "local", 5)]
    run_units(local, ["tsdf"], RunSettings(), tmp_path / "local", QUIET, execution=Execution(jobs=2))
    for r, l in zip(records, local):
        a = json.loads(unit_path(tmp_path / "ray", r, "tsdf").read_text())
        b = json.loads(unit_path(tmp_path / "local", l, "tsdf").read_text())
        assert a["status"] == b["status"] == "ok" and a["peak_rss_mb"] > 50
        assert a["complete"] == b["complete"] and a["visible"] == b["visible"]
    again = run_units(records, ["tsdf"], RunSettings(), tmp_path / "ray", QUIET, execution=Execution(jobs=2))
    assert (again.ran, again.skipped) == (0, 2)  # what Ray finished, the pool reuses


@pytest.mark.slow  # starting Ray takes 10-30 s
def test_a_ray_executor_we_start_leaves_the_signal_handlers_as_it_found_them() -> None:
    import signal

    pytest.importorskip("ray")
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    with open_executor(Execution(executor="ray")):
        pass
    assert {sig: signal.getsignal(sig) for sig in before} == before
