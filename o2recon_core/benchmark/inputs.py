"""What every method of a benchmark run gets: the run's settings, one object's inputs, and the
switches of an ablation rung. Shared by the registry (`methods.py`) and the learned methods
(`learned.py`), which must not import each other both ways."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from o2recon_core.inpaint.config import SketchLevel
from o2recon_core.progress import Reporter
from o2recon_core.views import ObjectViews


@dataclass(frozen=True)
class RunSettings:
    """What the command line and the suite chose for every learned method of a run."""

    preset: str = "fast"  # Config preset
    iterations: int | None = None  # overrides the preset's iteration count (the suite's budget)
    device: str = "cpu"
    clip_path: Path | None = None
    seed: int = 0
    train_overrides: dict = field(default_factory=dict)  # dotted Config settings of the suite

    def to_json(self) -> dict:
        return {"preset": self.preset, "iterations": self.iterations, "device": self.device,
                "clip_path": None if self.clip_path is None else str(self.clip_path), "seed": self.seed,
                "train_overrides": dict(self.train_overrides)}

    @classmethod
    def from_json(cls, d: dict) -> "RunSettings":
        clip = d.get("clip_path")
        return cls(preset=d["preset"], iterations=d.get("iterations"), device=d["device"],
                   clip_path=None if clip is None else Path(clip), seed=int(d.get("seed", 0)),
                   train_overrides=dict(d.get("train_overrides", {})))


@dataclass
class UnitInputs:
    """One object as every method sees it. The prepared arrays are read on first use, so a method
    that reloads the object from the scene (`o2recon`) holds no second copy in its peak memory."""

    folder: Path  # the prepared object: views/, sketches[-LEVEL].npz, amodal.npz
    scene: Path  # the generated scene it comes from
    object_id: int
    work: Path  # the method's own folder for this object
    settings: RunSettings
    reporter: Reporter
    sketch_level: SketchLevel = "tidy"  # which of the shared simulated sketches `sketches` reads
    #: Seconds per stage, filled by the method as it runs (in-painting, training, extraction), so
    #: that a unit's time can be taken apart without a profiler.
    stage_times: dict[str, float] = field(default_factory=dict)

    @cached_property
    def views(self) -> ObjectViews:
        return ObjectViews.load(self.folder / "views")

    @cached_property
    def sketches(self) -> dict[int, np.ndarray]:
        """Frame id -> sketched (hidden-part) mask at `sketch_level`, shared by all methods."""
        with np.load(self.folder / sketch_file(self.sketch_level)) as data:
            return {int(k): data[k] for k in data.files}

    @cached_property
    def amodal(self) -> np.ndarray:
        """(N, H, W) amodal gt: the in-painting stage reports mask IoU with it, never trains on it."""
        with np.load(self.folder / "amodal.npz") as data:
            return data["amodal"]


def sketch_file(level: SketchLevel) -> str:
    """The prepared object's file of shared sketches at `level` (tidy keeps the original name)."""
    return "sketches.npz" if level == "tidy" else f"sketches-{level}.npz"


@dataclass(frozen=True)
class Variant:
    """One rung of the ablation ladder: which stage switches are on."""

    project_masks: bool
    inpaint_color: bool
    cascade: bool
    semantic: bool

    @property
    def inpaints(self) -> bool:
        return self.project_masks or self.inpaint_color
