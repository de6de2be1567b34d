"""Run the core in a plain subprocess and follow its JSON progress lines.

No bpy here: the UI drains `CoreJob.events()` from a `bpy.app.timers` callback, and headless
runs (where timers never fire) call `CoreJob.wait()` instead. Nothing else here blocks the
caller: `cancel` only sends the signal, and the exit arrives as an event like any other. The
Blender process never imports torch; everything heavy happens in the child interpreter. Not
`multiprocessing`: its spawned children re-import `__main__`, which crashes under Blender.
The pipes are UTF-8 both ways whatever the locale (the child is told so too), so a path or
message with accents never kills the reader thread.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from .core_path import CORE_ROOT


@dataclass
class JobEvent:
    """One line from the core: `kind` is progress/log/result/error, or `exit` at the end."""

    kind: str
    data: dict[str, Any] = field(default_factory=dict)


def core_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The child's environment: the shipped core first on PYTHONPATH (the core the add-on was
    built with, even if another is installed), unbuffered UTF-8 output."""
    env = dict(os.environ)
    if (CORE_ROOT / "o2recon_core").is_dir():
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(CORE_ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    env.update(extra or {})
    return env


class CoreJob:
    """One child process: a reader thread turns its stdout lines into `JobEvent`s on a queue."""

    def __init__(self, argv: Sequence[str], env: dict[str, str] | None = None, cwd: str | Path | None = None) -> None:
        self.argv = list(argv)
        self.env = env if env is not None else core_env()
        self.cwd = cwd
        self.proc: subprocess.Popen[str] | None = None
        self.cancelled = False
        self.returncode: int | None = None
        self.result: dict[str, Any] | None = None
        self.error: str | None = None
        self._queue: "queue.Queue[JobEvent]" = queue.Queue()
        self._stderr_tail: deque[str] = deque(maxlen=20)
        self._threads: list[threading.Thread] = []
        self._exited = threading.Event()

    def start(self) -> "CoreJob":
        kwargs: dict[str, Any] = {}
        if os.name == "posix":
            kwargs["start_new_session"] = True  # cancel reaches the whole process group
        else:
            kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP  # type: ignore[attr-defined]
        try:
            self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         stdin=subprocess.DEVNULL, encoding="utf-8", errors="replace",
                                         bufsize=1, env=self.env, cwd=self.cwd, **kwargs)
        except OSError as exc:  # reported through the queue like any exit, so `wait` hands both on
            self._queue.put(JobEvent("error", {"message": f"cannot start {self.argv[0]}: {exc}"}))
            self._queue.put(JobEvent("exit", {"returncode": -1}))
            return self
        self._threads = [threading.Thread(target=self._read_stdout, daemon=True),
                         threading.Thread(target=self._read_stderr, daemon=True)]
        for t in self._threads:
            t.start()
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.returncode is None

    def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            event = parse_line(line)
            if event is not None:
                self._queue.put(event)
        self._threads[1].join()
        code = self.proc.wait()
        self._exited.set()
        self._queue.put(JobEvent("exit", {"returncode": code}))

    def _read_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            if line.strip():
                self._stderr_tail.append(line.rstrip())

    def _record(self, event: JobEvent) -> None:
        if event.kind == "result":
            self.result = event.data
        elif event.kind == "error":
            self.error = str(event.data.get("message", "unknown error"))
        elif event.kind == "exit":
            self.returncode = int(event.data["returncode"])
            if self.returncode != 0 and not self.cancelled and self.error is None:
                tail = [line for line in self._stderr_tail if line.strip()]
                if tail:
                    self.error = tail[-1]
                elif self.returncode < 0:
                    self.error = f"the core was stopped from outside (signal {-self.returncode})"
                else:
                    self.error = f"the core exited with status {self.returncode}"

    def events(self) -> list[JobEvent]:
        """Everything that arrived since the last call, without waiting (for a UI timer)."""
        out: list[JobEvent] = []
        while True:
            try:
                event = self._queue.get_nowait()
            except queue.Empty:
                return out
            self._record(event)
            out.append(event)

    def wait(self, on_event: Callable[[JobEvent], None] | None = None, timeout: float | None = None) -> int:
        """Block until the child ends, handing each event to `on_event` (headless path)."""
        while self.returncode is None:
            try:
                event = self._queue.get(timeout=timeout)
            except queue.Empty:
                self.cancel()
                raise TimeoutError(f"{self.argv[0]} did not finish within {timeout} s") from None
            self._record(event)
            if on_event is not None:
                on_event(event)
        return self.returncode

    def cancel(self, grace_s: float = 30.0) -> None:
        """Ask the child to stop and return at once. SIGTERM reaches its whole process group
        (POSIX): the core's trainer finishes its iteration, saves a checkpoint and exits; a
        watchdog thread kills the group if it still runs after `grace_s`. On Windows this is
        `terminate` (a hard stop: the last periodic checkpoint survives)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.cancelled = True
        self._stop(hard=False)
        threading.Thread(target=self._kill_after, args=(grace_s,), daemon=True).start()

    def _kill_after(self, grace_s: float) -> None:
        if not self._exited.wait(grace_s):
            self._stop(hard=True)

    def _stop(self, hard: bool) -> None:
        """SIGTERM, or SIGKILL when `hard`, to the child's process group (terminate/kill on Windows)."""
        assert self.proc is not None
        try:
            if os.name == "posix":
                os.killpg(self.proc.pid, signal.SIGKILL if hard else signal.SIGTERM)
            else:
                (self.proc.kill if hard else self.proc.terminate)()
        except ProcessLookupError:
            pass


def parse_line(line: str) -> JobEvent | None:
    """A stdout line as an event; stray non-JSON output (a library's print) becomes a log line."""
    text = line.strip()
    if not text:
        return None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError:
        return JobEvent("log", {"message": text})
    if not isinstance(obj, dict) or "event" not in obj:
        return JobEvent("log", {"message": text})
    kind = str(obj.pop("event"))
    return JobEvent(kind, obj)
