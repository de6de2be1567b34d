"""One object from the scan to its completed mesh: the one pipeline of stage functions.

    views (`load_views`; `sketched_views` adds the sketched frames and their sketches)
      -> in-painting (`inpaint_views`)
      -> field (`train_field`)
      -> mesh (`extract`)

then, where the scene has ground truth, metrics against gt/complete and gt/visible for the mesh
and for the visible-only TSDF baseline. This module is the only one that calls the stages in
sequence (tests/test_import_graph.py checks it): `run_object` behind `o2recon run`,
`run-scene`'s processes and the demo; `prepare_views` (views -> in-painting) behind `o2recon
inpaint`; `complete_views` (in-painting -> field -> mesh) behind the benchmark's ablation
ladder, on the views `load_views` prepared once per object for all its methods. Each stage reads its own sections of the settings tree
(`o2recon_core/config.py`).
"""

from __future__ import annotations

import gc
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from o2recon_core.config import Config
from o2recon_core.contract import MESH_GLB, MESH_PLY, METRICS_JSON, TSDF_PLY
from o2recon_core.fileio import write_json
from o2recon_core.inpaint.config import InpaintConfig
from o2recon_core.objects import RELATIVE, ObjectSelection
from o2recon_core.progress import QUIET, Reporter, timed
from o2recon_core.views import ObjectViews


@dataclass
class RunOptions:
    """What `o2recon run` lets a user choose besides the settings (`Config`, whose `inpaint`
    section configures the in-painting stage)."""

    sketch_dir: Path | None = None
    # simulate `inpaint.sketch_level` sketches for `inpaint.sketch_views` frames (needs amodal gt)
    simulate_sketch: bool = False
    inpaint: bool = True  # False: train on the original masks (the ablation without in-painting)
    baseline: bool = True  # TSDF baseline for comparison when ground truth exists
    metrics: bool = True  # score against the scene's ground truth, where it has one
    resume: bool = False  # reuse the work folder's views and continue its checkpoint
    force: bool = False  # start over where the work folder has a checkpoint (else refused without `resume`)
    faces: int | None = None  # decimate the mesh to about this many faces (`mesh_products.decimate`)
    glb: bool = False  # a textured GLB beside the mesh


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --- the stages ---------------------------------------------------------------------------------

def load_views(scene: Any, object_id: int, selection: ObjectSelection | None = None, reporter: Reporter = QUIET,
               up: np.ndarray | None = None, extra_frames: Iterable[int] = ()) -> ObjectViews:
    """Stage 1: the object's views as the scan shows them (`selection`'s frames plus `extra_frames`)."""
    from o2recon_core.objects import load_object_views

    def on_progress(step: int, total: int) -> None:
        reporter.progress("views", step, total)

    return load_object_views(scene, object_id, selection, on_progress, extra_frames=extra_frames, up=up)


def inpaint_views(views: ObjectViews, sketches: dict[int, np.ndarray], work: Path, config: InpaintConfig | None,
                  reporter: Reporter = QUIET, amodal: np.ndarray | None = None) -> ObjectViews:
    """Stage 2: the views with their hidden parts in-painted from `sketches`, saved in `work`
    (`config` None: saved as seen, the ablation without in-painting)."""
    from o2recon_core.inpaint import run_inpaint_stage

    if config is None:
        views.save(work)
        return views
    return run_inpaint_stage(views, sketches, work, config, reporter, amodal)


def train_field(views: ObjectViews, config: Config, work: Path, reporter: Reporter = QUIET, resume: bool = False,
                force: bool = False) -> dict[str, Any]:
    """Stage 3: the trained field's checkpoint in `work/train/`; returns what the trainer reports."""
    from o2recon_core.train.trainer import Trainer

    trainer = Trainer(views, config, work, reporter)
    result = trainer.train(resume=resume, force=force)
    return {"iterations": result.iteration, "interrupted": result.interrupted, "checkpoint": str(result.checkpoint),
            "losses": result.losses, "priors": trainer.priors.report}


def extract(work: Path, views: ObjectViews, config: Config, reporter: Reporter = QUIET, faces: int | None = None,
            glb: bool = False) -> Path:
    """Stage 4: the trained field's mesh, `work/mesh.ply`, with the settings it was trained with
    (decimated to about `faces` faces, and a textured `work/mesh.glb` beside it with `glb`)."""
    from o2recon_core.train.extract import extract_mesh

    return extract_mesh(work, work / MESH_PLY, device=config.device, reporter=reporter, views=views, faces=faces,
                        glb=glb)


# --- the stages in sequence -----------------------------------------------------------------------

def prepare_views(scene: Any, object_id: int, work: Path, options: RunOptions, config: Config,
                  reporter: Reporter = QUIET) -> ObjectViews:
    """Stages 1-2: object views after the in-painting stage (or as seen, with `inpaint=False`),
    saved in `work`; the sketched frames are among the views (`sketched_views`)."""
    from o2recon_core.inpaint.sketch import sketched_views

    if options.resume and ObjectViews.saved_in(work):
        reporter.log(f"resuming: reusing the object views in {work}")
        return ObjectViews.load(work)
    inpaint, selection = config.inpaint, config.selection
    if not options.inpaint:
        views = load_views(scene, object_id, selection, reporter, given_up(inpaint))
        _log_selection(views, reporter)
        reporter.log("in-painting off: training on the original (visible) masks")
        views.info = {**views.info, "stage": "objects", "inpaint": {"variant": "none"}}
        return inpaint_views(views, {}, work, None)
    inpaint.validate()
    simulate = inpaint.sketch_views if options.simulate_sketch else None

    def on_progress(step: int, total: int) -> None:
        reporter.progress("views", step, total)

    views, sketches, amodal = sketched_views(scene, object_id, selection, options.sketch_dir, simulate, inpaint.seed,
                                             on_progress, inpaint.sketch_level, given_up(inpaint), reporter)
    _log_selection(views, reporter)
    return inpaint_views(views, sketches, work, inpaint, reporter, amodal)


def train_and_extract(views: ObjectViews, work: Path, config: Config, reporter: Reporter, timings: dict[str, float],
                      resume: bool = False, force: bool = False, faces: int | None = None,
                      glb: bool = False) -> dict[str, Any]:
    """Stages 3-4 on views in-painted already: the summary of `train_field` and the mesh (none
    when training was interrupted); each stage's seconds go to `timings`."""
    with timed(timings, "train_s"):
        summary = train_field(views, config, work, reporter, resume, force)
    if summary["interrupted"]:
        return summary
    # extraction reloads the field from the checkpoint; the trainer's buffers (prior normals,
    # observed-SDF volume, optimiser state: ~0.4 GB on a full-size sofa) would only raise its peak
    gc.collect()  # the semantic step refers back to the trainer
    with timed(timings, "extract_s"):
        summary["mesh"] = str(extract(work, views, config, reporter, faces, glb))
    return summary


def complete_views(views: ObjectViews, sketches: dict[int, np.ndarray], work: Path, config: Config,
                   reporter: Reporter, timings: dict[str, float], inpaint: bool = True,
                   amodal: np.ndarray | None = None, force: bool = False) -> dict[str, Any]:
    """Stages 2-4 on views loaded already (the benchmark's shared ones): in-painting with
    `config.inpaint` (none without `inpaint`), training, the mesh; as `train_and_extract`."""
    with timed(timings, "inpaint_s"):
        views = inpaint_views(views, sketches, work, config.inpaint if inpaint else None, reporter, amodal)
    return train_and_extract(views, work, config, reporter, timings, force=force)


def _log_selection(views: ObjectViews, reporter: Reporter) -> None:
    """Say when the frames were not the release's choice alone: a relative rule, sketched frames added."""
    rule = views.info.get("selection_rule") or {}
    if rule.get("rule") == RELATIVE:
        reporter.log(f"object {views.object_id} is below the release's frame rule ({rule['release_frames']} "
                     f"frame(s) large enough): its {rule['candidate_frames']} frames showing >= {rule['min_px']} px "
                     "were used (relative rule)")
    if views.info.get("added_for_sketches"):
        reporter.log("frames added to the views for their sketches: "
                     + ", ".join(map(str, views.info["added_for_sketches"])))


def given_up(config: InpaintConfig) -> Any:
    """The up the user gave (`inpaint.up`, `--up`) as a unit vector, None to estimate it."""
    from o2recon_core.scan.up import parse_up

    return None if config.up is None else parse_up(config.up)


def evaluate_against_groundtruth(scene: Any, object_id: int, meshes: dict[str, Path]) -> dict[str, dict]:
    """{method: {"complete": metrics, "visible": metrics}} for the gt meshes the scene has."""
    from o2recon_core.evaluate import evaluate_paths
    from o2recon_core.scan.groundtruth import complete_mesh_path, visible_mesh_path

    gts = {"complete": complete_mesh_path(scene, object_id), "visible": visible_mesh_path(scene, object_id)}
    return {name: {kind: evaluate_paths(mesh, gt) for kind, gt in gts.items() if gt is not None}
            for name, mesh in meshes.items()}


def mesh_observation(mesh_path: Path, scene: Any | None, object_id: int) -> dict[str, float]:
    """The completed mesh's observed / completed shares (`mesh_attributes.py`) and, where `scene`
    has a gt/visible mesh of the object, how well the observed flags agree with it
    (`evaluate.observed_agreement`)."""
    import numpy as np

    from o2recon_core.evaluate import load_samples, observed_agreement
    from o2recon_core.mesh_attributes import OBSERVED, has_observation, load_mesh, observation_shares
    from o2recon_core.scan.groundtruth import visible_mesh_path

    mesh = load_mesh(mesh_path)
    out = {k: round(v, 4) for k, v in observation_shares(mesh).items()}
    visible = visible_mesh_path(scene, object_id) if scene is not None and has_observation(mesh) else None
    if visible is not None:
        agree = observed_agreement(mesh.vertices, np.asarray(mesh.vertex_attributes[OBSERVED]),
                                   load_samples(visible, seed=1))
        out.update(agreement_vs_visible=round(agree["agreement"], 4), seen_share_vs_visible=round(agree["seen_share"], 4))
    return out


def run_object(scene_path: str | Path, object_id: int, work: str | Path, config: Config,
               options: RunOptions | None = None, reporter: Reporter = QUIET) -> dict[str, Any]:
    """Every stage for one object; returns paths, per-stage seconds, metrics and peak memory.

    Writes `work/views.*`, `work/inpaint/`, `work/train/`, `work/mesh.ply`, and with ground truth
    `work/tsdf.ply` and `work/metrics.json`; claims `work` meanwhile (`workfolder`). A work folder
    with a checkpoint needs `options.resume` (continue it) or `options.force` (start over).
    """
    from o2recon_core.objects import require_object
    from o2recon_core.scan import open_scene
    from o2recon_core.workfolder import claim_work_folder

    options = options or RunOptions()
    scene = open_scene(scene_path)
    require_object(scene, object_id)  # a mistyped id creates no work folder
    with claim_work_folder(work):
        if not options.resume:
            start_over(Path(work), options.force)
        return _run_object(scene, object_id, Path(work), config, options, reporter)


def start_over(work: Path, force: bool) -> None:
    """Before a run that does not resume: refused where `work` has a checkpoint, unless `force`;
    then the earlier run's outputs are removed first, so that nothing a kill leaves can pass for
    this run's (the old checkpoint resumed, the old views.json beside new views, a stale mesh)."""
    from o2recon_core.contract import VIEWS_JSON, checkpoint_path
    from o2recon_core.train.checkpoint import refuse_to_start_over

    if not force:
        refuse_to_start_over(work)
    for stale in (checkpoint_path(work), work / VIEWS_JSON, work / MESH_PLY, work / MESH_GLB, work / TSDF_PLY,
                  work / METRICS_JSON):
        stale.unlink(missing_ok=True)


def _run_object(scene: Any, object_id: int, work: Path, config: Config, options: RunOptions,
                reporter: Reporter) -> dict[str, Any]:
    from o2recon_core.fusion.tsdf import fuse_object
    from o2recon_core.mesh import export_mesh
    from o2recon_core.scan.groundtruth import complete_mesh_path

    timings: dict[str, float] = {}
    t0 = time.monotonic()
    with timed(timings, "views_and_inpaint_s"):
        views = prepare_views(scene, object_id, work, options, config, reporter)
    trained = train_and_extract(views, work, config, reporter, timings, options.resume, options.force,
                                options.faces, options.glb)
    summary: dict[str, Any] = {"object_id": int(object_id), "label": views.label, "work": str(work), **trained}
    if trained["interrupted"]:
        summary["timings"] = timings
        return summary
    mesh_path = Path(trained["mesh"])
    meshes = {"o2recon": mesh_path}
    has_gt = options.metrics and complete_mesh_path(scene, object_id) is not None
    if options.baseline and has_gt:
        with timed(timings, "tsdf_s"):
            meshes["tsdf"] = export_mesh(fuse_object(views), work / TSDF_PLY)
        summary["tsdf_mesh"] = str(meshes["tsdf"])
    with timed(timings, "evaluate_s"):
        metrics = evaluate_against_groundtruth(scene, object_id, meshes) if options.metrics else {}
        summary["observation"] = mesh_observation(mesh_path, scene if options.metrics else None, object_id)
    timings["total_s"] = time.monotonic() - t0
    summary.update(timings=timings, peak_rss_mib=round(_peak_rss_mib(), 1))
    if any(metrics.values()):
        summary["metrics"] = metrics
        write_json(work / METRICS_JSON, summary)
    return summary
