"""One progress-event type, shown as a terminal bar for people or as JSON lines for the add-on.

The Blender add-on runs the core in a subprocess and reads stdout line by line: every line in
JSON mode is one complete JSON object with an `event` key:

- ``{"event": "progress", "stage", "step", "total", "losses", "eta_s", "message"}``
- ``{"event": "log", "message"}``: a sentence for the user (which backend ran, what was skipped)
- ``{"event": "result", ...}``: the stage's summary (paths written, metrics)
- ``{"event": "error", "message"}``: a readable error; the process then exits non-zero
- other events with their own fields and a `message` (`event`): `run-scene`'s
  ``{"event": "object", ...}`` (`contract.ObjectEvent`)
"""

from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, TextIO

from tqdm import tqdm

Mode = Literal["bar", "json", "quiet"]


@dataclass
class ProgressEvent:
    stage: str
    step: int
    total: int
    losses: dict[str, float] = field(default_factory=dict)
    eta_s: float | None = None
    message: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "event": "progress",
            "stage": self.stage,
            "step": self.step,
            "total": self.total,
            "losses": {k: round(float(v), 6) for k, v in self.losses.items()},
            "eta_s": None if self.eta_s is None else round(self.eta_s, 1),
            "message": self.message,
        }


class Reporter:
    """Sends progress, log lines and results to the terminal (bar) or to stdout (JSON lines)."""

    def __init__(self, mode: Mode = "bar", stream: TextIO | None = None) -> None:
        self.mode = mode
        self.stream = stream or (sys.stdout if mode == "json" else sys.stderr)
        self._bar: tqdm | None = None
        self._bar_stage: str | None = None
        self._stage_start: dict[str, float] = {}

    def _emit(self, obj: dict[str, Any]) -> None:
        self.stream.write(json.dumps(obj) + "\n")
        self.stream.flush()

    def progress(self, stage: str, step: int, total: int, losses: dict[str, float] | None = None,
                 message: str = "") -> None:
        """Report that `step` of `total` units of `stage` are done; the ETA is derived here."""
        now = time.monotonic()
        start = self._stage_start.setdefault(stage, now)
        eta = (now - start) / step * (total - step) if step > 0 else None
        event = ProgressEvent(stage, step, total, dict(losses or {}), eta, message)
        if self.mode == "json":
            self._emit(event.to_json())
        elif self.mode == "bar":
            if self._bar is None or self._bar_stage != stage:
                self.close()
                self._bar = tqdm(total=total, desc=stage, file=self.stream, dynamic_ncols=True)
                self._bar_stage = stage
            self._bar.n = step
            if losses:
                self._bar.set_postfix({k: f"{v:.4g}" for k, v in losses.items()}, refresh=False)
            self._bar.refresh()
            if step >= total:
                self.close()

    def log(self, message: str) -> None:
        if self.mode == "json":
            self._emit({"event": "log", "message": message})
        elif self.mode == "bar":
            if self._bar is not None:
                self._bar.write(message, file=self.stream)
            else:
                self.stream.write(message + "\n")
                self.stream.flush()

    def event(self, payload: dict[str, Any], message: str) -> None:
        """A structured event (`payload` has its own `event` key) for programs to follow, which a
        person reads as `message`: JSON mode sends both, bar mode prints the message as `log` does."""
        if self.mode == "json":
            self._emit({**payload, "message": message})
        else:
            self.log(message)

    def result(self, **payload: Any) -> None:
        if self.mode == "json":
            self._emit({"event": "result", **payload})

    def error(self, message: str) -> None:
        self.close()
        if self.mode == "json":
            self._emit({"event": "error", "message": message})
        else:
            sys.stderr.write(f"error: {message}\n")
            sys.stderr.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
            self._bar_stage = None


QUIET = Reporter("quiet")


@contextmanager
def timed(timings: dict[str, float], key: str) -> Iterator[None]:
    """`timings[key]` = the block's wall seconds: the stage times of a run's summary and a unit's file."""
    start = time.monotonic()
    yield
    timings[key] = time.monotonic() - start
