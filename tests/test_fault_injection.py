"""Fault injection (issue 25): `o2recon run` SIGKILLed at random points, each kill followed by
`--resume`, ends with the mesh of an uninterrupted run and nothing else left behind; a full disk
during a checkpoint save leaves the previous checkpoint.

The kills come in chains: a work folder is run, killed, resumed, killed again... until a run ends
on its own (or a chain has had `CHAIN_KILLS`), so later kills land in resumed runs too. Chains
start from the uninterrupted run's views (the in-painting is the costly part on two cores), the
first of each thread from an empty folder, so that kills also land in the in-painting. Kill times
are drawn uniformly over an uninterrupted run's length from its first progress line on (imports
are no fault), so a resume near the end may finish first: its chain ends there.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import random
from collections import Counter
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

import o2recon_core
from o2recon_core.contract import LOCK_FILE, checkpoint_path
from o2recon_core.fileio import is_temporary
from o2recon_core.train.checkpoint import load_checkpoint_state
from o2recon_core.views import ObjectViews

pytestmark = pytest.mark.slow

ITERS = 200
SETTINGS = ["rays.rays_per_iter=64", "renderer.n_samples=8", "renderer.n_importance=0", "renderer.n_depth_samples=4",
            "checkpoint_every=20", "fusion.voxel_m=0.03", "extract.voxel_m=0.03", "extract.resolution=32",
            "inpaint.depth_samples=2"]
KILLS = 20  # in all
CHAIN_KILLS = 5  # at most, per work folder
ENV = {**os.environ, "OMP_NUM_THREADS": "1",  # the children import this checkout's o2recon_core
       "PYTHONPATH": os.pathsep.join([str(Path(o2recon_core.__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}


def _argv(scene: Path, work: Path, resume: bool, iters: int = ITERS) -> list[str]:
    return [sys.executable, "-m", "o2recon_core", "--progress", "json", "run", str(scene), "--object", "4",
            "--work", str(work), "--simulate-sketch", "--no-baseline", "--no-metrics", "--iters", str(iters),
            *sum([["--set", s] for s in SETTINGS], []), *(["--resume"] if resume else [])]


def _files(work: Path) -> set[str]:
    return {str(p.relative_to(work)) for p in work.rglob("*")}


def _mesh_hash(work: Path) -> str:
    return hashlib.sha256((work / "mesh.ply").read_bytes()).hexdigest()


def _lock_is_free(work: Path) -> bool:
    with open(work / LOCK_FILE, "rb") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(fh, fcntl.LOCK_UN)
        return True


def _segment(argv: list[str], log: Path, kill_after: float | None) -> tuple[int, float, bool]:
    """Run one process; with `kill_after`, SIGKILL it that many seconds after its first line if it
    is still running. Returns its exit status, its seconds from the first line, and whether it was killed."""
    with open(log, "w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, env=ENV, text=True)
        proc.stdout.readline()  # a few dozen lines in all: the pipe never fills
        first = time.monotonic()
        killed = False
        if kill_after is not None:
            try:
                proc.wait(timeout=kill_after)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                killed = True
        code = proc.wait(timeout=600)
        proc.stdout.read()
        return code, time.monotonic() - first, killed


@pytest.fixture(scope="module")
def straight(small_scene, tmp_path_factory):
    """An uninterrupted run: its folder, its seconds from the first line (whole, and from the end of
    the in-painting on, measured as a resume from its views)."""
    root = tmp_path_factory.mktemp("faults")
    work = root / "straight"
    code, whole, _ = _segment(_argv(small_scene, work, False), root / "straight.log", None)
    assert code == 0, (root / "straight.log").read_text()[-2000:]
    again = root / "from-views"
    _copy_views(work, again)
    code, rest, _ = _segment(_argv(small_scene, again, True), root / "from-views.log", None)
    assert code == 0 and _mesh_hash(again) == _mesh_hash(work)  # reusing the views changes nothing
    return {"root": root, "work": work, "whole_s": whole, "rest_s": rest}


def _copy_views(src: Path, dst: Path) -> None:
    dst.mkdir()
    for name in ("views.npz", "views.json"):
        shutil.copy2(src / name, dst / name)
    shutil.copytree(src / "inpaint", dst / "inpaint")


def _chains(scene: Path, straight: dict, seed: int, kills: int, from_empty: bool) -> list[dict]:
    """Chains of killed and resumed runs until `kills` kills; what each chain ended with."""
    rng = random.Random(seed)
    root, ended, made, where = straight["root"], [], 0, []
    while made < kills:
        work = root / f"chain-{seed}-{len(ended)}"
        empty = from_empty and not ended
        if not empty:
            _copy_views(straight["work"], work)
        chain_kills, resume, left = 0, not empty, straight["whole_s"] if empty else straight["rest_s"]
        while True:
            final = made >= kills or chain_kills >= CHAIN_KILLS
            log = root / f"{work.name}-{chain_kills}.log"
            code, _, killed = _segment(_argv(scene, work, resume), log, None if final else rng.uniform(0, left))
            if not killed:
                assert code == 0, f"{work.name}: exit {code} after {chain_kills} kill(s): {log.read_text()[-2000:]}"
                break
            made, chain_kills, resume = made + 1, chain_kills + 1, True
            where.append(_where_killed(work))
            left = straight["rest_s"]  # a resume may end before the kill: the chain ends there, another begins
        ended.append({"work": work, "kills": chain_kills, "hash": _mesh_hash(work), "files": _files(work),
                      "lock_free": _lock_is_free(work), "lock_text": (work / LOCK_FILE).read_text(), "where": where})
        where = []
    return ended


def _where_killed(work: Path) -> str:
    """Which stage a kill cut short, from what it left (for the test's report)."""
    leftovers = sum(1 for p in work.rglob("*") if is_temporary(p))
    if not ObjectViews.saved_in(work):
        stage = "views/in-painting"
    elif not checkpoint_path(work).is_file():
        stage = "training, before its first checkpoint"
    elif load_checkpoint_state(checkpoint_path(work))["iteration"] < ITERS:
        stage = "training"
    else:
        stage = "extraction" if not (work / "mesh.ply").is_file() else "after the mesh"
    return stage + (f", {leftovers} temporary file(s) left" if leftovers else "")


def test_killed_runs_resume_to_the_same_mesh_and_leave_nothing_behind(small_scene, straight):
    with ThreadPoolExecutor(2) as pool:  # two chains at a time: one per core
        halves = list(pool.map(lambda args: _chains(small_scene, straight, *args),
                               [(1, KILLS // 2, True), (2, KILLS - KILLS // 2, True)]))
    chains = halves[0] + halves[1]
    assert sum(c["kills"] for c in chains) == KILLS
    print("kills:", dict(Counter(w for c in chains for w in c["where"])))  # where they landed (-s shows it)
    expected_hash, expected_files = _mesh_hash(straight["work"]), _files(straight["work"])
    for chain in chains:
        assert chain["hash"] == expected_hash, f"{chain['work'].name} ({chain['kills']} kills): another mesh"
        assert chain["files"] == expected_files, (chain["work"].name, chain["files"] ^ expected_files)
        assert chain["lock_free"] and chain["lock_text"] == ""


def _mount_tmpfs(where: Path, size_bytes: int) -> str | None:
    """Mount a tmpfs of `size_bytes` at `where`; the reason it cannot be, or None."""
    where.mkdir()
    try:
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(where)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot run mount: {exc}"
    return None if out.returncode == 0 else f"mount -t tmpfs refused here: {out.stderr.strip()}"


def test_a_full_disk_during_a_save_keeps_the_previous_checkpoint(straight, tmp_path):
    src, disk = straight["work"], tmp_path / "disk"
    names = ["views.npz", "views.json", "train/checkpoint.pt", "train/config.json"]
    used = sum((src / n).stat().st_size for n in names)
    # room for these and the small files a run writes, not for a second checkpoint beside the first
    room = used + (src / "train" / "checkpoint.pt").stat().st_size // 2
    reason = _mount_tmpfs(disk, (room // 4096 + 1) * 4096)
    if reason:
        pytest.skip(reason)
    try:
        work = disk / "w"
        for n in names:
            (work / n).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / n, work / n)
        out = subprocess.run([sys.executable, "-m", "o2recon_core", "--progress", "quiet", "train", str(work),
                              "--resume", "--iters", str(ITERS + 40), *sum([["--set", s] for s in SETTINGS], [])],
                             capture_output=True, text=True, env=ENV, timeout=300)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
        assert "checkpoint.pt: no space left on the device" in lines[0], lines[0]  # the file, not its .tmp
        assert load_checkpoint_state(checkpoint_path(work))["iteration"] == ITERS  # the previous one, whole
        assert not [p for p in work.rglob("*") if ".tmp" in p.name]  # the failed save took its file away
        assert _lock_is_free(work)
    finally:
        subprocess.run(["umount", str(disk)], check=False, timeout=30)
