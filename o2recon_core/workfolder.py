"""A work folder claimed by one writing process: a lock, no folder link out of it, no leftovers.

Every command that writes into a work folder (`inpaint`, `train`, `extract` into it, `run`,
`run-scene`, `benchmark`, `demo`) claims it first with `claim_work_folder`:

- **one writer**: an exclusive `flock` on `WORK/.o2recon.lock`. The kernel drops it when the
  process ends, however it ends (SIGKILL included), so a dead holder never blocks anyone. The
  file names its holder (pid, command line, since when) for the error a second process gets.
  Claims nest within a process (`run` claims, then its training and extraction claim again).
  `run-scene` and `benchmark` claim their own folder; each object's process claims its own
  sub-folder, a different lock, so parent and children never wait on each other.
- **no folder links**: a symbolic link to a folder anywhere inside WORK (`WORK/train` pointing
  elsewhere, say) is refused, since outputs would land outside the work folder. Links to files
  are harmless: every write replaces the link itself (`fileio.atomic_path`), never its target.
- **no leftovers**: the temporary files of atomic writes a kill left behind (`fileio.is_temporary`)
  are removed; sub-folders with a lock file of their own are someone else's to clean.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from o2recon_core.contract import LOCK_FILE
from o2recon_core.errors import WorkFolderError
from o2recon_core.fileio import is_temporary

#: Folders this process has claimed (resolved path -> open lock file and nesting depth).
_claims: dict[Path, list] = {}


@contextlib.contextmanager
def claim_work_folder(folder: str | Path) -> Iterator[Path]:
    """Hold `folder` (created if missing) for writing while the block runs; see the module doc.
    Raises `WorkFolderError` when another process holds it or a folder link is inside it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    if key in _claims:  # this process holds it already
        _claims[key][1] += 1
        try:
            yield folder
        finally:
            _claims[key][1] -= 1
        return
    fd = _lock(key / LOCK_FILE, folder)
    _claims[key] = [fd, 1]
    try:
        refuse_folder_links(key, folder)
        remove_leftovers(key)
        yield folder
    finally:
        del _claims[key]
        os.ftruncate(fd, 0)
        os.close(fd)  # closing drops the flock


def _lock(path: Path, folder: Path) -> int:
    """The lock file's descriptor, exclusively locked and naming this process."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise WorkFolderError(f"{path}: the work folder's lock file is a symbolic link; remove it") from exc
        raise
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise WorkFolderError(f"{folder}: in use by {holder}; wait for it to end or stop it "
                              f"(the lock, {LOCK_FILE}, is free as soon as that process is gone)") from None
    record = {"pid": os.getpid(), "command": shlex.join(sys.orig_argv),
              "since": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
    return fd


def _holder(fd: int, wait_s: float = 1.0) -> str:
    """Who holds the lock, from what it wrote into the lock file (it may be writing it right now)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            record = json.loads(os.pread(fd, 65536, 0).decode())
            command = " ".join(str(record["command"]).split())  # one line, whatever the command held
            if len(command) > 300:
                command = command[:297] + "..."
            return f"pid {record['pid']} ({command}, since {record['since']})"
        except (ValueError, KeyError, TypeError):
            if time.monotonic() > deadline:
                return "another process (it did not say which)"
            time.sleep(0.05)


def refuse_folder_links(root: Path, shown: Path | None = None) -> None:
    """`WorkFolderError` for the first symbolic link to a folder inside `root` (`shown`: the name
    the user gave it)."""
    for parent, dirs, _ in os.walk(root):
        for name in dirs:
            path = Path(parent) / name
            if path.is_symlink():
                raise WorkFolderError(f"{path}: a symbolic link ({os.readlink(path)}) inside the work folder "
                                      f"{shown or root}; outputs would be written outside it: replace the "
                                      "link by a real folder")


def remove_leftovers(root: Path) -> list[Path]:
    """Remove the temporary files interrupted atomic writes left in `root`'s tree, except under
    sub-folders that are work folders of their own (they have a lock file); returns them."""
    removed = []
    for parent, dirs, files in os.walk(root):
        here = Path(parent)
        dirs[:] = [d for d in dirs if not (here / d / LOCK_FILE).exists()]
        for name in files:
            if is_temporary(name):
                (here / name).unlink(missing_ok=True)
                removed.append(here / name)
    return removed
