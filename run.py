"""Headless O2-Recon in Blender: import a scan, complete objects, place them, save a .blend.

    blender -b -P run.py -- SCENE --objects ID [ID ...] (--sketch-dir DIR | --simulate-sketch)
                            --out OUT.blend [--preset fast|paper] [--iters N] [--render PREVIEW.png]
    python run.py SCENE ...            (the same, where the bpy module is installed)

It drives o2recon_blender the way the panel does: the core runs in a subprocess of `--python`
(default: this interpreter), blocking, since timers never fire in background mode. Exit status
0 when every object was completed and placed, 1 when some failed (the .blend is saved anyway,
with what did complete), 2 for unusable arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import bpy  # before mathutils and anything that imports it

ROOT = Path(__file__).resolve().parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="run.py", description=__doc__.splitlines()[0])
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--objects", type=int, nargs="+", required=True, help="instance ids to complete")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--sketch-dir", type=Path,
                     help="sketch PNGs <frame>.png: DIR/<object>/ per object, or DIR itself for one object")
    how.add_argument("--simulate-sketch", action="store_true", help="sketches from ground truth (generated scenes)")
    p.add_argument("--out", type=Path, required=True, help=".blend to write")
    p.add_argument("--preset", choices=["fast", "paper"], default="fast")
    p.add_argument("--iters", type=int, default=0, help="override the preset's iterations")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a core training setting, e.g. --set extract_resolution=64 (repeatable)")
    p.add_argument("--render", type=Path, help="also render a preview PNG (Cycles, CPU)")
    p.add_argument("--work", type=Path, help="work folder (default: OUT's folder / OUT-name_work)")
    p.add_argument("--python", default=sys.executable, help="interpreter with o2recon_core and torch")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--camera-every", type=int, default=10, help="one camera every k-th frame")
    p.add_argument("--hide-points", action="store_true", help="hide the scan's points of completed objects")
    return p.parse_args(argv)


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


def preview_camera(scene: bpy.types.Scene, targets: list[bpy.types.Object]) -> bpy.types.Object | None:
    """The scan camera that sees the completed objects' centres nearest the middle of its image."""
    from bpy_extras.object_utils import world_to_camera_view

    best, best_score = None, float("inf")
    for cam in (o for o in scene.objects if o.type == "CAMERA" and "o2r_frame" in o):
        score = 0.0
        for t in targets:
            co = world_to_camera_view(scene, cam, t.matrix_world.translation)
            score += (co.x - 0.5) ** 2 + (co.y - 0.5) ** 2 + (0.0 if co.z > 0 else 100.0)
        if score < best_score:
            best, best_score = cam, score
    return best


def render_preview(scene: bpy.types.Scene, targets: list[bpy.types.Object], path: Path, width: int = 320) -> None:
    """A small Cycles CPU render from the scan camera that frames the results best."""
    cam = preview_camera(scene, targets)
    if cam is not None:
        scene.camera = cam
        cam.data.show_background_images = False
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.cycles.use_denoising = False
    scene.render.resolution_percentage = max(1, min(100, round(100 * width / scene.render.resolution_x)))
    world = scene.world or bpy.data.worlds.new("O2-Recon preview")
    scene.world = world
    world.color = (0.8, 0.8, 0.8)
    if world.node_tree is not None and "Background" in world.node_tree.nodes:
        world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    sun = bpy.data.objects.new("O2-Recon preview sun", bpy.data.lights.new("O2-Recon preview sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.6, 0.2, 0.8)
    scene.collection.objects.link(sun)
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.render.render(write_still=True)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    use_checkout_addon()
    from o2recon_core.errors import O2ReconError
    from o2recon_blender.complete import QUEUE, check_ready, requests_for
    from o2recon_blender.import_scan import import_scan, set_points_hidden
    from o2recon_blender.place import placed_object
    from o2recon_blender.preferences import Settings

    out = args.out.resolve()
    s = Settings(python=args.python, work_dir=(args.work or out.parent / f"{out.stem}_work").resolve(),
                 device=args.device)
    bpy.ops.wm.read_homefile(use_empty=True)
    context = bpy.context
    try:
        import_scan(context, args.scene, frame_step=args.camera_every)
    except O2ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    state = context.scene.o2recon
    known = {o.object_id for o in state.objects}
    missing = [i for i in args.objects if i not in known]
    if missing:
        print(f"error: {args.scene}: no object(s) {missing}; objects: {sorted(known)}", file=sys.stderr)
        return 2
    state.simulate_sketch, state.preset, state.iters = args.simulate_sketch, args.preset, args.iters
    requests = requests_for(context, args.objects, s, args.sketch_dir.resolve() if args.sketch_dir else None,
                            tuple(args.overrides))
    problem = check_ready(requests, s)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    QUEUE.on_placed = lambda r, obj: print(f"placed {obj.name} at {tuple(round(v, 3) for v in obj.location)}")
    QUEUE.submit(requests, s)
    QUEUE.run_blocking()
    placed = [o for o in (placed_object(i) for i in args.objects) if o is not None]
    if args.hide_points and state.points is not None:
        for obj in placed:
            set_points_hidden(state.points, obj["o2r_object_id"], True)
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    print(f"saved {out} with {len(placed)} of {len(args.objects)} object(s)")
    if args.render and placed:
        render_preview(context.scene, placed, args.render.resolve())
        print(f"rendered {args.render}")
    for item in state.objects:
        if item.object_id in args.objects and item.status != "done":
            print(f"object {item.object_id}: {item.status}", file=sys.stderr)
    if state.last_error:
        print(f"error: {state.last_error}", file=sys.stderr)
    return 0 if len(placed) == len(args.objects) else 1


if __name__ == "__main__":
    sys.exit(main(script_args()))
