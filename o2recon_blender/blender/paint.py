"""Sketch the hidden part of an object on one of its frames, and save it as the core's sketch PNG.

Two images per (object, frame), on the depth grid the core's views use: a *base* (the frame's
colour, the object's visible mask tinted) and the *sketch* the artist paints on, which starts as
the base plus any saved strokes drawn in `STROKE`. A pixel counts as sketched when its colour has
moved at least halfway from the base towards `STROKE` (soft brush edges fade out) and it is not
erased (alpha >= 0.5: the image eraser removes alpha). Saving writes white-on-black
`<work>/<scan>/<object>/sketches/<frame>.png`, which `o2recon_core.inpaint.sketch.load_sketches`
reads; an empty sketch removes the file, since the core rejects empty sketches.
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from o2recon_core.masks import clean_mask

from .import_scan import cached_scene, image_from_rgb
from .preferences import settings

STROKE = np.array([1.0, 0.0, 1.0], np.float32)  # magenta: rare in scans, distinct from the tint
TINT = np.array([0.1, 0.9, 0.3], np.float32)
TINT_WEIGHT = 0.45
BRUSH_ASSET = "brushes/essentials_brushes-mesh_texture.blend/Brush/Paint Hard"


def _names(scan: str, object_id: int, frame_id: int) -> tuple[str, str]:
    key = f"{scan} {int(object_id)}/{int(frame_id)}"
    return f"O2R base {key}", f"O2R sketch {key}"


def image_rgba(image: bpy.types.Image) -> np.ndarray:
    """(H, W, 4) float32, top row first (Blender stores rows bottom to top)."""
    w, h = image.size
    buf = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(buf)
    return buf.reshape(h, w, 4)[::-1]


def set_image_rgba(image: bpy.types.Image, rgba: np.ndarray) -> None:
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], dtype=np.float32).ravel())
    image.update()


def base_rgb(color: np.ndarray, visible: np.ndarray) -> np.ndarray:
    rgb = color.astype(np.float32) / 255.0
    rgb[visible] = (1.0 - TINT_WEIGHT) * rgb[visible] + TINT_WEIGHT * TINT
    return rgb


def sketched_pixels(sketch: np.ndarray, base: np.ndarray) -> np.ndarray:
    """(H, W) bool from the sketch and base RGBA arrays (see the module docstring)."""
    towards = STROKE - base[..., :3]
    moved = np.einsum("hwc,hwc->hw", sketch[..., :3] - base[..., :3], towards)
    reach = np.einsum("hwc,hwc->hw", towards, towards)
    return (moved >= 0.5 * reach) & (reach > 1e-6) & (sketch[..., 3] >= 0.5)


def read_sketch_png(path: Path) -> np.ndarray:
    """A saved sketch as (H, W) bool, read through Blender (no Pillow in Blender's Python)."""
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        image.colorspace_settings.name = "Non-Color"
        rgba = image_rgba(image)
    finally:
        bpy.data.images.remove(image)
    return rgba[..., :3].max(axis=2) > 0.5


def write_sketch_png(path: Path, mask: np.ndarray) -> None:
    """White strokes on black, written beside `path` and renamed into place (never half-written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = mask.shape
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    image = bpy.data.images.new("O2R sketch export", w, h, alpha=False)
    try:
        rgba = np.zeros((h, w, 4), np.float32)
        rgba[mask, :3] = 1.0
        rgba[..., 3] = 1.0
        set_image_rgba(image, rgba)
        image.filepath_raw = str(tmp)
        image.file_format = "PNG"
        image.save()
        os.replace(tmp, path)
    finally:
        bpy.data.images.remove(image)
        if tmp.exists():
            tmp.unlink()


def sketch_images(context: bpy.types.Context, object_id: int, frame_id: int) -> tuple[bpy.types.Image, bpy.types.Image]:
    """(base, sketch) images for a frame. An open sketch keeps its (maybe unsaved) strokes; a new
    one starts from the saved PNG when there is one."""
    state = context.scene.o2recon
    item = state.item(object_id)
    if item is None or frame_id not in item.sketch_frame_ids():
        raise ValueError(f"frame {frame_id} is not offered for sketching object {object_id}")
    frame = cached_scene(state.scan_path).rgbd(frame_id)
    base = base_rgb(frame.color, clean_mask(frame.instance == object_id))
    base_name, sketch_name = _names(state.scan_name, object_id, frame_id)
    base_image = image_from_rgb(base_name, base)
    existing = bpy.data.images.get(sketch_name)
    if existing is not None and tuple(existing.size) == tuple(base_image.size):
        return base_image, existing
    strokes = base.copy()
    saved = settings(context).sketch_dir(state.scan_name, object_id) / f"{frame_id}.png"
    if saved.is_file():
        painted = read_sketch_png(saved)
        if painted.shape != strokes.shape[:2]:
            raise ValueError(f"{saved}: sketch is {painted.shape[1]}x{painted.shape[0]}, this frame is "
                             f"{strokes.shape[1]}x{strokes.shape[0]}; move it away to sketch here")
        strokes[painted] = STROKE
    sketch_image = image_from_rgb(sketch_name, strokes)
    return base_image, sketch_image


def save_sketch(context: bpy.types.Context, object_id: int, frame_id: int) -> int:
    """Write the frame's sketch PNG (or remove it when nothing is painted); returns painted pixels."""
    state = context.scene.o2recon
    base_name, sketch_name = _names(state.scan_name, object_id, frame_id)
    base, sketch = bpy.data.images.get(base_name), bpy.data.images.get(sketch_name)
    if base is None or sketch is None:
        raise ValueError(f"frame {frame_id} of object {object_id} is not open for sketching")
    mask = sketched_pixels(image_rgba(sketch), image_rgba(base))
    path = settings(context).sketch_dir(state.scan_name, object_id) / f"{frame_id}.png"
    if mask.any():
        write_sketch_png(path, mask)
    elif path.exists():
        path.unlink()
    sketch.pack()  # keep the strokes in the .blend too
    return int(mask.sum())


def sketch_count(context: bpy.types.Context, object_id: int) -> int:
    state = context.scene.o2recon
    folder = settings(context).sketch_dir(state.scan_name, object_id)
    return len([p for p in folder.glob("*.png") if p.stem.isdigit()]) if folder.is_dir() else 0


def _image_editor(context: bpy.types.Context) -> bpy.types.Area | None:
    """An Image Editor to paint in: an open one, else the current area split in two."""
    screen = context.screen
    if screen is None:
        return None
    for area in screen.areas:
        if area.type == "IMAGE_EDITOR":
            return area
    area = context.area or max(screen.areas, key=lambda a: a.width * a.height)
    with context.temp_override(area=area):
        bpy.ops.screen.area_split(direction="VERTICAL", factor=0.5)
    new = max((a for a in screen.areas if a.type == area.type), key=lambda a: a.x)
    new.type = "IMAGE_EDITOR"
    return new


def show_for_painting(context: bpy.types.Context, image: bpy.types.Image) -> bool:
    """Show `image` in paint mode with a hard brush in the stroke colour; False when headless."""
    if bpy.app.background:
        return False
    area = _image_editor(context)
    if area is None:
        return False
    space = area.spaces.active
    space.image = image
    space.ui_mode = "PAINT"
    with context.temp_override(area=area, space_data=space):
        try:
            bpy.ops.brush.asset_activate(asset_library_type="ESSENTIALS", relative_asset_identifier=BRUSH_ASSET)
        except (RuntimeError, AttributeError):  # older Blender: brushes are data blocks
            pass
    paint = context.scene.tool_settings.image_paint
    unified = getattr(paint, "unified_paint_settings", None)
    brush = paint.brush
    for holder in (unified, brush):
        if holder is not None and hasattr(holder, "color"):
            holder.color = STROKE.tolist()
    return True


class _FrameOperator:
    object_id: bpy.props.IntProperty(default=-1, options={"SKIP_SAVE"})
    frame_id: bpy.props.IntProperty(default=-1, options={"SKIP_SAVE"})

    def target(self, context: bpy.types.Context) -> tuple[int, int]:
        """The operator's ids, else the sketch shown in the Image Editor, else the panel's choice."""
        state = context.scene.o2recon
        oid, fid = self.object_id, self.frame_id
        shown = getattr(getattr(context, "space_data", None), "image", None)
        if oid < 0 and fid < 0 and shown is not None and shown.name.startswith(f"O2R sketch {state.scan_name} "):
            oid, fid = (int(v) for v in shown.name.rsplit(" ", 1)[1].split("/"))
        if oid < 0 and state.active_item() is not None:
            oid = state.active_item().object_id
        if fid < 0 and 0 <= state.active_frame < len(state.frames):
            fid = state.frames[state.active_frame].frame_id
        return oid, fid


class O2RECON_OT_sketch_open(_FrameOperator, bpy.types.Operator):
    """Open the frame in the Image Editor to paint the object's hidden part"""

    bl_idname = "o2recon.sketch_open"
    bl_label = "Sketch Frame"

    def execute(self, context: bpy.types.Context) -> set[str]:
        oid, fid = self.target(context)
        try:
            _, sketch = sketch_images(context, oid, fid)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        shown = show_for_painting(context, sketch)
        self.report({"INFO"}, f"Paint the hidden part of object {oid} on frame {fid}, then Save Sketch"
                    if shown else f"Sketch image {sketch.name} ready")
        return {"FINISHED"}


class O2RECON_OT_sketch_save(_FrameOperator, bpy.types.Operator):
    """Save the painted strokes as the sketch the core reads"""

    bl_idname = "o2recon.sketch_save"
    bl_label = "Save Sketch"

    def execute(self, context: bpy.types.Context) -> set[str]:
        oid, fid = self.target(context)
        try:
            painted = save_sketch(context, oid, fid)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        refresh_sketched(context, oid)
        n = sketch_count(context, oid)
        self.report({"INFO"}, f"Frame {fid}: {painted} px sketched; {n} frame(s) of object {oid} have sketches"
                    if painted else f"Frame {fid}: nothing painted, sketch removed")
        return {"FINISHED"}


class O2RECON_OT_sketch_clear(_FrameOperator, bpy.types.Operator):
    """Remove this frame's sketch and restore the unpainted image"""

    bl_idname = "o2recon.sketch_clear"
    bl_label = "Clear Sketch"

    def execute(self, context: bpy.types.Context) -> set[str]:
        oid, fid = self.target(context)
        state = context.scene.o2recon
        path = settings(context).sketch_dir(state.scan_name, oid) / f"{fid}.png"
        if path.exists():
            path.unlink()
        base_name, sketch_name = _names(state.scan_name, oid, fid)
        if bpy.data.images.get(base_name) and bpy.data.images.get(sketch_name):
            set_image_rgba(bpy.data.images[sketch_name], image_rgba(bpy.data.images[base_name]))
        refresh_sketched(context, oid)
        return {"FINISHED"}


def refresh_sketched(context: bpy.types.Context, object_id: int) -> None:
    state = context.scene.o2recon
    if state.frames_object_id != object_id:
        return
    folder = settings(context).sketch_dir(state.scan_name, object_id)
    for f in state.frames:
        f.sketched = (folder / f"{f.frame_id}.png").is_file()


CLASSES = (O2RECON_OT_sketch_open, O2RECON_OT_sketch_save, O2RECON_OT_sketch_clear)
