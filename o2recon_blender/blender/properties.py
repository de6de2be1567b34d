"""Per-scene state kept in the .blend: the imported scan, its objects and frames, job progress."""

from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from .materials import set_completed_tint


class O2ReconObjectItem(bpy.types.PropertyGroup):
    object_id: IntProperty(name="ID")
    label: StringProperty(name="Label")
    frames: IntProperty(name="Frames", description="Frames where the object is big enough to use")
    visible_px: IntProperty(name="Visible Pixels")
    occlusion: FloatProperty(name="Hidden", description="Fraction hidden (ground truth); -1 when unknown",
                             default=-1.0)
    usable: BoolProperty(name="Usable", description="Seen in enough frames to be reconstructed (by the release's "
                                                    "rule, or the relative one for small or mostly hidden objects)")
    selected: BoolProperty(name="Complete", description="Queue this object when completing")
    status: StringProperty(name="Status", description="queued, running, done, stopped (can resume), failed or cancelled")
    views: StringProperty(name="Views", description="The core's training frames for this object, space-separated")
    suggested: StringProperty(name="Suggested", description="Frames the core suggests sketching, best first")

    def view_ids(self) -> list[int]:
        """The frames the core trains on, as the core chose them."""
        return [int(v) for v in self.views.split()]

    def suggested_ids(self) -> list[int]:
        """The frames the core suggests sketching (`suggested_sketch_frames`), best first."""
        return [int(v) for v in self.suggested.split()]

    def sketch_frame_ids(self) -> list[int]:
        """The frames offered for sketching: the core's suggestions first, then the training views
        (the core adds any sketched frame to the views)."""
        suggested = self.suggested_ids()
        return suggested + [f for f in self.view_ids() if f not in suggested]


class O2ReconFrameItem(bpy.types.PropertyGroup):
    frame_id: IntProperty(name="Frame")
    visible_px: IntProperty(name="Visible Pixels")
    hidden: FloatProperty(name="Hidden", description="Fraction of the object hidden in this frame")
    exact: BoolProperty(name="Exact", description="Hidden fraction from ground truth rather than estimated")
    sketched: BoolProperty(name="Sketched", description="A sketch is saved for this frame")
    suggested: BoolProperty(name="Suggested", description="The core suggests sketching this frame")


class O2ReconSceneState(bpy.types.PropertyGroup):
    scan_path: StringProperty(name="Scan", subtype="FILE_PATH")
    scan_name: StringProperty(name="Scan Name")
    objects: CollectionProperty(type=O2ReconObjectItem)
    active_object: IntProperty(name="Object", default=0)
    frames: CollectionProperty(type=O2ReconFrameItem)
    frames_object_id: IntProperty(name="Frames Of", default=-1, description="Object the frame list belongs to")
    active_frame: IntProperty(name="Frame", default=0)
    points: PointerProperty(name="Points", type=bpy.types.Object)
    listing: BoolProperty(name="Listing Objects", description="The core is surveying the scan's frames")
    listing_percent: FloatProperty(name="Listing", subtype="PERCENTAGE", min=0.0, max=100.0)
    preset: bpy.props.EnumProperty(name="Preset", items=[
        ("fast", "Fast", "Minutes on a CPU"),
        ("extended", "Extended", "Fast's losses at the paper's 50k iterations (hours, GPU)"),
        ("paper", "Paper", "The paper's losses and schedule exactly (hours, GPU)")])
    iters: IntProperty(name="Iterations", default=0, min=0, description="Override the preset's iterations (0: keep)")
    simulate_sketch: BoolProperty(name="Simulate Sketches",
                                  description="Draw sketches from ground truth (generated scenes only)")
    sketch_trim: bpy.props.EnumProperty(name="Sketch Trim", default="spill", items=[
        ("spill", "Trim Spill", "Drop what the scan shows is background behind the object, and trim the outline by "
                                "as far as the strokes ran past it there (a careful sketch keeps every pixel)"),
        ("fixed", "Fixed 3 %", "Take 3 % of the image width off every sketch's outline (eats thin hidden parts)"),
        ("off", "As Painted", "Use the sketches exactly as painted")])
    job_running: BoolProperty(name="Running")
    job_object_id: IntProperty(name="Running Object", default=-1)
    job_stage: StringProperty(name="Stage")
    job_percent: FloatProperty(name="Progress", subtype="PERCENTAGE", min=0.0, max=100.0)
    job_loss: StringProperty(name="Loss")
    job_eta: StringProperty(name="Time Left")
    job_message: StringProperty(name="Message")
    last_error: StringProperty(name="Last Error")
    room_path: StringProperty(name="Room", subtype="DIR_PATH", description="The imported room folder (room.json)")
    room_frame: PointerProperty(name="Room Frame", type=bpy.types.Object,
                                description="The empty a room imported without its scan hangs from")
    tint_completed: BoolProperty(name="Tint Made-Up Part", default=False,
                                 update=lambda self, context: self.apply_tint(),
                                 description="Tint what the completion invented (vertices the scan did not see) "
                                             "on every completed mesh")

    def active_item(self) -> O2ReconObjectItem | None:
        return self.objects[self.active_object] if 0 <= self.active_object < len(self.objects) else None

    def apply_tint(self) -> None:
        """`tint_completed` onto the materials (its update: the annotation's lambda cannot see
        this module's names, a method can)."""
        set_completed_tint(self.tint_completed)

    def item(self, object_id: int) -> O2ReconObjectItem | None:
        return next((o for o in self.objects if o.object_id == object_id), None)


def tag_redraw() -> None:
    """Redraw the 3D views: a timer changing this state does not redraw the panels itself."""
    wm = bpy.context.window_manager
    for window in wm.windows if wm is not None else ():
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


CLASSES = (O2ReconObjectItem, O2ReconFrameItem, O2ReconSceneState)


def register() -> None:
    bpy.types.Scene.o2recon = PointerProperty(type=O2ReconSceneState)


def unregister() -> None:
    del bpy.types.Scene.o2recon
