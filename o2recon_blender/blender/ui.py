"""The "O2-Recon" tab of the 3D view sidebar, and a sketch panel in the Image Editor."""

from __future__ import annotations

import bpy

from .complete_all import O2RECON_OT_complete_all
from .complete import O2RECON_OT_cancel, O2RECON_OT_complete, O2RECON_OT_discard_run, QUEUE, stopped_run
from .import_scan import IMPORT_SCENE_OT_o2recon_scan, O2RECON_OT_list_frames, hidden_instances
from .paint import O2RECON_OT_sketch_clear, O2RECON_OT_sketch_open, O2RECON_OT_sketch_save, sketch_count
from .place import MADE_UP_PROP, O2RECON_OT_toggle_points, placed_object
from .room import IMPORT_SCENE_OT_o2recon_room


def _hidden_text(value: float, exact: bool = True) -> str:
    if value < 0:
        return "?"
    return f"{value:.0%}" if exact else f"~{value:.0%}"


class O2RECON_UL_objects(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.prop(item, "selected", text="")
        row.label(text=f"{item.object_id} {item.label}", icon="MESH_CUBE" if item.usable else "CANCEL")
        row.label(text=f"{item.frames} fr")
        row.label(text=f"hidden {_hidden_text(item.occlusion)}")
        if item.status:
            row.label(text=item.status)


class O2RECON_UL_frames(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=f"frame {item.frame_id}" + (" (suggested)" if item.suggested else ""),
                  icon="BRUSH_DATA" if item.sketched else "IMAGE_DATA")
        row.label(text=f"hidden {_hidden_text(item.hidden, item.exact)}")
        row.label(text=f"{item.visible_px} px")


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "O2-Recon"


class _ScanSubPanel(_Panel):
    """Sub-panels of the Scan panel: shown once a scan is imported."""

    bl_parent_id = "O2RECON_PT_scan"

    @classmethod
    def poll(cls, context):
        return bool(context.scene.o2recon.scan_path)


class O2RECON_PT_scan(_Panel, bpy.types.Panel):
    bl_label = "Scan"

    def draw(self, context):
        layout = self.layout
        state = context.scene.o2recon
        row = layout.row(align=True)  # the scan as points, or the room as meshes
        row.operator(IMPORT_SCENE_OT_o2recon_scan.bl_idname, text="Import Scan (Points)", icon="IMPORT")
        row.operator(IMPORT_SCENE_OT_o2recon_room.bl_idname, text="Import Room (Meshes)", icon="MESH_DATA")
        if state.room_path or state.scan_path:
            layout.prop(state, "tint_completed", icon="SHADING_TEXTURE")
        if not state.scan_path:
            layout.label(text="No scan imported")
            return
        layout.label(text=state.scan_name, icon="SCENE_DATA")
        if state.listing:
            layout.progress(factor=state.listing_percent / 100.0, text=f"Listing objects {state.listing_percent:.0f}%")
        layout.template_list("O2RECON_UL_objects", "", state, "objects", state, "active_object", rows=6)


class O2RECON_PT_sketch(_ScanSubPanel, bpy.types.Panel):
    bl_label = "Sketch"

    def draw(self, context):
        layout = self.layout
        state = context.scene.o2recon
        item = state.active_item()
        if item is None:
            return
        layout.operator(O2RECON_OT_list_frames.bl_idname, icon="FILE_REFRESH")
        if state.frames_object_id == item.object_id:
            layout.template_list("O2RECON_UL_frames", "", state, "frames", state, "active_frame", rows=5)
            row = layout.row(align=True)
            row.operator(O2RECON_OT_sketch_open.bl_idname, icon="BRUSH_DATA")
            row.operator(O2RECON_OT_sketch_save.bl_idname, icon="FILE_TICK")
            row.operator(O2RECON_OT_sketch_clear.bl_idname, text="", icon="TRASH")
        n = sketch_count(context, item.object_id)
        layout.label(text=f"{n} frame(s) sketched (1-3 is what the paper uses)",
                     icon="CHECKMARK" if 1 <= n <= 3 else "INFO")
        layout.prop(state, "sketch_trim")


class O2RECON_PT_complete(_ScanSubPanel, bpy.types.Panel):
    bl_label = "Complete"

    def draw(self, context):
        layout = self.layout
        state = context.scene.o2recon
        row = layout.row(align=True)
        row.prop(state, "preset", text="")
        row.prop(state, "iters")
        layout.prop(state, "simulate_sketch")
        row = layout.row(align=True)
        row.operator(O2RECON_OT_complete.bl_idname, icon="PLAY")
        row.operator(O2RECON_OT_complete_all.bl_idname, icon="PLAY")
        row.operator(O2RECON_OT_cancel.bl_idname, icon="CANCEL")
        item = state.active_item()
        if item is not None and stopped_run(context, item.object_id) is not None:
            row = layout.row(align=True)
            row.label(text=f"Object {item.object_id} stopped: Complete resumes it", icon="RECOVER_LAST")
            row.operator(O2RECON_OT_discard_run.bl_idname, text="", icon="TRASH")
        if state.job_running:
            running = f"Object {state.job_object_id}" if state.job_object_id >= 0 else "Complete All"
            layout.label(text=f"{running}: {state.job_stage}")
            layout.progress(factor=state.job_percent / 100.0, text=f"{state.job_percent:.0f}%")
            if state.job_loss:
                layout.label(text=f"loss {state.job_loss}")
            if state.job_eta:
                layout.label(text=f"{state.job_eta} left", icon="TIME")
            if QUEUE.pending:
                layout.label(text=f"{len(QUEUE.pending)} more queued")
        if state.job_message:
            layout.label(text=state.job_message, icon="INFO")
        if state.last_error:
            box = layout.box()
            box.alert = True
            for i in range(0, min(len(state.last_error), 360), 60):
                box.label(text=state.last_error[i:i + 60], icon="ERROR" if i == 0 else "BLANK1")


class O2RECON_PT_place(_ScanSubPanel, bpy.types.Panel):
    bl_label = "Objects"

    def draw(self, context):
        layout = self.layout
        state = context.scene.o2recon
        item = state.active_item()
        if item is None:
            return
        obj = placed_object(item.object_id)
        layout.label(text=f"Completed: {obj.name}" if obj else "Not completed yet",
                     icon="OBJECT_DATA" if obj else "DOT")
        if obj is not None and MADE_UP_PROP in obj.data:
            layout.label(text=f"Made up: {obj.data[MADE_UP_PROP]:.0%} of its vertices (tint shows where)")
        if state.points is not None:
            hidden = item.object_id in hidden_instances(state.points)
            layout.operator(O2RECON_OT_toggle_points.bl_idname,
                            text="Show Original Points" if hidden else "Hide Original Points",
                            icon="HIDE_ON" if hidden else "HIDE_OFF")


class O2RECON_PT_image_sketch(bpy.types.Panel):
    bl_space_type = "IMAGE_EDITOR"
    bl_region_type = "UI"
    bl_category = "O2-Recon"
    bl_label = "Sketch"

    @classmethod
    def poll(cls, context):
        image = context.space_data.image
        return image is not None and image.name.startswith("O2R sketch ")

    def draw(self, context):
        layout = self.layout
        layout.label(text="Paint the hidden part (magenta)")
        layout.label(text="The eraser removes strokes")
        layout.operator(O2RECON_OT_sketch_save.bl_idname, icon="FILE_TICK")


CLASSES = (O2RECON_UL_objects, O2RECON_UL_frames, O2RECON_PT_scan, O2RECON_PT_sketch, O2RECON_PT_complete,
           O2RECON_PT_place, O2RECON_PT_image_sketch)
