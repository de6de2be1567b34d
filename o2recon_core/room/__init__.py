"""The room as meshes (issue 24): a background with its floor and walls filled behind the
objects, and one mesh per instance, for rearranging a scanned room (`o2recon room`)."""

from o2recon_core.room.build import RoomSettings, build_room, completed_from_scene_work, completed_from_work

__all__ = ["RoomSettings", "build_room", "completed_from_scene_work", "completed_from_work"]
