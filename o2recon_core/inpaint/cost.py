"""What a learned in-painting backend costs, said while it runs.

A diffusion backend makes up to `depth_samples` calls per depth fill of each sketched frame,
then one per frame for the colour, each `diffusion_steps` denoising steps: on a CPU that is
hours at SD's size (docs/inpaint.md). `StepMeter` counts the stage's denoising steps: every
step is a progress event (stage `inpaint diffusion`, step and total over the whole stage, so
the Reporter's ETA is the stage's), and on CPU, once the first steps are timed, one log line
estimates the whole stage and names the settings that cut it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.progress import Reporter

PROGRESS_STAGE = "inpaint diffusion"
TIMED_STEPS = 3  # denoising steps timed before the estimate (each call's first one excluded: warm-up)


def duration_text(seconds: float) -> str:
    """'42 s', '17 min', '3 h 05 min'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    minutes = int(round(seconds / 60))
    return f"{minutes} min" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


def cutting_settings(config: InpaintConfig) -> str:
    """The settings that make the stage cheaper, as the `--set` a user types."""
    tips = [f"--set inpaint.diffusion_steps=N (now {config.diffusion_steps} per call)",
            f"--set inpaint.diffusion_size=256 (the crop; now {config.diffusion_size}, cost ~ its square)",
            f"--set inpaint.depth_samples=N (now {config.depth_samples} per depth fill)"]
    if config.depth_fill == "select":
        tips.append("--set inpaint.depth_fill=depth (one depth fill per sketched frame instead of two)")
    return ", ".join(tips) + ", or --backend classical (seconds, no model)"


@dataclass
class StepMeter:
    """Counts a stage's denoising steps (`step`, from the pipeline's per-step callback)."""

    reporter: Reporter
    config: InpaintConfig
    device: str
    calls: dict[str, int]  # phase -> the most backend calls it makes (colour: every frame)
    phase: str = "depth"
    done: int = 0
    _made: dict[str, int] = field(default_factory=dict)  # calls started per phase
    _started: float = 0.0
    _last: float | None = None
    _intervals: list[float] = field(default_factory=list)
    _estimated: bool = False

    @property
    def steps(self) -> int:
        return self.config.diffusion_steps

    @property
    def total(self) -> int:
        return self.steps * sum(self.calls.values())

    def start(self) -> None:
        """Step 0 of the stage (starts the Reporter's ETA clock)."""
        self._started = time.monotonic()
        self.reporter.progress(PROGRESS_STAGE, 0, self.total, message="loading done, first call")

    def enter(self, phase: str, calls: int | None = None) -> None:
        """The stage moves to `phase`; `calls` replaces its planned count once it is known."""
        self.phase = phase
        if calls is not None:
            self.calls[phase] = calls

    def step(self, index: int) -> None:
        """Denoising step `index` (0-based) of the current call has finished."""
        now = time.monotonic()
        if index == 0:
            self._made[self.phase] = self._made.get(self.phase, 0) + 1
        elif self._last is not None:
            self._intervals.append(now - self._last)
        self._last = now
        self.done += 1
        made = self._made.get(self.phase, 0)
        self.reporter.progress(PROGRESS_STAGE, self.done, max(self.total, self.done),
                               message=f"{self.phase} call {made}/{self.calls.get(self.phase, made)}, "
                                       f"step {index + 1}/{self.steps}")
        if not self._estimated and self.device == "cpu" and (len(self._intervals) >= TIMED_STEPS
                                                             or index == self.steps - 1):
            self._estimated = True
            self.reporter.log(self.estimate_line())

    def per_step_s(self) -> float:
        """The median timed step; with one step per call, the mean time per step so far."""
        if self._intervals:
            return float(np.median(self._intervals))
        return (time.monotonic() - self._started) / max(self.done, 1)

    def estimate_line(self) -> str:
        """One sentence: the step time, the stage's steps and time, and what cuts it."""
        per_step = self.per_step_s()
        guided = " (guidance doubles the batch)" if self.config.guidance_scale > 1 else ""
        calls = " + ".join(f"{n} {phase}" for phase, n in self.calls.items() if n)
        return (f"diffusers on {self.device}: {per_step:.2f} s per denoising step at "
                f"{self.config.diffusion_size}x{self.config.diffusion_size}{guided}; this stage makes up to "
                f"{calls} calls x {self.steps} steps = {self.total} steps: about "
                f"{duration_text(per_step * self.total)} of denoising. To cut it: {cutting_settings(self.config)}")
