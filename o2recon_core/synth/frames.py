"""Renders a generated scene's frames, in this process or spread over worker processes.

A full-size frame costs about a second of ray casting and shading, and frames are independent:
each has its own noise generator spawned from the seed, so a worker rebuilds the whole scene
plan from the seed alone and renders any subset of frames bit for bit as a single process
would. What crosses frames is ground-truth bookkeeping whose merge does not depend on order:
the faces some frame saw (a logical OR) and pixel counts (sums).
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from o2recon_core.synth.groundtruth import Occlusion, VisibleSurface
from o2recon_core.synth.layout import FIRST_CURVED_SEED, Layout, make_layout
from o2recon_core.synth.noise import ColorNoise, DepthNoise, depth_to_millimetres
from o2recon_core.synth.render import Renderer
from o2recon_core.synth.settings import SynthSettings, settings_for
from o2recon_core.synth.trajectory import camera_path, invalid_frames
from o2recon_core.synth.writer import SceneWriter

#: Frames a worker renders per task: small enough for steady progress, large enough that
#: returning the seen-face mask (one byte per ground-truth face) costs nothing.
FRAMES_PER_TASK = 4


@dataclass
class ScenePlan:
    """Everything the seed decides before any frame is rendered."""

    seed: int
    small: bool
    noise: bool
    settings: SynthSettings
    layout: Layout
    poses: np.ndarray
    invalid: set[int]
    frame_seeds: list[np.random.SeedSequence]

    @classmethod
    def from_seed(cls, seed: int, small: bool, noise: bool) -> "ScenePlan":
        cfg = settings_for(small)
        layout_ss, path_ss, noise_ss = np.random.SeedSequence(seed).spawn(3)
        layout = make_layout(np.random.default_rng(layout_ss), curved=seed >= FIRST_CURVED_SEED)
        path_rng = np.random.default_rng(path_ss)
        poses = camera_path(path_rng, layout.room, cfg.n_frames)
        invalid = set(invalid_frames(path_rng, cfg.n_frames, cfg.n_invalid_poses))
        return cls(seed, small, noise, cfg, layout, poses, invalid, noise_ss.spawn(cfg.n_frames))

    def complete_meshes(self) -> dict[int, trimesh.Trimesh]:
        return {obj.instance_id: obj.mesh() for obj in self.layout.objects}


class FrameRenderer:
    """Renders and writes frames of one plan, and accumulates what they saw of each object."""

    def __init__(self, plan: ScenePlan, out: Path, complete: dict[int, trimesh.Trimesh] | None = None) -> None:
        self.plan = plan
        self.writer = SceneWriter(out, prepare=False)
        self.renderer = Renderer(plan.layout)
        self.visible = VisibleSurface(complete or plan.complete_meshes(), plan.settings.gt_face_size)
        self.depth_noise, self.color_noise = DepthNoise(), ColorNoise()

    def render(self, frames: list[int], occlusion: Occlusion) -> None:
        """Write `frames` (colour, depth, pose, labels, amodal masks); count them into `occlusion`
        and into `self.visible`."""
        plan, cfg = self.plan, self.plan.settings
        depth_range = (self.depth_noise.min_range_m, self.depth_noise.max_range_m)
        for i in frames:
            pose = plan.poses[i]
            hits_c = self.renderer.cast(cfg.color, pose, amodal=True)
            hits_d = self.renderer.cast(cfg.depth, pose)
            color = self.renderer.shade(hits_c)
            depth = hits_d.depth
            if plan.noise:
                rng = np.random.default_rng(plan.frame_seeds[i])
                depth = self.depth_noise.apply(depth, hits_d.view_cosine, rng, fx=cfg.depth.fx)
                color = self.color_noise.apply(color, rng)
            written_pose = np.full((4, 4), -np.inf) if i in plan.invalid else pose
            self.writer.frame(i, color, depth_to_millimetres(depth), written_pose, hits_c.instance, hits_c.label)
            amodal = hits_c.amodal or {}
            for obj_id, mask in amodal.items():
                if mask.any():
                    self.writer.amodal(obj_id, i, mask)
            if i not in plan.invalid:
                occlusion.observe(hits_c.instance, amodal)
                self.visible.observe(self.renderer, cfg.depth, pose, depth_range)


def default_workers(small: bool) -> int:
    """Every core for a full-size scene; one process for a small one (a worker's start-up, about
    a second, would cost more than its frames)."""
    return 1 if small else max(1, min(os.cpu_count() or 1, 8))


_WORKER: FrameRenderer | None = None


def _start_worker(seed: int, small: bool, noise: bool, out: str) -> None:
    global _WORKER
    _WORKER = FrameRenderer(ScenePlan.from_seed(seed, small, noise), Path(out))


def _render_task(frames: list[int]) -> tuple[int, np.ndarray, Occlusion]:
    """One task in a worker: its frames' pixel counts, and every face this worker has seen so far
    (OR-ing a superset again changes nothing, so the mask can stay cumulative)."""
    assert _WORKER is not None, "worker not started"
    occlusion = Occlusion()
    _WORKER.render(frames, occlusion)
    return len(frames), _WORKER.visible.seen.copy(), occlusion


def render_frames(plan: ScenePlan, out: Path, complete: dict[int, trimesh.Trimesh], workers: int,
                  on_progress: Callable[[int, int], None]) -> tuple[VisibleSurface, Occlusion]:
    """Render every frame of `plan` into `out` with `workers` processes; the merged ground truth."""
    n = plan.settings.n_frames
    local = FrameRenderer(plan, out, complete)
    occlusion = Occlusion()
    if workers <= 1:
        for i in range(n):
            local.render([i], occlusion)
            on_progress(i + 1, n)
        return local.visible, occlusion
    tasks = [list(range(s, min(s + FRAMES_PER_TASK, n))) for s in range(0, n, FRAMES_PER_TASK)]
    done = 0
    # spawn, not fork: the parent may hold torch's or BLAS's threads, which a fork copies broken
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker,
                             initargs=(plan.seed, plan.small, plan.noise, str(out))) as pool:
        pending = {pool.submit(_render_task, t) for t in tasks}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    count, seen, part = future.result()
                    local.visible.merge(seen)
                    occlusion.merge(part)
                    done += count
                    on_progress(done, n)
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    return local.visible, occlusion
