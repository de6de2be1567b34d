"""Per-object frame selection, masks and normalisation: from a `Scene` to one object's `ObjectViews`.

Follows the authors' release: object mask = (instance == id) on the depth grid, 3x3 erode then
3x3 dilate; a frame counts when the mask has >= 40,000 px at 1296x968 (scaled by pixel area to
the grid it is computed on); objects seen in < 20 such frames are dropped; 20-40 frames are kept
by k-means over camera poses (position + viewing direction), one per cluster. Small scans (fewer
frames than a real ScanNet sequence) ask for a fraction of their frames instead of 20: see
`ObjectSelection.min_frames_for`.

Only numpy and OpenCV are imported: the Blender add-on cleans masks with `clean_mask` in its own
process (listing and frame selection run in the core's `objects` subprocess).
"""

from __future__ import annotations

import math
import os
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from o2recon_core.camera import backproject_depth
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.scan.groundtruth import amodal_dir, amodal_mask, amodal_object_ids
from o2recon_core.scan.scene import Scene
from o2recon_core.views import ObjectViews

#: Called as on_progress(frames_done, frames_total) during the passes over a scan.
ProgressFn = Callable[[int, int], None]

UNLABELLED = "object"

#: What "occluded" means wherever objects are picked (the benchmark's suites, `o2recon run-scene`):
#: at least a fifth of the amodal silhouette hidden, summed over the frames.
MIN_OCCLUSION = 0.2


@dataclass(frozen=True)
class ObjectSelection:
    """Thresholds of the frame selection; the defaults are the release's."""

    min_frames: int = 20
    #: Scans with fewer than min_frames / small_scan_fraction frames ask for this fraction instead.
    small_scan_fraction: float = 0.2
    min_pixels_at_full_res: int = 40_000
    full_res: tuple[int, int] = (1296, 968)
    min_views: int = 20
    max_views: int = 40
    frames_per_cluster: int = 10
    kernel: int = 3
    #: Depth of mask pixels this fraction of their depth behind a neighbour is set invalid (flying
    #: pixels); fused points outside these per-axis percentiles (and 100 - it) are ignored too.
    edge_jump: float = 0.04
    outlier_percentile: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        problems = [name for name, bad in (
            ("min_frames >= 1", self.min_frames < 1),
            ("0 < small_scan_fraction <= 1", not 0 < self.small_scan_fraction <= 1),
            ("min_pixels_at_full_res >= 0", self.min_pixels_at_full_res < 0),
            ("1 <= min_views <= max_views", not 1 <= self.min_views <= self.max_views),
            ("frames_per_cluster >= 1", self.frames_per_cluster < 1),
            ("kernel odd and >= 1", self.kernel < 1 or self.kernel % 2 == 0),
            ("0 <= outlier_percentile < 50", not 0 <= self.outlier_percentile < 50),
            ("edge_jump > 0", not self.edge_jump > 0),
        ) if bad]
        if problems:
            raise ConfigError(f"object selection settings must satisfy: {', '.join(problems)}")

    def to_json(self) -> dict:
        """The settings as JSON values (kept in `ObjectViews.info` as provenance)."""
        return {**asdict(self), "full_res": list(self.full_res)}

    def min_pixels(self, width: int, height: int) -> int:
        """The pixel threshold on a width x height grid (same fraction of the image)."""
        return int(math.ceil(self.min_pixels_at_full_res * width * height / (self.full_res[0] * self.full_res[1])))

    def min_frames_for(self, total_frames: int) -> int:
        return max(1, min(self.min_frames, int(math.ceil(total_frames * self.small_scan_fraction))))

    def num_views(self, candidates: int) -> int:
        """clamp(N / frames_per_cluster, min_views, max_views), never more than the N candidates."""
        return min(candidates, max(self.min_views, min(self.max_views, candidates // self.frames_per_cluster)))


@dataclass
class ObjectSummary:
    id: int
    label: str
    frames: int  # frames whose cleaned mask passes the pixel threshold
    visible_px: int  # cleaned-mask pixels over those frames, on the depth grid
    occlusion: float | None  # fraction of the amodal silhouette hidden, None without ground truth
    usable: bool  # seen in enough frames to be reconstructed
    #: The frames `load_object_views` trains on (empty when not usable): listed here so the add-on
    #: offers exactly these for sketching instead of running its own, possibly different, k-means.
    views: list[int] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def is_occluded(summary: "ObjectSummary", min_occlusion: float = MIN_OCCLUSION) -> bool:
    """Usable and known (amodal ground truth) to be at least `min_occlusion` hidden."""
    return summary.usable and summary.occlusion is not None and summary.occlusion >= min_occlusion


def clean_mask(mask: np.ndarray, kernel: int = 3) -> np.ndarray:
    """Erode then dilate: removes the thin slivers instance masks leave at depth edges."""
    k = np.ones((kernel, kernel), np.uint8)
    return cv2.dilate(cv2.erode(mask.astype(np.uint8), k), k).astype(bool)


@dataclass
class _FrameStats:
    """What one frame shows, on the depth grid."""

    raw_px: dict[int, int]  # instance id -> pixels of (instance == id)
    clean_px: dict[int, int]  # instance id -> cleaned-mask pixels, only where >= the threshold
    label_votes: dict[int, dict[int, int]]  # instance id -> label id -> pixels
    amodal: dict[int, tuple[int, int]]  # instance id -> (amodal px, amodal px not visible)


def _frame_stats(scene: Scene, fid: int, selection: ObjectSelection, min_px: int, only: int | None,
                 amodal_folders: dict[int, Path | None]) -> _FrameStats:
    inst = scene.to_depth_grid(scene.instance(fid)).ravel()
    label = scene.to_depth_grid(scene.label(fid)).ravel()
    counts = np.bincount(np.maximum(inst, 0))
    ids = np.flatnonzero(counts)
    raw_px = {int(i): int(counts[i]) for i in ids if i > 0}
    fg = inst > 0 if only is None else inst == only
    votes: dict[int, dict[int, int]] = {}
    if fg.any():
        n_labels = int(label.max()) + 1
        keys, n = np.unique(inst[fg].astype(np.int64) * n_labels + label[fg], return_counts=True)
        for key, c in zip(keys.tolist(), n.tolist()):
            oid, lid = divmod(key, n_labels)
            if lid > 0:
                votes.setdefault(oid, {})[lid] = c
    shape = (scene.depth_intrinsics.height, scene.depth_intrinsics.width)
    inst = inst.reshape(shape)
    clean_px = {}
    for oid, n in raw_px.items():
        if n >= min_px and (only is None or oid == only):  # cleaning only removes pixels
            px = int(clean_mask(inst == oid, selection.kernel).sum())
            if px >= min_px:
                clean_px[oid] = px
    amodal = {}
    for oid, folder in amodal_folders.items():
        a_mask = amodal_mask(scene, oid, fid, folder)
        a = int(a_mask.sum())
        if a:
            amodal[oid] = (a, a - int((a_mask & (inst == oid)).sum()))
    return _FrameStats(raw_px, clean_px, votes, amodal)


@dataclass
class _Survey:
    """What one pass over the frames found."""

    frame_pixels: dict[int, dict[int, int]] = field(default_factory=dict)  # object -> frame -> px
    seen: set[int] = field(default_factory=set)  # every instance id present anywhere
    label_votes: dict[int, Counter] = field(default_factory=dict)  # object -> label id -> px
    amodal_px: Counter = field(default_factory=Counter)  # object -> amodal px (gt only)
    hidden_px: Counter = field(default_factory=Counter)  # object -> amodal px not visible


def _survey(scene: Scene, selection: ObjectSelection, only: int | None = None,
            with_occlusion: bool = False, on_progress: ProgressFn | None = None) -> _Survey:
    """One pass over the frames on the depth grid: passing frames, label votes, occlusion."""
    K = scene.depth_intrinsics
    min_px = selection.min_pixels(K.width, K.height)
    amodal_folders = {oid: amodal_dir(scene, oid) for oid in amodal_object_ids(scene)} if with_occlusion else {}
    out = _Survey()
    total = len(scene.frame_ids)
    stats = _ordered_map(lambda fid: _frame_stats(scene, fid, selection, min_px, only, amodal_folders),
                         scene.frame_ids)
    for step, (fid, st) in enumerate(zip(scene.frame_ids, stats), start=1):
        out.seen.update(st.raw_px)
        for oid, px in st.clean_px.items():
            out.frame_pixels.setdefault(oid, {})[fid] = px
        for oid, votes in st.label_votes.items():
            out.label_votes.setdefault(oid, Counter()).update(votes)
        for oid, (a, hidden) in st.amodal.items():
            out.amodal_px[oid] += a
            out.hidden_px[oid] += hidden
        if on_progress is not None and (step % max(1, total // 100) == 0 or step == total):
            on_progress(step, total)
    return out


def _ordered_map(fn: Callable[[int], _FrameStats], items: list[int]) -> Iterator[_FrameStats]:
    """fn over items in worker threads (image decoding releases the GIL), results in order.

    At most a few frames are in flight, so memory stays flat on long scans and an error (or
    Ctrl-C) surfaces at once instead of after every queued frame has been read.
    """
    workers = min(8, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        window: deque[Future] = deque()
        try:
            for item in items:
                window.append(pool.submit(fn, item))
                if len(window) >= 2 * workers:
                    yield window.popleft().result()
            while window:
                yield window.popleft().result()
        finally:
            for pending in window:
                pending.cancel()


def _label_of(scene: Scene, votes: Counter | None) -> str:
    if not votes:
        return UNLABELLED
    return scene.label_name(votes.most_common(1)[0][0])


def list_objects(scene: Scene, selection: ObjectSelection | None = None,
                 on_progress: ProgressFn | None = None) -> list[ObjectSummary]:
    """Every instance in the scan with its label, frame count, visible pixels and (gt) occlusion.

    Objects seen anywhere are listed, sorted by id, `usable` saying whether they pass the
    frame-count threshold. Occlusion needs amodal ground truth (generated scenes); objects that
    are in view in no amodal frame get None.
    """
    selection = selection or ObjectSelection()
    survey = _survey(scene, selection, with_occlusion=True, on_progress=on_progress)
    need = selection.min_frames_for(len(scene.frame_ids))
    summaries = []
    for oid in sorted(survey.seen | set(survey.amodal_px)):
        frames = survey.frame_pixels.get(oid, {})
        amodal = survey.amodal_px.get(oid, 0)
        usable = len(frames) >= need
        summaries.append(ObjectSummary(
            id=int(oid), label=_label_of(scene, survey.label_votes.get(oid)), frames=len(frames),
            visible_px=int(sum(frames.values())),
            occlusion=survey.hidden_px[oid] / amodal if amodal else None,
            usable=usable, views=_chosen_frames(scene, frames, selection) if usable else []))
    return summaries


def _chosen_frames(scene: Scene, frames: dict[int, int], selection: ObjectSelection) -> list[int]:
    """The training frames among an object's passing frames: one selection for every caller."""
    candidates = sorted(frames)
    picked = select_views(np.stack([scene.poses[f] for f in candidates]), selection.num_views(len(candidates)),
                          selection.seed)
    return [candidates[i] for i in picked]


def select_views(poses: np.ndarray, count: int, seed: int = 0) -> list[int]:
    """Indices of `count` poses spread over the trajectory: k-means on (position, viewing
    direction), the member nearest each cluster centre. Deterministic for a given seed."""
    n = len(poses)
    if count >= n:
        return list(range(n))
    feats = np.concatenate([poses[:, :3, 3], poses[:, :3, 2]], axis=1).astype(np.float32)
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)
    _, labels, centers = cv2.kmeans(feats, count, None, criteria, 3, cv2.KMEANS_PP_CENTERS)
    labels = labels.ravel()
    chosen = []
    for c in range(count):
        members = np.flatnonzero(labels == c)
        if members.size:
            chosen.append(int(members[np.argmin(np.linalg.norm(feats[members] - centers[c], axis=1))]))
    return sorted(set(chosen))


def behind_depth_edge(depth: np.ndarray, relative_jump: float) -> np.ndarray:
    """Pixels lying more than `relative_jump` of their depth behind a 3x3 neighbour.

    At depth jumps sensors return flying pixels (mixtures of the near and the far surface), and
    a label image registered from the colour camera puts a pixel or two of background inside
    the object mask; both would stretch the object's box far behind it. The near side of a jump
    (the object's own silhouette) is kept. Holes (0) are ignored.
    """
    z = depth.astype(np.float32)
    z_min = cv2.erode(np.where(z > 0, z, np.float32(np.inf)), np.ones((3, 3), np.uint8))
    return (z - z_min) > relative_jump * z


def normalisation(points: np.ndarray, outlier_percentile: float) -> tuple[np.ndarray, float]:
    """Centre and scale putting the points' robust AABB in the unit sphere (centre of the box,
    half its diagonal); points beyond the per-axis percentiles are dropped first."""
    lo, hi = np.percentile(points, [outlier_percentile, 100.0 - outlier_percentile], axis=0)
    inside = points[np.all((points >= lo) & (points <= hi), axis=1)]
    lo, hi = inside.min(axis=0), inside.max(axis=0)
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo) / 2.0)


def load_object_views(scene: Scene, object_id: int, selection: ObjectSelection | None = None,
                      on_progress: ProgressFn | None = None) -> ObjectViews:
    """The object's selected frames on the depth grid, with masks and its normalisation."""
    selection = selection or ObjectSelection()
    object_id = int(object_id)
    survey = _survey(scene, selection, only=object_id, on_progress=on_progress)
    if object_id not in survey.seen:
        ids = ", ".join(str(i) for i in sorted(survey.seen)) or "none"
        raise ConfigError(f"{scene.path}: no object {object_id} in the instance images (objects: {ids})")
    frames = survey.frame_pixels.get(object_id, {})
    need = selection.min_frames_for(len(scene.frame_ids))
    if len(frames) < need:
        K = scene.depth_intrinsics
        raise ConfigError(
            f"{scene.path}: object {object_id} covers >= {selection.min_pixels(K.width, K.height)} px in only "
            f"{len(frames)} frame(s); {need} are needed (ObjectSelection.min_frames / min_pixels_at_full_res)")
    frame_ids = _chosen_frames(scene, frames, selection)

    K = scene.depth_intrinsics
    colors = np.zeros((len(frame_ids), K.height, K.width, 3), np.uint8)
    depths = np.zeros((len(frame_ids), K.height, K.width), np.float32)
    masks = np.zeros((len(frame_ids), K.height, K.width), bool)
    points = []
    dropped = 0
    for i, fid in enumerate(frame_ids):
        frame = scene.rgbd(fid)
        masks[i] = clean_mask(frame.instance == object_id, selection.kernel)
        # inside the object, depth behind a jump is a flying pixel or the background: invalid
        flying = masks[i] & (frame.depth > 0) & behind_depth_edge(frame.depth, selection.edge_jump)
        dropped += int(flying.sum())
        colors[i], depths[i] = frame.color, np.where(flying, np.float32(0), frame.depth)
        points.append(backproject_depth(depths[i], K, frame.pose, masks[i])[0])
    cloud = np.concatenate(points)
    if len(cloud) < 8:
        raise O2ReconError(f"{scene.path}: object {object_id} has almost no valid depth inside its masks "
                           f"({len(cloud)} points); it cannot be normalised")
    center, scale = normalisation(cloud, selection.outlier_percentile)
    if not scale > 0:
        raise O2ReconError(f"{scene.path}: object {object_id}'s depth points are all at one place; cannot normalise")
    return ObjectViews(
        object_id=object_id, label=_label_of(scene, survey.label_votes.get(object_id)),
        scene_path=str(scene.path), frame_ids=frame_ids, intrinsics=K,
        poses=np.stack([scene.poses[f] for f in frame_ids]), colors=colors, depths=depths,
        visible_masks=masks, updated_masks=masks.copy(), center=center, scale=scale,
        info={"stage": "objects", "candidate_frames": len(frames), "flying_depth_px": dropped,
              "selection": selection.to_json()})


def objects_table(summaries: list[ObjectSummary]) -> str:
    """A readable table of `list_objects`' result for the terminal."""
    rows = [("id", "label", "frames", "visible px", "occlusion", "usable")]
    for s in summaries:
        rows.append((str(s.id), s.label, str(s.frames), str(s.visible_px),
                     "-" if s.occlusion is None else f"{100 * s.occlusion:.0f}%", "yes" if s.usable else "no"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) if i == 1 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
                     for r in rows)
