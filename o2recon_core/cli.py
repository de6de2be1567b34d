"""`o2recon` command line: parses arguments, builds configs, calls the stages. No logic of its own.

Every command takes `--progress bar|json|quiet`; with `json`, stdout carries one JSON object per
line (see `progress.py`), which is how the Blender add-on follows a run. Errors the user can act
on (`O2ReconError`) end the run with one readable line and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from o2recon_core.contract import SCENE_JSON, VIEWS_NPZ
from o2recon_core.errors import O2ReconError, StorageError
from o2recon_core.progress import Reporter

#: `config.PRESETS`' names (not imported: the CLI starts without torch; a test compares them)
PRESET_NAMES = ("fast", "extended", "paper")

Handler = Callable[[argparse.Namespace, Reporter], int]


def _print_json(obj: object) -> None:
    sys.stdout.write(json.dumps(obj, indent=2) + "\n")


def _say(reporter: Reporter, line: str) -> None:
    """A sentence for the user: a log event in JSON mode (stdout carries only JSON lines then)."""
    if reporter.mode == "json":
        reporter.log(line)
    elif reporter.mode == "bar":
        sys.stdout.write(line + "\n")


# --- foundation -------------------------------------------------------------------------------

def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="generate a ScanNet-format scene with ground truth")
    p.add_argument("out", type=Path, help="folder to write the scene into")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="smaller images and fewer frames (seconds)")
    p.add_argument("--no-noise", action="store_true", help="perfect depth (no sensor-noise model)")
    p.add_argument("--workers", type=int, default=None,
                   help="processes rendering frames (default: every core at full size, 1 with --small); "
                        "the files are the same whatever the number")
    p.set_defaults(handler=_run_synth)


def _run_synth(args: argparse.Namespace, reporter: Reporter) -> int:
    import time

    from o2recon_core.synth import describe_scene, generate_scene

    start = time.monotonic()
    out = generate_scene(args.out, seed=args.seed, small=args.small, noise=not args.no_noise, reporter=reporter,
                         workers=args.workers)
    text = describe_scene(out, seconds=time.monotonic() - start)
    _say(reporter, text)
    return 0


def _add_objects(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("objects", help="list a scan's objects (label, frames, visible pixels, occlusion)")
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--json", action="store_true",
                   help="print JSON: the scan's up and floor ('up') and the objects ('objects')")
    _add_selection_settings(p)
    _add_selection_set(p)
    p.set_defaults(handler=_run_objects)


def _add_up(p: argparse.ArgumentParser) -> None:
    p.add_argument("--up", default=None, metavar="x,y,z",
                   help="the scan's up direction (x, y, z, or three numbers; --up=-y for a leading minus) "
                        "instead of the estimate from the cameras and the floor")


def _add_selection_settings(p: argparse.ArgumentParser) -> None:
    """The frame-selection flags of every command that lists or selects objects (`objects`,
    `baseline-tsdf`, `inpaint`, `run`, `run-scene`; see `_selection_flags`), and `--up`: one
    set, so that what one command selects another can select too."""
    _add_up(p)
    p.add_argument("--min-pixels", type=int, default=None,
                   help="pixels an object must cover at 1296x968 (scaled to the frame size) for a frame to count "
                        "under the release's rule (default 40000)")
    p.add_argument("--min-frames", type=int, default=None,
                   help="frames the release's rule needs, or all frames of a shorter scan (default 20, and 20%% "
                        "of the frames of a small scan); below the rule an object falls back to the relative rule "
                        "(docs/scan.md)")


def _add_selection_set(p: argparse.ArgumentParser) -> None:
    """`--set` for the commands whose only settings are the frame selection's."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="selection.KEY=VALUE",
                   help="any frame-selection setting, e.g. --set selection.relative=false (repeatable)")


def _selection_config(args: argparse.Namespace, command: str):
    """The `selection` settings of a command with `_add_selection_settings` and `_add_selection_set`."""
    return _stage_config(args, _selection_flags(args), ("selection",), command).selection


def _given_up(args: argparse.Namespace):
    """`--up` as a unit vector, None to estimate it."""
    from o2recon_core.scan.up import parse_up

    return None if args.up is None else parse_up(args.up)


def _selection_flags(args: argparse.Namespace) -> dict[str, Any]:
    """`_add_selection_settings`' flags as `selection.*` settings (applied before any --set)."""
    flags: dict[str, Any] = {}
    if args.min_pixels is not None:
        flags["selection.min_pixels_at_full_res"] = args.min_pixels
    if args.min_frames is not None:  # as given: not the small-scan share
        flags.update({"selection.min_frames": args.min_frames, "selection.small_scan_fraction": 1.0})
    return flags


def _stage_config(args: argparse.Namespace, flags: dict[str, Any], sections: tuple[str, ...], command: str):
    """The settings tree for a command that takes only some sections: defaults, the flags, then
    --set (which must name one of `sections`); the sections are validated."""
    from o2recon_core.errors import ConfigError
    from o2recon_core.config import Config, apply_overrides

    for item in args.overrides:
        if not item.startswith(tuple(f"{s}." for s in sections)):
            keys = " or ".join(f"{s}.KEY=VALUE" for s in sections)
            raise ConfigError(f"--set {item!r}: `o2recon {command}` takes {keys} only")
    config = Config()
    apply_overrides(config, flags)
    apply_overrides(config, list(args.overrides))
    for section in sections:
        getattr(config, section).validate()
    return config


def _run_objects(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.objects import list_objects, objects_table
    from o2recon_core.scan import open_scene
    from o2recon_core.scan.calibration import skipped_summary
    from o2recon_core.scan.up import estimate_up

    selection = _selection_config(args, "objects")
    given = _given_up(args)
    scene = open_scene(args.scene)
    if scene.skipped:
        reporter.log(skipped_summary(scene.skipped))
    summaries = list_objects(scene, selection, lambda step, total: reporter.progress("objects", step, total))
    up = estimate_up(scene, given).to_json()
    if reporter.mode == "json":  # stdout carries only JSON lines then
        reporter.result(up=up, objects=[s.to_json() for s in summaries])
    elif args.json:
        _print_json({"up": up, "objects": [s.to_json() for s in summaries]})
    else:
        floor = "no floor found" if up["floor"] is None else f"floor at {up['floor']:.3f} m"
        sys.stdout.write(f"up ({up['method']}, confidence {up['confidence']:.2f}): "
                         f"{', '.join(f'{c:.3f}' for c in up['up'])}; {floor}\n")
        sys.stdout.write(objects_table(summaries) + "\n")
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a mesh or point cloud against ground truth")
    p.add_argument("pred", type=Path)
    p.add_argument("gt", type=Path)
    p.add_argument("--threshold-cm", type=float, default=5.0)
    p.add_argument("--visible", type=Path, metavar="GT_VISIBLE",
                   help="the visible ground truth (gt/visible): adds the score against it and the seen/hidden "
                        "split (made-up precision, hidden recall, hidden NC)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_run_evaluate)


def _run_evaluate(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.evaluate import evaluate_paths, split_line, summary_line

    metrics = evaluate_paths(args.pred, args.gt, threshold_cm=args.threshold_cm, visible=args.visible,
                             warn=reporter.log)
    if reporter.mode == "json":  # stdout carries only JSON lines then
        reporter.result(pred=str(args.pred), gt=str(args.gt), metrics=metrics)
    elif args.json:
        _print_json(metrics)
    else:
        sys.stdout.write(summary_line(metrics) + "\n")
        if "split" in metrics:
            sys.stdout.write(f"vs gt/visible: {summary_line(metrics['visible'])}\n{split_line(metrics['split'])}\n")
    return 0


def _add_baseline_tsdf(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("baseline-tsdf", help="visible-only TSDF fusion of one object")
    p.add_argument("scene", type=Path)
    p.add_argument("--object", type=int, required=True, help="instance id (see `o2recon objects`)")
    p.add_argument("--out", type=Path, required=True, help="mesh to write (.ply, .obj or .glb), world coordinates")
    p.add_argument("--voxel-size", type=float, default=0.01, help="metres (default 0.01)")
    _add_selection_settings(p)
    _add_selection_set(p)
    p.set_defaults(handler=_run_baseline_tsdf)


def _run_baseline_tsdf(args: argparse.Namespace, reporter: Reporter) -> int:
    import time

    from o2recon_core.fusion.tsdf import fuse_object
    from o2recon_core.mesh import export_mesh
    from o2recon_core.objects import load_object_views
    from o2recon_core.scan import open_scene

    selection, up = _selection_config(args, "baseline-tsdf"), _given_up(args)
    start = time.monotonic()
    views = load_object_views(open_scene(args.scene), args.object, selection,
                              lambda step, total: reporter.progress("frames", step, total), up=up)
    mesh = fuse_object(views, voxel_size=args.voxel_size)
    path = export_mesh(mesh, args.out)
    seconds = time.monotonic() - start
    text = f"wrote {path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces from {len(views)} frames in {seconds:.1f} s"
    _say(reporter, text)
    reporter.result(mesh=str(path), vertices=len(mesh.vertices), faces=len(mesh.faces), frames=len(views),
                    seconds=round(seconds, 2))
    return 0


# --- benchmark ---------------------------------------------------------------------------------

def _add_benchmark(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("benchmark", help="run a fixed suite of generated scenes through every method; "
                                         "results.json, results.md, results.png")
    p.add_argument("--suite", choices=["small", "ablation", "fidelity", "full", "heldout"], default="small",
                   help="small (tests), ablation: the paper's ablation ladder on small scenes; fidelity (10 "
                        "objects), full (seeds 0-9 and 4 curved rooms, 28+ objects): the default pipeline against TSDF on "
                        "full-size scenes, with issue 11's checks; heldout: issue 23's held-out seeds 20-23 "
                        "under full's rule (docs/benchmark.md)")
    p.add_argument("--out", type=Path, required=True, help="results folder; re-running resumes it")
    p.add_argument("--methods", nargs="+", default=None,
                   help="any of: tsdf v1 v2 v3 v4 full o2recon, and NAME@rough for v2-full and o2recon on "
                        "rough sketches, o2recon@exact on exact ones (default: the suite's; small and ablation: "
                        "all but o2recon, fidelity and full: tsdf o2recon o2recon@rough)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--preset", choices=PRESET_NAMES, default="fast")
    p.add_argument("--iterations", type=int, default=None,
                   help="training iterations per object (default: the suite's budget; fidelity, full: the preset's own)")
    p.add_argument("--clip", type=Path, default=None,
                   help="CLIP model folder; without it `full` is reported as not run")
    p.add_argument("--force", action="store_true", help="re-run units that already finished")
    p.add_argument("--jobs", type=int, default=1,
                   help="units run at once, each with cores/jobs threads (default 1, which the fidelity "
                        "suite's cost checks assume; 2 for small and full on a 2-core CPU)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the reports from the units finished so far")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting for every learned unit, as `o2recon run --set` takes it: an ablation "
                        "of the suite, e.g. --set loss.solid_box=0 (recorded in results.json; repeatable)")
    _add_executor_flags(p)
    p.set_defaults(handler=_run_benchmark)


def _run_benchmark(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.benchmark import run_benchmark
    from o2recon_core.benchmark.acceptance import summary_lines
    from o2recon_core.benchmark.inputs import RunSettings
    from o2recon_core.config import make_config

    make_config(args.preset, args.overrides)  # a wrong key or value is refused before any unit runs
    settings = RunSettings(preset=args.preset, iterations=args.iterations, device=args.device,
                           clip_path=args.clip, train_overrides=dict(item.split("=", 1) for item in args.overrides))
    results = run_benchmark(args.suite, args.out, args.methods, settings, reporter,
                            force=args.force, report_only=args.report_only, execution=_execution(args))
    if "comparison" in results:
        for line in summary_lines(results["comparison"]):
            _say(reporter, line)
    reporter.result(results=str(args.out / "results.json"), run=results["run"],
                    **({"passed": results["comparison"]["passed"]} if "comparison" in results else {}))
    return 1 if results["run"]["failed"] else 0


def _add_executor_flags(p: argparse.ArgumentParser) -> None:
    """Where the units of `benchmark` and `run-scene` run (next to their own --jobs)."""
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: a pool of --jobs processes here (default); ray: Ray tasks, on a local Ray "
                        "instance started for the run or, with --address, on a running cluster (docs/benchmark.md)")
    p.add_argument("--address", default=None,
                   help="a running Ray cluster: HEAD:6379 (from `ray start --head`), auto, or ray://HEAD:10001")
    p.add_argument("--unit-cpus", type=int, default=None,
                   help="CPUs (threads) each unit declares and uses (default: this machine's cores / --jobs)")


def _execution(args: argparse.Namespace):
    from o2recon_core.run.executors import Execution

    return Execution(executor=args.executor, jobs=args.jobs, address=args.address, unit_cpus=args.unit_cpus)


# --- inpaint -----------------------------------------------------------------------------------

def _add_inpaint(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inpaint", help="in-paint one object's hidden parts: sketches, depth, projected masks, "
                                       "colour; writes WORK/views.npz and WORK/inpaint/")
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--object", type=int, required=True, help="instance id (see `o2recon objects`)")
    p.add_argument("--work", type=Path, required=True, help="the object's work folder")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--sketch", type=Path, help="folder of sketch PNGs named <frame id>.png")
    _add_simulate_sketch(how)
    _add_inpaint_settings(p)
    _add_selection_settings(p)
    p.add_argument("--device", default=None, help="torch device for diffusers (default: CUDA when available)")
    p.add_argument("--depth-samples", type=int, default=8, help="repeat-and-select samples per sketched frame")
    p.add_argument("--variant", choices=["v1", "v2", "v3"], default="v3",
                   help="v1: no in-painting, v2: + projected masks, v3: + colour in-painting (default)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="inpaint.KEY=VALUE",
                   help="any in-painting or frame-selection setting, e.g. --set inpaint.depth_samples=4 or "
                        "selection.relative_fraction=0.3 (repeatable; wins over the flags)")
    p.set_defaults(handler=_run_inpaint)


def _add_simulate_sketch(group: argparse._MutuallyExclusiveGroup) -> None:
    """`--simulate-sketch [exact|tidy|rough]` of `inpaint` and `run`; plain, it keeps inpaint.sketch_level."""
    group.add_argument("--simulate-sketch", nargs="?", const=True, default=False, choices=("exact", "tidy", "rough"),
                       metavar="LEVEL", help="simulate a user's sketches from amodal ground truth (generated "
                                             "scenes): exact (the hidden part itself), tidy (default) or rough "
                                             "(docs/inpaint.md)")


def _add_inpaint_settings(p: argparse.ArgumentParser) -> None:
    """The in-painting flags of `inpaint` and `run` (see `_inpaint_flags`)."""
    p.add_argument("--views", type=int, default=2, help="frames to simulate sketches for (default 2)")
    p.add_argument("--backend", choices=["classical", "diffusers"], default="classical")
    p.add_argument("--model", type=Path, default=None, help="Stable Diffusion in-painting folder (diffusers)")
    p.add_argument("--seed", type=int, default=0, help="in-painting and sketch simulation seed (default 0)")
    p.add_argument("--sketch-consensus", action="store_true",
                   help="drop sketched pixels that the other sketched frames rule out (see docs/inpaint.md)")


def _inpaint_flags(args: argparse.Namespace) -> dict[str, Any]:
    """`_add_inpaint_settings`' flags as `inpaint.*` settings (applied before any --set)."""
    flags: dict[str, Any] = {"inpaint.sketch_views": args.views, "inpaint.backend": args.backend,
                             "inpaint.seed": args.seed}
    if args.model is not None:
        flags["inpaint.model_path"] = args.model
    if args.sketch_consensus:
        flags["inpaint.sketch_consensus"] = True
    if isinstance(args.simulate_sketch, str):
        flags["inpaint.sketch_level"] = args.simulate_sketch
    if args.up is not None:
        flags["inpaint.up"] = args.up
    return flags


def _inpaint_config(args: argparse.Namespace):
    """The `inpaint` and `selection` sections of the settings tree: defaults, the flags, then --set."""
    flags = {**_inpaint_flags(args), **_selection_flags(args), "inpaint.depth_samples": args.depth_samples,
             "inpaint.project_masks": args.variant != "v1", "inpaint.inpaint_color": args.variant == "v3"}
    if args.device is not None:
        flags["inpaint.device"] = args.device
    return _stage_config(args, flags, ("inpaint", "selection"), "inpaint")


def _run_inpaint(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.run.object import RunOptions, prepare_views
    from o2recon_core.scan import open_scene

    options = RunOptions(sketch_dir=args.sketch, simulate_sketch=bool(args.simulate_sketch))
    prepare_views(open_scene(args.scene), args.object, args.work, options, _inpaint_config(args), reporter)
    report = json.loads((args.work / "inpaint" / "report.json").read_text())
    line = f"wrote {args.work / 'inpaint'} (report.json, contact_sheet.png) and {args.work / VIEWS_NPZ}"
    mean = report["iou"]["mean_unsketched"]
    if mean:
        line += f"; mean IoU vs amodal, non-sketched frames: visible {mean['visible']:.3f} -> {mean['updated']:.3f}"
    _say(reporter, line)
    return 0


# --- reconstruction: train, extract, run -----------------------------------------------------

def _add_train_settings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=PRESET_NAMES, default="fast",
                   help="fast: minutes on a CPU (default); extended: fast's losses at the paper's 50k iterations "
                        "(GPU hours); paper: the paper's losses and schedule exactly (docs/reconstruction.md)")
    p.add_argument("--iters", type=int, default=None,
                   help="training iterations (default: the preset's); the schedule scales with it")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    p.add_argument("--clip", type=Path, default=None, help="CLIP model folder: turns the semantic loss on")
    p.add_argument("--normal-model", type=Path, default=None,
                   help="TorchScript normal estimator (default: normals from the sensor depth)")
    p.add_argument("--no-cascade", action="store_true", help="a single SDF MLP instead of the cascade (ablation)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="any setting, e.g. --set renderer.n_samples=24, or inpaint.depth_samples=4 for `run` "
                        "(repeatable; wins over the flags)")


def _train_config(args: argparse.Namespace, flags: dict[str, Any] | None = None):
    """The preset, then the flags (and `flags`, more of them as settings), then every --set."""
    from o2recon_core.config import apply_overrides, make_config, schedule_for

    overrides: dict = {"device": args.device, **(flags or {})}
    if args.iters is not None:  # the preset's schedule, stretched or shrunk to N iterations
        overrides.update(schedule_for(args.preset, args.iters))
    if args.clip is not None:
        overrides["semantic.clip_path"] = str(args.clip)
    if args.normal_model is not None:
        overrides["normal_model"] = str(args.normal_model)
    if args.no_cascade:
        overrides["field.sdf.cascade"] = False
    config = make_config(args.preset, overrides)
    apply_overrides(config, list(args.overrides))  # --set wins over the explicit flags
    config.validate()  # before any command writes a file
    return config


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the object's field from WORK/views.npz; checkpoints in WORK/train/")
    p.add_argument("work", type=Path, help="the object's work folder (after `o2recon inpaint`)")
    _add_train_settings(p)
    _add_resume_or_force(p, "continue from WORK/train/checkpoint.pt")
    p.set_defaults(handler=_run_train)


def _add_resume_or_force(p: argparse.ArgumentParser, resume_help: str) -> None:
    """`--resume` or `--force` of `train` and `run`: a trained work folder needs one of them."""
    which = p.add_mutually_exclusive_group()
    which.add_argument("--resume", action="store_true", help=resume_help)
    which.add_argument("--force", action="store_true",
                       help="start over where WORK has a checkpoint, discarding it (without --resume or --force, "
                            "a trained work folder is refused)")


def _run_train(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.train.trainer import Trainer
    from o2recon_core.views import ObjectViews
    from o2recon_core.workfolder import claim_work_folder

    config, views = _train_config(args), ObjectViews.load(args.work)  # a mistyped WORK is not created
    with claim_work_folder(args.work):  # before the trainer writes anything (its priors' report)
        result = Trainer(views, config, args.work, reporter).train(resume=args.resume, force=args.force)
    _say(reporter, f"{'stopped' if result.interrupted else 'trained'} at iteration {result.iteration} "
                   f"({result.seconds:.0f} s); checkpoint {result.checkpoint}")
    reporter.result(iteration=result.iteration, checkpoint=str(result.checkpoint), losses=result.losses,
                    interrupted=result.interrupted, seconds=round(result.seconds, 1))
    return 130 if result.interrupted else 0


def _add_extract(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("extract", help="the trained field's mesh in world coordinates (.ply, .obj or .glb)")
    p.add_argument("work", type=Path)
    p.add_argument("--out", type=Path, default=None, help="mesh to write (default WORK/mesh.ply)")
    p.add_argument("--resolution", type=int, default=None,
                   help="samples along the bounding cube's side (default: the object's fused voxels, "
                        "extract.voxel_m = 1 cm, so that the seen surface is the fusion's own)")
    p.add_argument("--keep-unseen", action="store_true", help="keep faces no training camera sees")
    p.add_argument("--field-only", action="store_true",
                   help="the field's own surface, without keeping the fused depth where it was seen (ablation)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change a trained setting for this extraction, e.g. extract.carve=false, "
                        "fusion.full_weight=3 (docs/reconstruction.md)")
    _add_mesh_product_flags(p)
    p.set_defaults(handler=_run_extract)


def _add_mesh_product_flags(p: argparse.ArgumentParser) -> None:
    """`--faces N` and `--glb` of `extract` and `run` (docs/meshes.md)."""
    p.add_argument("--faces", type=int, default=None, metavar="N",
                   help="decimate the mesh to about N faces, keeping its colours and observed/completed attribute")
    p.add_argument("--glb", action="store_true", help="also write a .glb beside the .ply, its colours baked into a "
                                                      "texture on a UV atlas")


def _run_extract(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.train.extract import extract_mesh
    from o2recon_core.train.trainer import resolve_device

    path = extract_mesh(args.work, args.out, args.resolution, True if args.keep_unseen else None,
                        resolve_device(args.device), reporter, keep_observed=False if args.field_only else None,
                        overrides=args.overrides, faces=args.faces, glb=args.glb)
    _say(reporter, f"wrote {path}")
    reporter.result(mesh=str(path))
    return 0


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="every stage for one object: views, in-painting, training, mesh, metrics")
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--object", type=int, required=True, help="instance id (see `o2recon objects`)")
    p.add_argument("--work", type=Path, required=True, help="the object's work folder")
    _add_object_run_flags(p, "folder of sketch PNGs named <frame id>.png")
    _add_mesh_product_flags(p)
    _add_resume_or_force(p, "reuse WORK's views and continue its checkpoint")
    _add_train_settings(p)
    p.set_defaults(handler=_run_run)


def _add_object_run_flags(p: argparse.ArgumentParser, sketch_help: str) -> None:
    """How the hidden parts are marked, the in-painting flags and the scoring switches of `run`
    and `run-scene`."""
    how = p.add_mutually_exclusive_group()
    how.add_argument("--sketch", type=Path, help=sketch_help)
    _add_simulate_sketch(how)
    how.add_argument("--no-inpaint", action="store_true", help="train on the original masks (ablation)")
    _add_inpaint_settings(p)
    _add_selection_settings(p)
    p.add_argument("--no-baseline", action="store_true", help="skip the TSDF baseline")
    p.add_argument("--no-metrics", action="store_true", help="skip scoring against the scene's ground truth")


def _run_run(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.errors import ConfigError
    from o2recon_core.run.object import RunOptions, run_object

    if not (args.sketch or args.simulate_sketch or args.no_inpaint or args.resume):
        raise ConfigError("say how the hidden parts are marked: --sketch DIR, --simulate-sketch or --no-inpaint")
    options = RunOptions(sketch_dir=args.sketch, simulate_sketch=bool(args.simulate_sketch),
                         inpaint=not args.no_inpaint, baseline=not args.no_baseline, metrics=not args.no_metrics,
                         resume=args.resume, force=args.force, faces=args.faces, glb=args.glb)
    # --device runs the in-painting's diffusion model too
    config = _train_config(args, {**_inpaint_flags(args), **_selection_flags(args),
                                  "inpaint.device": args.device})
    summary = run_object(args.scene, args.object, args.work, config, options, reporter)
    if summary.get("interrupted"):
        return _say_stopped(reporter, summary, "continue with --resume")
    _say(reporter, f"wrote {summary['mesh']} ({summary['timings']['total_s']:.0f} s, "
                   f"peak memory {summary['peak_rss_mib']:.0f} MiB)")
    return _say_metrics_and_result(reporter, summary)


def _say_stopped(reporter: Reporter, summary: dict, how_to_continue: str) -> int:
    """An interrupted `run_object`: where it stopped and how to go on; exit status 130."""
    _say(reporter, f"stopped at iteration {summary['iterations']}; {how_to_continue}")
    return 130


def _say_metrics_and_result(reporter: Reporter, summary: dict, footer: str | None = None) -> int:
    """One line per method and ground truth of a `run_object` summary, then its result event."""
    from o2recon_core.evaluate import summary_line

    for method, by_gt in summary.get("metrics", {}).items():
        for kind, metrics in by_gt.items():
            _say(reporter, f"  {method:8s} vs gt/{kind:8s}: {summary_line(metrics)}")
    seen = summary.get("observation")
    if seen:
        agree = seen.get("agreement_vs_visible")
        _say(reporter, f"  mesh surface: {seen['observed_share']:.1%} observed, {seen['completed_share']:.1%} completed"
                       + ("" if agree is None else f" (the vertices' flags agree with gt/visible on {agree:.1%})"))
    if footer:
        _say(reporter, footer)
    reporter.result(**summary)
    return 0


def _add_run_scene(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run-scene", help="every occluded object of a scan, one process each (local pool or Ray): "
                                         "WORK/object-<id>/, WORK/scene.json, WORK/scene.png")
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--work", type=Path, required=True, help="the scene's work folder; re-running resumes it")
    p.add_argument("--objects", type=int, nargs="+", default=None, metavar="ID",
                   help="complete exactly these (default: every usable object amodal ground truth shows "
                        "occluded, or with --sketch every object with a sketch folder)")
    p.add_argument("--min-occlusion", type=float, default=None,
                   help="the share of the silhouette hidden that makes an object occluded (default 0.2)")
    _add_object_run_flags(p, "folder with one folder of sketch PNGs per object: DIR/<id>/<frame id>.png")
    p.add_argument("--force", action="store_true", help="run finished objects again")
    p.add_argument("--jobs", type=int, default=1,
                   help="objects at once (local), each with cores/jobs threads (default 1; 2 on a 2-core CPU)")
    _add_executor_flags(p)
    _add_train_settings(p)
    p.set_defaults(handler=_run_run_scene)


def _run_run_scene(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.errors import ConfigError
    from o2recon_core.objects import MIN_OCCLUSION
    from o2recon_core.run.scene import SceneOptions, run_scene

    if not (args.sketch or args.simulate_sketch or args.no_inpaint):
        raise ConfigError("say how the hidden parts are marked: --sketch DIR, --simulate-sketch or --no-inpaint")
    options = SceneOptions(objects=args.objects, sketch_root=args.sketch, simulate_sketch=bool(args.simulate_sketch),
                           min_occlusion=MIN_OCCLUSION if args.min_occlusion is None else args.min_occlusion,
                           inpaint=not args.no_inpaint, baseline=not args.no_baseline, metrics=not args.no_metrics,
                           force=args.force)
    config = _train_config(args, {**_inpaint_flags(args), **_selection_flags(args), "inpaint.device": args.device})
    summary = run_scene(args.scene, args.work, config, options, _execution(args), reporter)
    for line in summary["objects"]:
        m = line.get("metrics", {}).get("o2recon", {}).get("complete")
        _say(reporter, f"  object {line['id']:3d} {line['label']:12s} {line['status']:11s}"
                       + (f" F@5cm {m['fscore']:.3f}, CD {m['chamfer_cm']:.2f} cm" if m else ""))
    failed = [line["id"] for line in summary["objects"] if line["status"] != "ok"]
    reporter.result(scene=str(args.work / SCENE_JSON), overview=summary["overview"] and str(args.work / summary["overview"]),
                    objects=summary["objects"], run=summary["runs"][-1])
    return 1 if failed else 0


def _add_room(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("room", help="the scan as meshes: the background with its floor and walls filled behind the "
                                    "objects, and one mesh per instance (ROOM/room.json, docs/room.md)")
    p.add_argument("scene", type=Path, help="ScanNet export folder or .sens file")
    p.add_argument("--out", type=Path, required=True, help="the room folder to write (replaced when complete)")
    p.add_argument("--completed", type=Path, action="append", default=[], metavar="WORK",
                   help="an `o2recon run` work folder: its mesh.ply replaces that object's TSDF fusion (repeatable)")
    p.add_argument("--run-scene", type=Path, default=None, metavar="WORK",
                   help="an `o2recon run-scene` work folder: every object it completed")
    p.add_argument("--faces", type=int, default=None, metavar="N", help="decimate every mesh to at most N faces")
    p.add_argument("--glb", action="store_true", help="a .glb next to every .ply")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="frames read, spread over the scan (default 100)")
    p.set_defaults(handler=_run_room)


def _run_room(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.room import RoomSettings, build_room, completed_from_scene_work, completed_from_work

    completed = [completed_from_work(w) for w in args.completed]
    if args.run_scene is not None:
        completed += completed_from_scene_work(args.run_scene)
    settings = RoomSettings(faces=args.faces, glb=args.glb,
                            **({} if args.max_frames is None else {"max_frames": args.max_frames}))
    summary = build_room(args.scene, args.out, completed, settings, reporter)
    for m in summary["meshes"]:
        share = "" if m.get("observed_share") is None else f", {m['observed_share']:.0%} observed"
        _say(reporter, f"  {m['name']:24s} {m.get('source', 'fused + planes'):14s} {m['faces']:8d} faces{share}")
    _say(reporter, f"wrote {args.out / 'room.json'} in {summary['timings']['total_s']:.0f} s")
    reporter.result(room=str(args.out / "room.json"), meshes=len(summary["meshes"]), timings=summary["timings"])
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="generate a scene, complete its most hidden object, score it (quick start)")
    p.add_argument("out", type=Path, help="folder for the scene, the work folder and comparison.png")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--small", action="store_true",
                   help="a small scene (324x242 colour, 160x120 depth) instead of one at ScanNet's resolution "
                        "(1296x968 colour, 640x480 depth): for a first look in a few minutes")
    _add_train_settings(p)
    p.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace, reporter: Reporter) -> int:
    from o2recon_core.demo import run_demo

    summary = run_demo(args.out, args.seed, args.small, _train_config(args), reporter)
    if summary.get("interrupted"):
        return _say_stopped(reporter, summary, "run the same command again to continue")
    _say(reporter, f"\nobject {summary['object_id']} ({summary['label']}, {summary['occlusion']:.0%} hidden): "
                   f"{summary['timings']['total_s'] / 60:.1f} min, peak memory {summary['peak_rss_mib']:.0f} MiB")
    return _say_metrics_and_result(reporter, summary, f"mesh: {summary['mesh']}\nin-painting: "
                                   f"{summary['contact_sheet']}\nside by side: {summary['comparison']}")
    return 0

COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_demo,
    _add_synth, _add_objects, _add_evaluate, _add_baseline_tsdf,
    _add_benchmark,
    _add_inpaint,
    _add_train, _add_extract, _add_run, _add_run_scene,
    _add_room,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="o2recon", description=__doc__.splitlines()[0])
    parser.add_argument("--progress", choices=["bar", "json", "quiet"], default="bar",
                        help="progress as a terminal bar, JSON lines on stdout, or nothing")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    reporter = Reporter(args.progress)
    try:
        return int(args.handler(args, reporter) or 0)
    except O2ReconError as exc:
        reporter.error(str(exc))
        return 2
    except OSError as exc:  # a read-only folder, a full disk, no permission: one line naming the file
        reporter.error(str(StorageError.from_os_error(exc)))
        return 2
    except KeyboardInterrupt:
        reporter.error("interrupted")
        return 130
    finally:
        reporter.close()
