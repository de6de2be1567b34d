"""The core runs the panel starts, as one kind of thing: Complete's queue and Complete All's run.

Only one may run at a time, and Cancel stops whichever runs; both look through `RUNNERS` rather
than at each other's module, so complete.py and complete_all.py import in one direction only.
"""

from __future__ import annotations

from ..io.jobs import CoreJob, JobEvent

#: How often a timer drains a running job's events (seconds).
POLL_S = 0.25

#: Every `JobRunner` made (the add-on makes one of each kind).
RUNNERS: list["JobRunner"] = []


class JobRunner:
    """What Complete's queue and Complete All share: a `job` whose events go to `handle`,
    drained by a timer in the UI or waited for in background mode. Every runner made is in
    `RUNNERS`, so each sees the other's job (and Cancel stops both) without importing it."""

    job: CoreJob | None = None

    def __init__(self) -> None:
        RUNNERS.append(self)

    @property
    def busy(self) -> bool:
        return self.job is not None

    def handle(self, event: JobEvent) -> None:
        raise NotImplementedError

    def cancel(self) -> None:
        raise NotImplementedError

    def drain(self) -> bool:
        """Handle what arrived; True while there is more to do (the timer's path)."""
        if self.job is not None:
            for event in self.job.events():
                self.handle(event)
        return self.busy

    def run_blocking(self) -> None:
        """Run to the end synchronously (background mode, headless scripts). Ctrl-C stops the
        core the way Cancel does, so its checkpoint is kept for the next run."""
        try:
            while self.job is not None:
                self.job.wait(on_event=self.handle)  # its exit event finishes it (and starts the next)
        except KeyboardInterrupt:
            self.cancel()
            self.run_blocking()
            raise


def busy_runners() -> list[JobRunner]:
    return [r for r in RUNNERS if r.busy]
