"""User sketches: reading them from PNG files, and simulating them from amodal ground truth.

File format: one PNG per sketched frame, named `<frame id>.png`, on the depth grid (the views'
size) or at colour resolution. A pixel is sketched when any colour channel is non-zero and, for
images with an alpha channel, it is not fully transparent: white strokes on black, or any colour
on a transparent layer, both work. Any frame where the object is visible can carry a sketch: the
frame joins the object's views (`sketched_views`). Temporary files of an interrupted save are
skipped.

Simulated sketches (for benchmarks and tests) model a person with a brush: they sketch the frames
`objects.suggest_sketch_frames` proposes (no ground truth involved in the choice) and paint the
hidden part at one of three levels of care (`inpaint.sketch_level`): `exact` is the hidden part
itself (a careful user who traces the outline; `exact_sketch`), `tidy` traces the hidden
silhouette closely, a little grown (near an oracle; `tidy_sketch`), `rough` is a hurried stroke:
offset, thin parts missed, spilling well past the outline, wobbly (`rough_sketch`).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from o2recon_core.camera import Intrinsics, resample_to_camera
from o2recon_core.errors import O2ReconError
from o2recon_core.fileio import is_temporary
from o2recon_core.inpaint.config import SketchLevel
from o2recon_core.objects import (ObjectSelection, ProgressFn, load_object_views, require_object,
                                  suggest_sketch_frames)
from o2recon_core.progress import QUIET, Reporter
from o2recon_core.scan.groundtruth import amodal_dir, amodal_masks
from o2recon_core.scan.scene import Scene
from o2recon_core.views import ObjectViews


def _read_sketch_png(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im.convert("RGBA") if im.mode in ("P", "PA", "LA", "RGBA") else im.convert("RGB"))
    except (OSError, UnidentifiedImageError) as exc:
        raise O2ReconError(f"{path}: unreadable sketch image ({exc})") from exc
    painted = arr[..., :3].max(axis=2) > 0
    if arr.shape[2] == 4:
        painted &= arr[..., 3] > 0
    return painted


class SketchFiles(NamedTuple):
    """A sketch folder's PNGs by frame id, and every other entry with the reason it is not read."""

    files: dict[int, Path]
    ignored: dict[str, str]

    def ignored_line(self, folder: str | Path) -> str | None:
        """One sentence for the user naming the ignored entries, or None when every file was read."""
        if not self.ignored:
            return None
        return (f"{folder}: ignored {len(self.ignored)} file(s) in the sketch folder: "
                + "; ".join(f"{name} ({why})" for name, why in sorted(self.ignored.items())))


def sketch_files(folder: str | Path) -> SketchFiles:
    """`folder`'s sketch PNGs by frame id (`.png` in any case: `1.PNG` too) and what was ignored
    (an interrupted save's temporary files, other files, sub-folders); a PNG not named by a frame
    id, two PNGs for one frame, or no PNG at all is an error naming the folder or file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise O2ReconError(f"{folder}: sketch folder does not exist")
    files: dict[int, Path] = {}
    ignored: dict[str, str] = {}
    for path in sorted(folder.iterdir()):
        if is_temporary(path):
            ignored[path.name] = "temporary file of an interrupted save"
        elif path.is_dir():
            ignored[path.name] = "a folder"
        elif path.suffix.lower() != ".png":
            ignored[path.name] = "not a .png"
        elif not path.stem.isdigit():
            raise O2ReconError(f"{path}: sketch files are named by frame id, e.g. 120.png")
        elif int(path.stem) in files:
            raise O2ReconError(f"{path}: a second sketch for frame {int(path.stem)} (beside {files[int(path.stem)].name})")
        else:
            files[int(path.stem)] = path
    if not files:
        raise O2ReconError(f"{folder}: no sketch PNGs (<frame id>.png) found"
                           + (f"; ignored: {', '.join(sorted(ignored))}" if ignored else ""))
    return SketchFiles(files, ignored)


def load_sketches(folder: str | Path, frame_ids: list[int], grid: Intrinsics,
                  color_intrinsics: Intrinsics | None = None) -> dict[int, np.ndarray]:
    """Sketch masks by frame id from `folder/<frame>.png` (bool, on the depth grid `grid`).

    Colour-resolution sketches are resampled through the intrinsics when `color_intrinsics` is
    given. A PNG named after a frame the views lack (`sketched_views` adds the sketched frames to
    them), a wrong size, or no sketch at all is an error naming the file: a silently ignored
    sketch would be worse.
    """
    wanted = {int(f) for f in frame_ids}
    sketches: dict[int, np.ndarray] = {}
    for frame, path in sketch_files(folder).files.items():
        if frame not in wanted:
            raise O2ReconError(f"{path}: frame {frame} is not one of this object's views "
                               f"({', '.join(map(str, sorted(wanted)))})")
        mask = _read_sketch_png(path)
        if mask.shape == (grid.height, grid.width):
            pass
        elif color_intrinsics is not None and mask.shape == (color_intrinsics.height, color_intrinsics.width):
            mask = resample_to_camera(mask.astype(np.uint8), color_intrinsics, grid, nearest=True) > 0
        else:
            sizes = f"{grid.width}x{grid.height}"
            if color_intrinsics is not None:
                sizes += f" or {color_intrinsics.width}x{color_intrinsics.height}"
            raise O2ReconError(f"{path}: sketch is {mask.shape[1]}x{mask.shape[0]}, expected {sizes}")
        if not mask.any():
            raise O2ReconError(f"{path}: the sketch is empty (paint the hidden part in any non-black colour)")
        sketches[frame] = mask
    return sketches


def hidden_masks(visible: np.ndarray, amodal: np.ndarray) -> np.ndarray:
    """Per frame: the amodal mask's pixels the visible mask lacks."""
    return amodal.astype(bool) & ~visible.astype(bool)


def _ellipse(mask: np.ndarray, center: tuple[int, int], axes: tuple[int, int], angle: float, value: int) -> None:
    cv2.ellipse(mask, center, axes, angle, 0, 360, value, thickness=-1)


def exact_sketch(visible: np.ndarray, amodal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A careful user's sketch: exactly the hidden part (amodal minus visible), no spill, nothing
    missed. What a trim must leave alone (`rng` unused: the same signature as the others)."""
    return hidden_masks(visible, amodal)


def tidy_sketch(visible: np.ndarray, amodal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A careful person's sketch of the hidden part: close to the exact hidden silhouette.

    Model: the hidden region (amodal minus visible) grown by a random 0.5-2 % of the image
    width (people paint over the edges), with brush dabs (ellipses 1-3 % of the width) added at
    random points of its outline (a wobbly boundary that spills onto occluder and background) and
    a few smaller dabs removed near the outline (small misses).
    """
    H, W = visible.shape
    hidden = hidden_masks(visible, amodal)
    if not hidden.any():
        return hidden
    grow = max(1, int(round(rng.uniform(0.005, 0.02) * W)))
    sketch = cv2.dilate(hidden.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1,) * 2))
    contours, _ = cv2.findContours(sketch, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = np.concatenate([c.reshape(-1, 2) for c in contours], axis=0)
    n_add = int(rng.integers(4, 10))
    n_miss = int(rng.integers(1, 4))
    for value, count, scale in ((1, n_add, 1.0), (0, n_miss, 0.6)):
        for _ in range(count):
            x, y = outline[rng.integers(len(outline))]
            axes = tuple(max(1, int(round(a))) for a in rng.uniform(0.01, 0.03, 2) * W * scale)
            _ellipse(sketch, (int(x), int(y)), axes, float(rng.uniform(0, 180)), value)
    return sketch.astype(bool)


def rough_sketch(visible: np.ndarray, amodal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A hurried person's sketch of the hidden part, sized to the object (its amodal box here).

    Model, in order: thin parts are missed (a morphological opening of the hidden region with a
    disc of 6-10 % of the object's width removes legs and slats; where nothing thicker is hidden
    the whole hidden region is stroked); the stroke is offset by 2-5 % of the object's size in a
    random direction; it spills 5-10 % of the object's width past that outline, plus the radius
    of the brush (0.5-2 % of the image width, as `tidy_sketch` grows), the reach varying
    smoothly along the outline by up to +-40 % (a wobbly edge).
    """
    H, W = visible.shape
    hidden = hidden_masks(visible, amodal)
    if not hidden.any():
        return hidden
    ys, xs = np.nonzero(amodal)
    width = float(xs.max() - xs.min() + 1)
    size = max(width, float(ys.max() - ys.min() + 1))
    disc = 2 * int(round(rng.uniform(0.03, 0.05) * width)) + 1
    stroke = cv2.morphologyEx(hidden.astype(np.uint8), cv2.MORPH_OPEN,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (disc, disc)))
    if not stroke.any():
        stroke = hidden.astype(np.uint8)
    offset, angle = rng.uniform(0.02, 0.05) * size, rng.uniform(0.0, 2.0 * np.pi)
    shift = np.float32([[1, 0, offset * np.cos(angle)], [0, 1, offset * np.sin(angle)]])
    stroke = cv2.warpAffine(stroke, shift, (W, H), flags=cv2.INTER_NEAREST, borderValue=0)
    if not stroke.any():  # offset off the image: the stroke stays where it was
        stroke = hidden.astype(np.uint8)
    spill = rng.uniform(0.05, 0.10) * width + rng.uniform(0.005, 0.02) * W  # + the brush's own radius
    outside = cv2.distanceTransform((stroke == 0).astype(np.uint8), cv2.DIST_L2, 5)
    noise = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), max(1.0, 0.05 * size))
    noise *= 0.4 * spill / max(float(np.abs(noise).max()), 1e-6)
    return outside <= spill + noise


SKETCHERS = {"exact": exact_sketch, "tidy": tidy_sketch, "rough": rough_sketch}


def simulate_sketches(views: ObjectViews, amodal: np.ndarray, frames: list[int], seed: int,
                      level: SketchLevel = "tidy", min_hidden_fraction: float = 0.02) -> dict[int, np.ndarray]:
    """Simulated sketches by frame id on `frames` (views' frame ids, in the order a person would
    sketch them) at `level`; a frame hiding less than `min_hidden_fraction` of its amodal mask
    gets none."""
    amodal = np.asarray(amodal, dtype=bool)
    if amodal.shape != views.visible_masks.shape:
        raise ValueError(f"amodal masks of shape {amodal.shape} do not match the views {views.visible_masks.shape}")
    if level not in SKETCHERS:
        raise O2ReconError(f"unknown sketch level {level!r}; choose one of {', '.join(SKETCHERS)}")
    sketch = SKETCHERS[level]
    rng = np.random.default_rng(seed)
    out = {}
    for frame in frames:
        i = views.frame_ids.index(int(frame))
        hidden = int(hidden_masks(views.visible_masks[i], amodal[i]).sum())
        if hidden and hidden >= min_hidden_fraction * max(int(amodal[i].sum()), 1):
            out[int(frame)] = sketch(views.visible_masks[i], amodal[i], rng)
    return out


def sketched_views(scene: Scene, object_id: int, selection: ObjectSelection | None, sketch_dir: str | Path | None,
                   simulate_views: int | None, seed: int, on_progress: ProgressFn | None = None,
                   level: SketchLevel = "tidy", up: np.ndarray | None = None, reporter: Reporter = QUIET
                   ) -> tuple[ObjectViews, dict[int, np.ndarray], np.ndarray | None]:
    """A run's object views with its sketched frames among them, the sketches, and the amodal
    masks of the views (None without ground truth). `up`: the scan's up if the user gave it
    (`load_object_views` estimates it otherwise).

    The sketches are read from `sketch_dir`, or simulated on the first `simulate_views`
    suggested frames (`suggest_sketch_frames`; needs amodal ground truth to paint them).
    Simulation gives no sketch (an empty dict) where no suggested frame hides enough to sketch;
    the stage then keeps the visible masks and says so. Files of the sketch folder that are not
    read are named through `reporter`: a sketch silently left out would be worse.
    """
    if (sketch_dir is None) == (simulate_views is None):
        raise O2ReconError("give either a sketch folder or a number of views to simulate sketches for")
    require_object(scene, object_id)
    if sketch_dir is not None:
        found = sketch_files(sketch_dir)
        if found.ignored:
            reporter.log(found.ignored_line(sketch_dir))
        frames = sorted(found.files)
    elif amodal_dir(scene, object_id) is None:
        raise O2ReconError(f"{scene.path}: simulated sketches need amodal ground truth (a generated scene "
                           "with gt/amodal); sketch the hidden parts and pass --sketch DIR instead")
    else:
        frames = suggest_sketch_frames(scene, object_id, selection, simulate_views)
    views = load_object_views(scene, object_id, selection, on_progress, extra_frames=frames, up=up)
    amodal = amodal_masks(scene, object_id, views.frame_ids)
    if sketch_dir is not None:
        return views, load_sketches(sketch_dir, views.frame_ids, views.intrinsics, scene.color_intrinsics), amodal
    return views, simulate_sketches(views, amodal, frames, seed, level), amodal
