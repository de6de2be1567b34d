"""Import a ScanNet scan: one camera per chosen frame, the colour frame behind it, a point cloud.

Cameras reproduce the scan's colour-camera projection (tested against `camera.project`); the
point cloud carries a colour attribute and the instance id of every point, and a Geometry Nodes
modifier turns it into renderable points, leaving out those flagged `o2r_hidden` (see
`set_points_hidden`) so a completed object can be moved away from its original points.

The object list needs a pass over every frame (thousands on a ScanNet scan), so it comes from
`python -m o2recon_core objects` in a subprocess (`ObjectListing`): the import builds cameras
and cloud, starts it and returns; a timer fills the list when it ends (headless: it blocks).
The core's result also names each object's training frames, which the panel offers for
sketching, so panel and core never disagree about them, and the scan's up (`scan/up.py`): the
scan is shown upright. Cameras, points and placed results are children of one empty, the scan's
frame, whose transform alone turns the scan's up into Blender's +Z (floor at z = 0); every child
keeps the scan's own coordinates, so everything stays consistent with the core.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from o2recon_core.errors import O2ReconError
from o2recon_core.scan import Scene, open_scene
from o2recon_core.scan.export import ExportSource

from . import convert
from .materials import add_color_attribute, color_attribute_material
from .preferences import settings
from .properties import O2ReconSceneState, tag_redraw
from ..io.jobs import CoreJob, JobEvent
from ..io.survey import context_cloud, object_frames, spread

HIDDEN_ATTR = "o2r_hidden"
UP_PROP = "o2r_up"
#: A scan whose up is this close to +Z keeps its own coordinates (the estimate's own precision).
UPRIGHT_TOLERANCE_DEG = 2.0
INSTANCE_ATTR = "instance"
POINT_RADIUS = 0.008
POLL_S = 0.25

_scenes: dict[str, Scene] = {}


def cached_scene(path: str | Path) -> Scene:
    """Scans are opened once per session (opening lists files and reads calibration)."""
    key = str(Path(path).resolve())
    if key not in _scenes:
        _scenes[key] = open_scene(key)
    return _scenes[key]


def scan_root(path: str | Path) -> Path:
    """The export folder (or .sens file) for a path the file browser gave: a file inside counts."""
    p = Path(path)
    if p.suffix.lower() == ".sens" or p.is_dir():
        return p
    for parent in p.parents:
        if (parent / "intrinsic").is_dir():
            return parent
    return p.parent


def _frame_image(scene: Scene, frame_id: int, pack: bool) -> bpy.types.Image:
    """The frame's colour image: the export folder's file, linked (packed only when asked, since
    packing copies every frame into the .blend), or decoded and packed for a .sens, which has no
    image files to link."""
    if isinstance(scene.source, ExportSource):
        image = bpy.data.images.load(str(scene.source.files["color"][frame_id]), check_existing=True)
        if pack and image.packed_file is None:
            image.pack()
        return image
    return image_from_rgb(f"{scene.name} colour {frame_id}", scene.color(frame_id))


def image_from_rgb(name: str, rgb: np.ndarray) -> bpy.types.Image:
    """A packed Blender image from a top-to-bottom uint8 or [0, 1] float RGB array."""
    h, w = rgb.shape[:2]
    image = bpy.data.images.get(name)
    if image is None or tuple(image.size) != (w, h):
        if image is not None:
            bpy.data.images.remove(image)
        image = bpy.data.images.new(name, w, h, alpha=True)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb / 255.0 if rgb.dtype == np.uint8 else rgb
    image.pixels.foreach_set(rgba[::-1].ravel())
    image.update()
    image.pack()
    return image


def _collection(name: str, parent: bpy.types.Collection) -> bpy.types.Collection:
    coll = bpy.data.collections.new(name)
    parent.children.link(coll)
    return coll


def upright_matrix(up: list[float], floor: float | None) -> np.ndarray:
    """4x4 scan -> Blender world: the shortest rotation taking `up` to +Z, the floor (its height
    along `up`) moved to z = 0; identity for a scan already z-up within UPRIGHT_TOLERANCE_DEG."""
    u = np.asarray(up, dtype=np.float64)
    u /= np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    M = np.eye(4)
    if np.degrees(np.arccos(np.clip(u @ z, -1.0, 1.0))) <= UPRIGHT_TOLERANCE_DEG:
        return M
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(u @ z)
    if s < 1e-9:  # upside down: half a turn about x
        M[:3, :3] = np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        M[:3, :3] = np.eye(3) + s * K + (1.0 - c) * K @ K
    M[2, 3] = -(floor or 0.0)
    return M


def scan_frame(state: O2ReconSceneState) -> bpy.types.Object | None:
    """The empty every object of the imported scan hangs from (None before an import)."""
    return state.points.parent if state.points is not None else None


def set_upright(frame: bpy.types.Object, up: dict | None) -> None:
    """Turn the scan's frame so its up is Blender's +Z (the core's `objects` result `up`)."""
    if up is None:
        return
    frame.matrix_world = convert.matrix_from_numpy(upright_matrix(up["up"], up.get("floor")))
    frame[UP_PROP] = [float(c) for c in up["up"]]


def add_cameras(scene: Scene, frame_ids: list[int], coll: bpy.types.Collection,
                render: bpy.types.RenderSettings, pack_images: bool,
                parent: bpy.types.Object | None = None) -> list[bpy.types.Object]:
    cams = []
    for fid in frame_ids:
        data = bpy.data.cameras.new(f"{scene.name} frame {fid}")
        convert.apply_intrinsics(data, render, scene.color_intrinsics)
        data.clip_start, data.clip_end = 0.05, 50.0
        data.show_background_images = True
        bg = data.background_images.new()
        bg.image = _frame_image(scene, fid, pack_images)
        obj = bpy.data.objects.new(f"Frame {fid}", data)
        obj["o2r_frame"] = int(fid)
        obj.parent = parent  # still at identity: the pose below is in the scan's coordinates
        convert.apply_pose(obj, scene.poses[fid])
        coll.objects.link(obj)
        cams.append(obj)
    return cams


def _points_node_group() -> bpy.types.NodeTree:
    """Mesh vertices -> points, minus those flagged hidden, with the colour material."""
    name = "O2-Recon points"
    group = bpy.data.node_groups.get(name)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(name, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Radius", in_out="INPUT", socket_type="NodeSocketFloat").default_value = POINT_RADIUS
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    inp, out = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    hidden = nodes.new("GeometryNodeInputNamedAttribute")
    hidden.data_type = "BOOLEAN"
    hidden.inputs["Name"].default_value = HIDDEN_ATTR
    delete = nodes.new("GeometryNodeDeleteGeometry")
    delete.domain = "POINT"
    to_points = nodes.new("GeometryNodeMeshToPoints")
    material = nodes.new("GeometryNodeSetMaterial")
    material.inputs["Material"].default_value = color_attribute_material("O2-Recon point colours", emission=True)
    links.new(inp.outputs[0], delete.inputs["Geometry"])
    links.new(hidden.outputs["Attribute"], delete.inputs["Selection"])
    links.new(delete.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(inp.outputs["Radius"], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], material.inputs["Geometry"])
    links.new(material.outputs["Geometry"], out.inputs[0])
    return group


def add_points(name: str, points: np.ndarray, colors: np.ndarray, ids: np.ndarray,
               coll: bpy.types.Collection, radius: float = POINT_RADIUS) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(points))
    mesh.vertices.foreach_set("co", points.astype(np.float32).ravel())
    add_color_attribute(mesh, colors)
    mesh.attributes.new(INSTANCE_ATTR, "INT", "POINT").data.foreach_set("value", ids.astype(np.int32))
    mesh.attributes.new(HIDDEN_ATTR, "BOOLEAN", "POINT")
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    modifier = obj.modifiers.new("O2-Recon points", "NODES")
    modifier.node_group = _points_node_group()
    modifier[modifier.node_group.interface.items_tree["Radius"].identifier] = float(radius)
    coll.objects.link(obj)
    return obj


def hidden_instances(points: bpy.types.Object) -> set[int]:
    mesh = points.data
    ids = np.zeros(len(mesh.vertices), np.int32)
    hidden = np.zeros(len(mesh.vertices), bool)
    mesh.attributes[INSTANCE_ATTR].data.foreach_get("value", ids)
    mesh.attributes[HIDDEN_ATTR].data.foreach_get("value", hidden)
    return set(np.unique(ids[hidden]).tolist())


def set_points_hidden(points: bpy.types.Object, object_id: int, hidden: bool) -> int:
    """Hide or show one instance's points; returns how many points it has."""
    mesh = points.data
    ids = np.zeros(len(mesh.vertices), np.int32)
    flags = np.zeros(len(mesh.vertices), bool)
    mesh.attributes[INSTANCE_ATTR].data.foreach_get("value", ids)
    mesh.attributes[HIDDEN_ATTR].data.foreach_get("value", flags)
    mine = ids == int(object_id)
    flags[mine] = hidden
    mesh.attributes[HIDDEN_ATTR].data.foreach_set("value", flags)
    mesh.update()
    points.update_tag()
    return int(mine.sum())


def point_radius(scene: Scene, frame_id: int, stride: int) -> float:
    """About half the gap between neighbouring cloud points at the frame's median depth, so
    the points touch and read as surfaces."""
    depth = scene.depth(frame_id)
    valid = depth[depth > 0]
    return 0.45 * stride * float(np.median(valid)) / scene.depth_intrinsics.fx if valid.size else POINT_RADIUS


def objects_argv(python: str, root: str | Path) -> list[str]:
    """The core's listing: every object, with the frames it trains on, and progress as JSON lines."""
    return [python, "-m", "o2recon_core", "--progress", "json", "objects", str(root)]


class ObjectListing:
    """The core's `objects` run for one bpy scene; its result fills that scene's object list.

    The scene is looked up by name on every event (its data may be replaced meanwhile); a new
    import into the same scene cancels the listing still running there.
    """

    running: dict[str, "ObjectListing"] = {}

    def __init__(self, scene_name: str, root: Path, python: str) -> None:
        self.scene_name, self.root = scene_name, root
        self.job = CoreJob(objects_argv(python, root))
        self.timer = partial(_poll, self)  # kept: unregistering a timer needs the same object
        self.failure: str | None = None  # why no list came, once the job has ended

    @classmethod
    def start(cls, context: bpy.types.Context, root: Path, block: bool | None = None) -> "ObjectListing":
        """Start listing. It blocks, raising O2ReconError on failure, when `block` (by default
        in background mode, where timers never fire); else a timer follows it."""
        name = context.scene.name
        if name in cls.running:
            cls.running.pop(name).job.cancel()  # its exit then touches no state (see `handle`)
        listing = cls.running[name] = cls(name, root, settings(context).python)
        state = context.scene.o2recon
        state.objects.clear()
        state.frames.clear()
        state.frames_object_id = -1
        state.listing, state.listing_percent = True, 0.0
        listing.job.start()
        if bpy.app.background if block is None else block:
            listing.job.wait(on_event=listing.handle)
            if listing.failure is not None:
                raise O2ReconError(listing.failure)
        else:
            bpy.app.timers.register(listing.timer, first_interval=POLL_S)
        return listing

    @classmethod
    def stop_all(cls) -> None:
        """Unregistering: cancel every listing and its timer (the scene state is going away)."""
        for listing in cls.running.values():
            listing.job.cancel()
            if bpy.app.timers.is_registered(listing.timer):
                bpy.app.timers.unregister(listing.timer)
        cls.running.clear()

    def handle(self, event: JobEvent) -> None:
        scene = bpy.data.scenes.get(self.scene_name)
        state = scene.o2recon if scene is not None else None
        if event.kind == "exit":
            current = self.running.get(self.scene_name) is self
            if current:
                del self.running[self.scene_name]
            if current and state is not None:
                self._finish(state)
        elif state is None:
            self.job.cancel()
        elif event.kind == "progress" and event.data.get("total"):
            state.listing_percent = 100.0 * float(event.data["step"]) / float(event.data["total"])

    def _finish(self, state: O2ReconSceneState) -> None:
        state.listing = False
        if self.job.error is not None or self.job.result is None:
            self.failure = state.last_error = f"{self.root}: listing objects failed: {self.job.error or 'no result'}"
            return
        fill_objects(state, self.job.result["objects"])
        frame = scan_frame(state)
        if frame is not None:
            set_upright(frame, self.job.result.get("up"))


def _poll(listing: ObjectListing) -> float | None:
    for event in listing.job.events():
        listing.handle(event)
    tag_redraw()
    return None if listing.job.returncode is not None else POLL_S


def fill_objects(state: O2ReconSceneState, objects: list[dict]) -> None:
    """The panel's object list from the core's `objects` result (see `ObjectSummary.to_json`)."""
    state.objects.clear()
    for summary in objects:
        item = state.objects.add()
        item.object_id, item.label, item.frames = summary["id"], summary["label"], summary["frames"]
        item.visible_px, item.usable = summary["visible_px"], bool(summary.get("views"))  # any rule
        item.occlusion = -1.0 if summary["occlusion"] is None else summary["occlusion"]
        item.views = " ".join(str(f) for f in summary.get("views", []))
        item.suggested = " ".join(str(f) for f in summary.get("suggested_sketch_frames", []))
    usable = [i for i, o in enumerate(state.objects) if o.usable]
    state.active_object = usable[0] if usable else 0


def import_scan(context: bpy.types.Context, path: str | Path, frame_step: int = 10, cloud_frames: int = 6,
                cloud_stride: int = 4, pack_images: bool = False, block: bool | None = None) -> bpy.types.Collection:
    """Open the scan, build its collection and start listing its objects (`ObjectListing`; with
    `block`, by default in background mode, the list is filled on return). Raises O2ReconError.
    `pack_images` stores the camera backgrounds in the .blend (else they link the scan's files)."""
    root = scan_root(path)
    scene = cached_scene(root)
    if not scene.frame_ids:
        raise O2ReconError(f"{root}: no usable frames ({len(scene.skipped)} skipped)")
    coll = _collection(f"O2-Recon scan {scene.name}", context.scene.collection)
    frame = bpy.data.objects.new(f"{scene.name} scan frame", None)  # turned upright when the listing ends
    frame.empty_display_type = "ARROWS"
    coll.objects.link(frame)
    cams = add_cameras(scene, scene.frame_ids[::max(1, frame_step)], _collection(f"{scene.name} cameras", coll),
                       context.scene.render, pack_images, frame)
    context.scene.camera = cams[0]
    cloud_ids = spread(scene.frame_ids, cloud_frames)
    pts, cols, ids = context_cloud(scene, cloud_ids, cloud_stride)
    state = context.scene.o2recon
    state.points = add_points(f"{scene.name} points", pts, cols, ids, coll, point_radius(scene, cloud_ids[0], cloud_stride))
    state.points.parent = frame
    state.scan_path, state.scan_name = str(root), scene.name
    ObjectListing.start(context, root, block)
    return coll


def refresh_frames(context: bpy.types.Context, sketch_dir: Path | None) -> None:
    """Fill the frame list for the active object (the core's suggestions, then the other views
    most hidden first) and mark sketched frames."""
    state = context.scene.o2recon
    item = state.active_item()
    state.frames.clear()
    state.frames_object_id = -1
    if item is None or not item.usable:
        return
    suggested = item.suggested_ids()
    infos = object_frames(cached_scene(state.scan_path), item.object_id, item.sketch_frame_ids())
    infos.sort(key=lambda info: suggested.index(info.frame_id) if info.frame_id in suggested else len(suggested))
    for info in infos:
        f = state.frames.add()
        f.frame_id, f.visible_px, f.hidden, f.exact = info.frame_id, info.visible_px, info.hidden, info.exact
        f.suggested = info.frame_id in suggested
        f.sketched = sketch_dir is not None and (sketch_dir / f"{info.frame_id}.png").is_file()
    state.frames_object_id = item.object_id
    state.active_frame = 0


class IMPORT_SCENE_OT_o2recon_scan(bpy.types.Operator, ImportHelper):
    """Import a ScanNet scene folder or .sens file with cameras and a point cloud"""

    bl_idname = "import_scene.o2recon_scan"
    bl_label = "Import ScanNet Scan"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.sens;*.txt;*.jpg;*.png", options={"HIDDEN"})
    frame_step: bpy.props.IntProperty(name="Camera Every", default=10, min=1,
                                      description="One camera every k-th valid frame")
    cloud_frames: bpy.props.IntProperty(name="Cloud Frames", default=6, min=1,
                                        description="Frames back-projected into the context point cloud")
    cloud_stride: bpy.props.IntProperty(name="Cloud Stride", default=4, min=1,
                                        description="Keep every n-th depth pixel in each direction")
    pack_images: bpy.props.BoolProperty(name="Pack Images", default=False,
                                        description="Store the camera background frames inside the .blend "
                                                    "(a bigger file that no longer needs the scan folder)")

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            coll = import_scan(context, self.filepath, self.frame_step, self.cloud_frames, self.cloud_stride,
                               self.pack_images)
        except O2ReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        state = context.scene.o2recon
        self.report({"INFO"}, f"Imported {coll.name}: listing objects" if state.listing else
                    f"Imported {coll.name}: {len(state.objects)} objects")
        return {"FINISHED"}


class O2RECON_OT_list_frames(bpy.types.Operator):
    """List the frames to sketch the chosen object on: the core's suggestions first, then its training views"""

    bl_idname = "o2recon.list_frames"
    bl_label = "List Frames"

    def execute(self, context: bpy.types.Context) -> set[str]:
        state = context.scene.o2recon
        item = state.active_item()
        if item is None or not item.usable:
            self.report({"ERROR"}, "Choose an object seen in enough frames")
            return {"CANCELLED"}
        try:
            refresh_frames(context, settings(context).sketch_dir(state.scan_name, item.object_id))
        except O2ReconError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


def menu_import(self: bpy.types.Menu, context: bpy.types.Context) -> None:
    self.layout.operator(IMPORT_SCENE_OT_o2recon_scan.bl_idname, text="ScanNet Scan (O2-Recon)")


CLASSES = (IMPORT_SCENE_OT_o2recon_scan, O2RECON_OT_list_frames)


def register() -> None:
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    ObjectListing.stop_all()
