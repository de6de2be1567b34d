"""`InpaintConfig`: every setting of the in-painting stage, with the paper's and release's defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from o2recon_core.errors import ConfigError
from o2recon_core.scan.up import parse_up

Backend = Literal["classical", "diffusers"]
SurfaceCheck = Literal["off", "floor", "all"]
DepthFill = Literal["depth", "upright", "select"]
SketchLevel = Literal["exact", "tidy", "rough"]
TrimRule = Literal["spill", "fixed"]


@dataclass
class InpaintConfig:
    """Settings of `run_inpaint_stage`.

    Ablations of the paper's Table 3: `project_masks=False` is 'v1' (no in-painting: updated
    masks = visible masks); `project_masks=True, inpaint_color=False` is 'v2' (updated masks =
    visible masks OR cleaned projected masks, colours unchanged); both True is the full stage.

    Kernel sizes are the release's, for a 640 px wide depth grid; `kernel_reference_width` scales
    them to the views' grid (None: use them as given). The default scales them as if the
    release's sizes were meant for a 2560 px grid, which leaves every clean-up kernel at one
    pixel on both the small (160 px) and the full-size (640 px) scenes: at 640 px the release's
    own sizes (reference 640) made the projected masks looser than the object on every object
    measured (docs/inpaint.md), and the small scenes had always run with one-pixel kernels.
    """

    backend: Backend = "classical"
    model_path: Path | None = None  # diffusers: a StableDiffusionInpaintPipeline folder
    seed: int = 0
    device: str | None = None  # diffusers: 'cuda', 'cpu', ...; None picks CUDA when available
    sketch_views: int = 2  # K frames sketched by --simulate-sketch
    # how carefully --simulate-sketch draws: 'exact' the hidden part itself, 'tidy' close to the hidden
    # silhouette, 'rough' offset, thin parts missed, spilling 5-10 % of the object's width
    # (inpaint/sketch.py, docs/inpaint.md)
    sketch_level: SketchLevel = "tidy"
    # the scan's up ('z', '-y', 'x,y,z'), for the rare scan where the estimate (scan/up.py) is wrong;
    # None: estimated. Read where the object views are built, so it reaches every later stage
    up: str | None = None
    depth_samples: int = 8  # repeat-and-select: depth in-paintings per sketched frame
    # what the depth in-painting fills: 'depth' z-depth (the paper), 'upright' the level range
    # (vertical faces stay vertical, inpaint/depth.py), 'select' both, keeping for the object the
    # one the other sketched frames contradict least (needs two sketches; else 'depth')
    depth_fill: DepthFill = "select"
    project_masks: bool = True
    inpaint_color: bool = True
    free_space_check: bool = True  # depth tests in the projection (False: the release's plain splat)
    # with them, points on a surface the target sees that is not the object are dropped too:
    # 'floor' only for points at floor height (sketch spill at the base), 'all' for every point
    # (also removes hidden parts touching their occluder), 'off'
    surface_check: SurfaceCheck = "floor"
    floor_band_m: float = 0.05
    free_space_margin_m: float = 0.05  # plus 3 sigma of the depth sensor's noise at that depth
    # sketched pixels whose in-painted point two of the scan's frames saw through (any frame, not
    # only the object's views: scan/seen_through.py) leave the mask before it is projected
    scan_free_space: bool = True
    floor_check: bool = True  # sketched points below the estimated floor (along the scan's up) are dropped
    floor_margin_m: float = 0.03
    # sketched pixels whose in-painted point another sketched frame sees outside its sketch (and
    # outside the object) leave the mask. Off by default: it measured better masks but not better
    # meshes on the generated chairs (docs/inpaint.md)
    sketch_consensus: bool = False
    # px at kernel_reference_width: another sketched frame's (sketch OR visible) mask is dilated by
    # this before it judges a point (sketch consensus and depth_fill='select')
    consensus_tolerance: int = 5
    # the most, as a fraction of the image width, taken off the sketch's outer outline before
    # anything reads it: people paint over the edges, and behind an occluder nothing else can take
    # that spill back, so the hidden part came out wider than the object (docs/inpaint.md). Where
    # the sketch meets the visible mask nothing is taken. 0: the sketch as painted
    sketch_trim: float = 0.03
    # how much of that is taken (inpaint/trim.py): 'spill' drops the sketched pixels where the frame
    # sees background behind the object, then trims the outline by as far as those ran past what
    # could be hidden (nothing for a careful sketch); 'fixed' always takes the whole sketch_trim
    sketch_trim_rule: TrimRule = "spill"
    depth_fill_dilations: tuple[int, ...] = (3, 3)
    majority_min_count: int = 5  # of 9 in a 3x3 window
    clean_dilations: tuple[int, ...] = (5, 5, 3)  # before subtracting the visible mask
    context_dilations: tuple[int, ...] = (5, 5, 3)  # after subtracting it
    kernel_reference_width: int | None = 2560
    max_hole_fraction: float = 0.0005  # enclosed holes up to this fraction of the image get filled
    max_splat: int = 7  # largest splat footprint (px) when the target camera is closer
    dark_threshold: int = 10  # in-painted pixels darker than this (grey) leave the mask
    # diffusers backend
    diffusion_size: int = 512
    diffusion_steps: int = 50
    guidance_scale: float = 7.5
    crop_enlarge: float = 1.2

    def validate(self) -> None:
        """Raise ConfigError for settings that cannot work, before any work starts."""
        if self.backend not in ("classical", "diffusers"):
            raise ConfigError(f"unknown in-painting backend {self.backend!r} (classical or diffusers)")
        if self.backend == "diffusers" and self.model_path is None:
            raise ConfigError("the diffusers backend needs --model PATH (a Stable Diffusion in-painting folder)")
        if self.surface_check not in ("off", "floor", "all"):
            raise ConfigError(f"surface_check must be 'off', 'floor' or 'all', not {self.surface_check!r}")
        if self.depth_fill not in ("depth", "upright", "select"):
            raise ConfigError(f"depth_fill must be 'depth', 'upright' or 'select', not {self.depth_fill!r}")
        if self.depth_samples < 1:
            raise ConfigError(f"depth_samples must be at least 1, not {self.depth_samples}")
        if self.sketch_level not in ("exact", "tidy", "rough"):
            raise ConfigError(f"sketch_level must be 'exact', 'tidy' or 'rough', not {self.sketch_level!r}")
        if self.sketch_trim_rule not in ("spill", "fixed"):
            raise ConfigError(f"sketch_trim_rule must be 'spill' or 'fixed', not {self.sketch_trim_rule!r}")
        if not 0.0 <= self.sketch_trim < 0.5:
            raise ConfigError(f"sketch_trim is a fraction of the image width in [0, 0.5), not {self.sketch_trim}")
        if self.sketch_views < 1:
            raise ConfigError(f"sketch views must be at least 1, not {self.sketch_views}")
        if not 0 <= self.dark_threshold <= 255:
            raise ConfigError(f"dark_threshold must be in 0..255, not {self.dark_threshold}")
        if self.up is not None:
            parse_up(self.up)
        if self.diffusion_size % 8:
            raise ConfigError(f"diffusion_size must be a multiple of 8, not {self.diffusion_size}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model_path"] = None if self.model_path is None else str(self.model_path)
        return d
