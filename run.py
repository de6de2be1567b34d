"""Headless O2-Recon in Blender: import a scan, complete objects, place them, save a .blend.

    blender -b -P run.py -- SCENE --objects (ID [ID ...] | all) (--sketch-dir DIR | --simulate-sketch)
                            --out OUT.blend [--preset fast|extended|paper] [--iters N] [--render PREVIEW.png]
                            [--pack-images] [--fresh] [--room [--faces N] [--glb]]
    python run.py SCENE ...            (the same, where the bpy module is installed)

It drives o2recon_blender the way the panel does: the core runs in a subprocess of `--python`
(default: this interpreter), blocking, since timers never fire in background mode. `--objects all`
is the panel's Complete All: one `o2recon run-scene` for every occluded object (with
--simulate-sketch, those ground truth shows hidden; with --sketch-dir, those with DIR/<id>/). Ctrl-C
stops the core the way Cancel does; the next run resumes from its checkpoint. `--room` then builds
the room with `o2recon room` (the background and one mesh per instance, the completed ones from
these runs) and imports it as meshes in place of the points: the rearrangeable room. Exit status
0 when every object was completed and placed (and the room built), 1 when some failed (the .blend
is saved anyway, with what did complete), 2 for unusable arguments.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import bpy  # before mathutils and anything that imports it

ROOT = Path(__file__).resolve().parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="run.py", description=__doc__.splitlines()[0])
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--objects", nargs="+", required=True, metavar="ID",
                   help="instance ids to complete, or `all`: every occluded object, in one run-scene")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--sketch-dir", type=Path,
                     help="sketch PNGs <frame>.png: DIR/<object>/ per object, or DIR itself for one object")
    how.add_argument("--simulate-sketch", action="store_true", help="sketches from ground truth (generated scenes)")
    p.add_argument("--out", type=Path, required=True, help=".blend to write")
    p.add_argument("--preset", choices=["fast", "extended", "paper"], default="fast")
    p.add_argument("--iters", type=int, default=0, help="override the preset's iterations")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a core training setting, e.g. --set extract.resolution=64 (repeatable)")
    p.add_argument("--render", type=Path,
                   help="also render preview PNGs (Cycles, CPU): PATH from a scan camera, and PATH-lifted.png "
                        "with the completed objects lifted out of what hides them")
    p.add_argument("--work", type=Path, help="work folder (default: OUT's folder / OUT-name_work)")
    p.add_argument("--python", default=sys.executable, help="interpreter with o2recon_core and torch")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--camera-every", type=int, default=10, help="one camera every k-th frame")
    p.add_argument("--hide-points", action="store_true", help="hide the scan's points of completed objects")
    p.add_argument("--fresh", action="store_true",
                   help="start stopped runs over instead of resuming them from their checkpoints "
                        "(with --objects all: finished objects too)")
    p.add_argument("--pack-images", action="store_true",
                   help="store the camera background frames in the .blend (default: link the scan's files)")
    p.add_argument("--room", action="store_true",
                   help="then build the room (`o2recon room`: background + one mesh per instance, in WORK/<scan>/room) "
                        "and import it as meshes, the completed objects in place of their TSDF meshes")
    p.add_argument("--faces", type=int, default=0, help="with --room: decimate each mesh to about N faces")
    p.add_argument("--glb", action="store_true", help="with --room: also write textured GLBs next to the PLYs")
    args = p.parse_args(argv)
    if (args.faces or args.glb) and not args.room:
        p.error("--faces and --glb shape the room's meshes: add --room")
    if args.objects != ["all"]:
        try:
            args.objects = [int(v) for v in args.objects]
        except ValueError:
            p.error(f"--objects: instance ids or `all`, not {' '.join(args.objects)}")
    return args


def script_args() -> list[str]:
    """Arguments after `--` under Blender; all of them under plain Python."""
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def use_checkout_addon() -> None:
    """Register this checkout's add-on (an installed copy of the extension is disabled first)."""
    import addon_utils

    for mod in addon_utils.modules():
        if mod.__name__.startswith("bl_ext.") and mod.__name__.endswith(".o2recon"):
            addon_utils.disable(mod.__name__)
    import o2recon_blender

    o2recon_blender.register()


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    # Blender's own SIGINT handler only raises a break flag (a second Ctrl-C kills Blender and
    # orphans the core); Python's raises KeyboardInterrupt, which stops the core like Cancel.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    use_checkout_addon()
    from o2recon_core.errors import O2ReconError
    from o2recon_blender.blender.import_scan import import_scan, set_points_hidden
    from o2recon_blender.blender.place import placed_object
    from o2recon_blender.blender.preferences import Settings
    from o2recon_blender.blender.preview import render_previews

    out = args.out.resolve()
    s = Settings(python=args.python, work_dir=(args.work or out.parent / f"{out.stem}_work").resolve(),
                 device=args.device)
    bpy.ops.wm.read_homefile(use_empty=True)
    context = bpy.context
    try:
        import_scan(context, args.scene, frame_step=args.camera_every, pack_images=args.pack_images)
    except O2ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    state = context.scene.o2recon
    state.simulate_sketch, state.preset, state.iters = args.simulate_sketch, args.preset, args.iters
    complete = complete_all if args.objects == ["all"] else complete_listed
    ids = complete(args, context, s)
    if isinstance(ids, str):
        print(f"error: {ids}", file=sys.stderr)
        return 2
    room_error = build_and_import_room(args, context, s, ids) if args.room else None
    placed = [o for o in (placed_object(i) for i in ids) if o is not None]
    if args.hide_points and state.points is not None:
        for obj in placed:
            set_points_hidden(state.points, obj["o2r_object_id"], True)
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    print(f"saved {out} with {len(placed)} of {len(ids)} object(s)")
    if args.render and placed:
        for path in render_previews(context.scene, placed, args.render.resolve()):
            print(f"rendered {path}")
    for item in state.objects:
        if item.object_id in ids and item.status != "done":
            print(f"object {item.object_id}: {item.status}", file=sys.stderr)
    if state.last_error:
        print(f"error: {state.last_error}", file=sys.stderr)
    if room_error:
        print(f"error: {room_error}", file=sys.stderr)
    return 0 if ids and len(placed) == len(ids) and not room_error else 1


def build_and_import_room(args: argparse.Namespace, context: bpy.types.Context, s, ids: list[int]) -> str | None:
    """`o2recon room` over what was completed (run-scene's work folder, or each listed object's
    result), waited for, then imported as the collection "Room"; None, or why there is no room."""
    from o2recon_blender.blender.complete_all import STAGING
    from o2recon_blender.blender.room import import_room
    from o2recon_blender.io.jobs import CoreJob
    from o2recon_blender.io.room import room_argv

    state = context.scene.o2recon
    results = [s.object_dir(state.scan_name, i) / "result" for i in ids if args.objects != ["all"]]
    room = s.room_dir(state.scan_name)
    run_scene = s.work_dir / state.scan_name / STAGING if args.objects == ["all"] else None
    argv = room_argv(s.python, state.scan_path, room, run_scene,
                     [r for r in results if (r / "mesh.ply").is_file()], args.faces, args.glb)
    job = CoreJob(argv).start()
    try:
        job.wait(on_event=lambda e: print(f"room: {e.data['message']}") if e.kind == "log" else None)
    except KeyboardInterrupt:
        job.cancel()
        raise
    if job.returncode != 0 or job.error:
        return f"o2recon room: {job.error or f'exit status {job.returncode}'}"
    try:
        coll = import_room(context, room)
    except ValueError as exc:  # RoomError, PlyError: one line naming the file
        return str(exc)
    print(f"imported the room {room}: {len(coll.objects)} object(s) in {coll.name}")
    return None


def _say_placed(obj: bpy.types.Object) -> None:
    print(f"placed {obj.name} at {tuple(round(v, 3) for v in obj.location)}")


def complete_listed(args: argparse.Namespace, context: bpy.types.Context, s) -> list[int] | str:
    """The listed objects, one `o2recon run` each (the panel's Complete); the ids, or why not."""
    from o2recon_blender.blender.complete import QUEUE, check_ready, requests_for

    known = {o.object_id for o in context.scene.o2recon.objects}
    missing = [i for i in args.objects if i not in known]
    if missing:
        return f"{args.scene}: no object(s) {missing}; objects: {sorted(known)}"
    requests = requests_for(context, args.objects, s, args.sketch_dir.resolve() if args.sketch_dir else None,
                            tuple(args.overrides), resume=not args.fresh)
    problem = check_ready(requests, s)
    if problem:
        return problem
    for r in requests:
        if r.resume_from is not None:
            print(f"object {r.object_id}: resuming the stopped run in {r.resume_from}")
    QUEUE.on_placed = lambda r, obj: _say_placed(obj)
    QUEUE.submit(requests, s)
    QUEUE.run_blocking()
    return args.objects


def complete_all(args: argparse.Namespace, context: bpy.types.Context, s) -> list[int] | str:
    """Every occluded object in one `o2recon run-scene` (the panel's Complete All); the ids it
    chose, or why it cannot run."""
    from o2recon_blender.blender.complete_all import SCENE_RUN, scene_request

    request, problem = scene_request(context, s, args.sketch_dir.resolve() if args.sketch_dir else None,
                                     tuple(args.overrides), force=args.fresh)
    if problem:
        return problem
    SCENE_RUN.on_placed = lambda oid, obj: _say_placed(obj)
    SCENE_RUN.start(request, s)
    SCENE_RUN.run_blocking()
    return SCENE_RUN.chosen


if __name__ == "__main__":
    sys.exit(main(script_args()))
