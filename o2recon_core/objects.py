"""Per-object frame selection, masks and normalisation: from a `Scene` to one object's `ObjectViews`.

Follows the authors' release: object mask = (instance == id) on the depth grid, 3x3 erode then
3x3 dilate; a frame counts when the mask has >= 40,000 px at 1296x968 (scaled by pixel area to
the grid it is computed on); objects seen in < 20 such frames fail that rule; 20-40 frames are
kept by k-means over camera poses (position + viewing direction), one per cluster. Small scans
(fewer frames than a real ScanNet sequence) ask for a fraction of their frames instead of 20: see
`ObjectSelection.min_frames_for`.

An object below the release's rule (small, or mostly hidden: the objects that most need
completing) falls back to a relative rule: the frames where it shows at least a fraction of its
largest visible area, k-means over their poses as before (`ObjectSelection.relative*`). The
release's rule stays `ObjectSummary.usable`, the benchmark's filter. Frames the user sketches are
added to the chosen ones (`load_object_views(extra_frames=...)`), and `suggest_sketch_frames`
proposes where to sketch from the data alone: frames from different directions where a nearer
surface meets the object's outline.

Only numpy and OpenCV are imported (listing and frame selection run in the core's `objects`
subprocess; the add-on's own process uses `masks`, the mask rules both share).
"""

from __future__ import annotations

import math
import os
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from o2recon_core.camera import backproject_depth
from o2recon_core.errors import ConfigError, O2ReconError
from o2recon_core.masks import OCCLUDER_MARGIN_M, clean_mask, occluded_outline
from o2recon_core.scan.depth_edges import drop_depth_edges
from o2recon_core.scan.groundtruth import amodal_dir, amodal_mask, amodal_object_ids
from o2recon_core.scan.scene import Scene
from o2recon_core.scan.seen_through import gather_seen_through
from o2recon_core.scan.up import estimate_up
from o2recon_core.views import ObjectViews

#: Called as on_progress(frames_done, frames_total) during the passes over a scan.
ProgressFn = Callable[[int, int], None]

UNLABELLED = "object"

#: What "occluded" means wherever objects are picked (the benchmark's suites, `o2recon run-scene`):
#: at least a fifth of the amodal silhouette hidden, summed over the frames.
MIN_OCCLUSION = 0.2


#: `ObjectSummary.rule` / `info["selection_rule"]["rule"]`: which rule chose an object's frames.
RELEASE, RELATIVE = "release", "relative"


@dataclass
class ObjectSelection:
    """Thresholds of the frame selection; the defaults are the release's. Also the `selection`
    section of the settings tree (`--set selection.min_frames=10`): call `validate()` after
    changing fields."""

    min_frames: int = 20
    #: Scans with fewer than min_frames / small_scan_fraction frames ask for this fraction instead.
    small_scan_fraction: float = 0.2
    min_pixels_at_full_res: int = 40_000
    full_res: tuple[int, int] = (1296, 968)
    min_views: int = 20
    max_views: int = 40
    frames_per_cluster: int = 10
    kernel: int = 3
    #: Depth this fraction of its depth behind a pixel within 2 px, or matching no neighbour, is set
    #: invalid in every frame read (flying pixels: `scan/depth_edges.py`; 0 keeps all depth);
    #: fused points outside these per-axis percentiles (and 100 - it) are ignored too.
    edge_jump: float = 0.04
    outlier_percentile: float = 1.0
    seed: int = 0
    #: Below the release's rule: the frames showing >= relative_fraction of the object's largest
    #: cleaned mask (and >= relative_min_pixels_at_full_res, scaled), if there are relative_min_frames.
    relative: bool = True
    relative_fraction: float = 0.5
    relative_min_frames: int = 3
    relative_min_pixels_at_full_res: int = 4_000
    #: Sketch suggestions: among frames showing >= suggest_min_fraction of the object's largest
    #: cleaned mask (the most hidden frames show the least of it), those whose outline a surface
    #: occluder_margin_m nearer meets, seen from directions suggest_min_angle_deg apart where they allow.
    suggestions: int = 3
    suggest_min_fraction: float = 0.25
    suggest_min_angle_deg: float = 20.0
    occluder_margin_m: float = OCCLUDER_MARGIN_M

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming every setting out of range."""
        problems = [name for name, bad in (
            ("min_frames >= 1", self.min_frames < 1),
            ("0 < small_scan_fraction <= 1", not 0 < self.small_scan_fraction <= 1),
            ("min_pixels_at_full_res >= 0", self.min_pixels_at_full_res < 0),
            ("1 <= min_views <= max_views", not 1 <= self.min_views <= self.max_views),
            ("frames_per_cluster >= 1", self.frames_per_cluster < 1),
            ("kernel odd and >= 1", self.kernel < 1 or self.kernel % 2 == 0),
            ("0 <= outlier_percentile < 50", not 0 <= self.outlier_percentile < 50),
            ("edge_jump >= 0", not self.edge_jump >= 0),
            ("0 < relative_fraction <= 1", not 0 < self.relative_fraction <= 1),
            ("relative_min_frames >= 1", self.relative_min_frames < 1),
            ("relative_min_pixels_at_full_res >= 1", self.relative_min_pixels_at_full_res < 1),
            ("suggestions >= 0", self.suggestions < 0),
            ("0 < suggest_min_fraction <= 1", not 0 < self.suggest_min_fraction <= 1),
            ("0 <= suggest_min_angle_deg < 180", not 0 <= self.suggest_min_angle_deg < 180),
            ("occluder_margin_m >= 0", self.occluder_margin_m < 0),
        ) if bad]
        if problems:
            raise ConfigError(f"object selection settings must satisfy: {', '.join(problems)}")

    def to_json(self) -> dict:
        """The settings as JSON values (kept in `ObjectViews.info` as provenance)."""
        return {**asdict(self), "full_res": list(self.full_res)}

    def min_pixels(self, width: int, height: int, at_full_res: int | None = None) -> int:
        """The pixel threshold (or `at_full_res`) on a width x height grid (same fraction of the image)."""
        px = self.min_pixels_at_full_res if at_full_res is None else at_full_res
        return int(math.ceil(px * width * height / (self.full_res[0] * self.full_res[1])))

    def survey_pixels(self, width: int, height: int) -> int:
        """The fewest cleaned-mask pixels a frame needs to count under either rule."""
        floor = self.min_pixels(width, height, self.relative_min_pixels_at_full_res) if self.relative else None
        return min(self.min_pixels(width, height), floor) if floor is not None else self.min_pixels(width, height)

    def min_frames_for(self, total_frames: int) -> int:
        return max(1, min(self.min_frames, int(math.ceil(total_frames * self.small_scan_fraction))))

    def num_views(self, candidates: int) -> int:
        """clamp(N / frames_per_cluster, min_views, max_views), never more than the N candidates."""
        return min(candidates, max(self.min_views, min(self.max_views, candidates // self.frames_per_cluster)))


@dataclass
class ObjectSummary:
    id: int
    label: str
    frames: int  # frames whose cleaned mask passes the release's pixel threshold
    visible_px: int  # cleaned-mask pixels over the candidate frames of its rule, on the depth grid
    occlusion: float | None  # fraction of the amodal silhouette hidden, None without ground truth
    usable: bool  # passes the release's rule (the benchmark's filter)
    #: The frames `load_object_views` trains on (empty when no rule accepts the object): listed
    #: here so the add-on offers exactly these instead of running its own, possibly different, k-means.
    views: list[int] = field(default_factory=list)
    rule: str | None = None  # RELEASE, RELATIVE (small or mostly hidden), None: cannot be reconstructed
    #: Frames worth sketching, best first (`suggest_sketch_frames`); any of them may lie outside `views`.
    suggested_sketch_frames: list[int] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def is_occluded(summary: "ObjectSummary", min_occlusion: float = MIN_OCCLUSION) -> bool:
    """Usable and known (amodal ground truth) to be at least `min_occlusion` hidden."""
    return summary.usable and summary.occlusion is not None and summary.occlusion >= min_occlusion


@dataclass
class _FrameStats:
    """What one frame shows, on the depth grid."""

    raw_px: dict[int, int]  # instance id -> pixels of (instance == id)
    clean_px: dict[int, int]  # instance id -> cleaned-mask pixels, only where >= the threshold
    label_votes: dict[int, dict[int, int]]  # instance id -> label id -> pixels
    amodal: dict[int, tuple[int, int]]  # instance id -> (amodal px, amodal px not visible)
    #: instance id -> (`occluded_outline` share, mask centroid u, v), for the clean_px objects
    outline: dict[int, tuple[float, float, float]]


def _frame_stats(scene: Scene, fid: int, selection: ObjectSelection, min_px: int, only: int | None,
                 amodal_folders: dict[int, Path | None], with_outline: bool) -> _FrameStats:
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
    clean_px, outline = {}, {}
    depth = scene.depth(fid) if with_outline else None
    pad = selection.kernel  # the cleaned mask lies inside the raw one's box: work on the box plus a margin
    for oid, n in raw_px.items():
        if n >= min_px and (only is None or oid == only):  # cleaning only removes pixels
            x, y, w, h = cv2.boundingRect((inst == oid).view(np.uint8))
            x0, y0 = max(0, x - pad), max(0, y - pad)
            box = (slice(y0, y + h + pad), slice(x0, x + w + pad))
            mask = clean_mask(inst[box] == oid, selection.kernel)
            px = int(mask.sum())
            if px >= min_px:
                clean_px[oid] = px
                if depth is not None:
                    v, u = np.nonzero(mask)
                    outline[oid] = (occluded_outline(mask, depth[box], selection.occluder_margin_m),
                                    float(u.mean()) + x0, float(v.mean()) + y0)
    amodal = {}
    for oid, folder in amodal_folders.items():
        a_mask = amodal_mask(scene, oid, fid, folder)
        a = int(a_mask.sum())
        if a:
            amodal[oid] = (a, a - int((a_mask & (inst == oid)).sum()))
    return _FrameStats(raw_px, clean_px, votes, amodal, outline)


@dataclass
class _Survey:
    """What one pass over the frames found."""

    frame_pixels: dict[int, dict[int, int]] = field(default_factory=dict)  # object -> frame -> px
    present: dict[int, set[int]] = field(default_factory=dict)  # object -> frames with any of its pixels
    #: object -> frame -> (`occluded_outline` share, mask centroid u, v)
    outline: dict[int, dict[int, tuple[float, float, float]]] = field(default_factory=dict)
    label_votes: dict[int, Counter] = field(default_factory=dict)  # object -> label id -> px
    amodal_px: Counter = field(default_factory=Counter)  # object -> amodal px (gt only)
    hidden_px: Counter = field(default_factory=Counter)  # object -> amodal px not visible


def _survey(scene: Scene, selection: ObjectSelection, only: int | None = None, with_occlusion: bool = False,
            with_outline: bool = False, on_progress: ProgressFn | None = None) -> _Survey:
    """One pass over the frames on the depth grid: frames large enough for either rule, label
    votes, (gt) occlusion, and with `with_outline` the occluded outline share (reads depth too)."""
    selection.validate()
    K = scene.depth_intrinsics
    min_px = selection.survey_pixels(K.width, K.height)
    amodal_folders = {oid: amodal_dir(scene, oid) for oid in amodal_object_ids(scene)} if with_occlusion else {}
    out = _Survey()
    total = len(scene.frame_ids)
    stats = _ordered_map(lambda fid: _frame_stats(scene, fid, selection, min_px, only, amodal_folders,
                                                  with_outline), scene.frame_ids)
    for step, (fid, st) in enumerate(zip(scene.frame_ids, stats), start=1):
        for oid in st.raw_px:
            out.present.setdefault(oid, set()).add(fid)
        for oid, px in st.clean_px.items():
            out.frame_pixels.setdefault(oid, {})[fid] = px
        for oid, share in st.outline.items():
            out.outline.setdefault(oid, {})[fid] = share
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


@dataclass(frozen=True)
class FrameRule:
    """Which rule accepted an object and the candidate frames it gives (k-means picks among them)."""

    rule: str | None  # RELEASE, RELATIVE, or None: neither rule accepts the object
    frames: dict[int, int]  # candidate frame -> cleaned-mask pixels
    min_px: int  # on the depth grid
    min_frames: int
    release_frames: int  # frames passing the release's pixel threshold

    def to_json(self) -> dict:
        return {"rule": self.rule, "min_px": self.min_px, "min_frames": self.min_frames,
                "candidate_frames": len(self.frames), "release_frames": self.release_frames}


def frame_rule(scene: Scene, frames: dict[int, int], selection: ObjectSelection) -> FrameRule:
    """The release's rule, or where it gives too few frames (and `selection.relative`), the
    frames showing at least `relative_fraction` of the object's largest cleaned mask."""
    K = scene.depth_intrinsics
    min_px, need = selection.min_pixels(K.width, K.height), selection.min_frames_for(len(scene.frame_ids))
    release = {f: px for f, px in frames.items() if px >= min_px}
    if len(release) >= need:
        return FrameRule(RELEASE, release, min_px, need, len(release))
    if selection.relative and frames:
        cut = max(selection.min_pixels(K.width, K.height, selection.relative_min_pixels_at_full_res),
                  int(math.ceil(selection.relative_fraction * max(frames.values()))))
        relative = {f: px for f, px in frames.items() if px >= cut}
        if len(relative) >= selection.relative_min_frames:
            return FrameRule(RELATIVE, relative, cut, selection.relative_min_frames, len(release))
    return FrameRule(None, release, min_px, need, len(release))


def list_objects(scene: Scene, selection: ObjectSelection | None = None,
                 on_progress: ProgressFn | None = None) -> list[ObjectSummary]:
    """Every instance in the scan with its label, frame count, visible pixels and (gt) occlusion.

    Objects seen anywhere are listed, sorted by id, `usable` saying whether they pass the
    release's rule and `rule` which rule (if any) chooses their `views`; `suggested_sketch_frames`
    says where to sketch. Occlusion needs amodal ground truth (generated scenes); objects that
    are in view in no amodal frame get None.
    """
    selection = selection or ObjectSelection()
    survey = _survey(scene, selection, with_occlusion=True, with_outline=True, on_progress=on_progress)
    summaries = []
    for oid in sorted(set(survey.present) | set(survey.amodal_px)):
        rule = frame_rule(scene, survey.frame_pixels.get(oid, {}), selection)
        amodal = survey.amodal_px.get(oid, 0)
        accepted = rule.rule is not None
        summaries.append(ObjectSummary(
            id=int(oid), label=_label_of(scene, survey.label_votes.get(oid)), frames=rule.release_frames,
            visible_px=int(sum(rule.frames.values())),
            occlusion=survey.hidden_px[oid] / amodal if amodal else None,
            usable=rule.rule == RELEASE, rule=rule.rule,
            views=_chosen_frames(scene, rule.frames, selection) if accepted else [],
            suggested_sketch_frames=_suggest(scene, survey.frame_pixels.get(oid, {}), survey.outline.get(oid, {}),
                                             selection) if accepted else []))
    return summaries


def _chosen_frames(scene: Scene, frames: dict[int, int], selection: ObjectSelection) -> list[int]:
    """The training frames among an object's candidate frames: one selection for every caller."""
    candidates = sorted(frames)
    picked = select_views(np.stack([scene.poses[f] for f in candidates]), selection.num_views(len(candidates)),
                          selection.seed)
    return [candidates[i] for i in picked]


#: A frame whose outline a nearer surface meets on less than this share is not worth sketching.
MIN_OCCLUDED_SHARE = 0.1


def suggest_sketch_frames(scene: Scene, object_id: int, selection: ObjectSelection | None = None,
                          count: int | None = None, on_progress: ProgressFn | None = None) -> list[int]:
    """Up to `count` (default `selection.suggestions`) frames worth sketching, best first.

    Among the frames showing the object large enough (`suggest_min_fraction` of its largest view,
    and the relative rule's pixel floor; they need not be training frames: a sketched frame joins
    the views), the ones where a nearer surface meets the largest share of its outline
    (`occluded_outline`), spread over the directions the object is seen from (`diverse_frames` on
    the ray through its mask's centroid: unlike the cameras' optical axes, these differ between
    frames taken side by side looking the same way). No ground truth is used, so this works on
    real scans.
    """
    selection = selection or ObjectSelection()
    survey = _survey(scene, selection, only=int(object_id), with_outline=True, on_progress=on_progress)
    return _suggest(scene, survey.frame_pixels.get(int(object_id), {}), survey.outline.get(int(object_id), {}),
                    selection, count)


def _suggest(scene: Scene, frames: dict[int, int], outline: dict[int, tuple[float, float, float]],
             selection: ObjectSelection, count: int | None = None) -> list[int]:
    """`suggest_sketch_frames` from a survey's frame pixels and outline statistics."""
    if not frames:
        return []
    big = selection.suggest_min_fraction * max(frames.values())
    shares = {f: outline[f][0] for f, px in frames.items()
              if px >= big and f in outline and outline[f][0] >= MIN_OCCLUDED_SHARE}
    K = scene.depth_intrinsics
    directions = {}
    for f in shares:  # world direction of the ray through the mask's centroid
        _, u, v = outline[f]
        directions[f] = scene.poses[f][:3, :3] @ np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0])
    return diverse_frames(shares, directions, selection.suggestions if count is None else count,
                          selection.suggest_min_angle_deg)


def diverse_frames(scores: dict[int, float], directions: dict[int, np.ndarray], count: int,
                   min_angle_deg: float) -> list[int]:
    """Up to `count` frames: the best-scoring first, then greedily the frame whose viewing
    direction is farthest (max-min angle) from those chosen, among the frames scoring at least
    half the best; one within `min_angle_deg` of a chosen one (neighbouring frames show the same
    hole twice) only when the pool has no other, and weaker frames only after the whole pool."""
    ranked = sorted(scores, key=lambda f: (-scores[f], f))
    if not ranked or count < 1:
        return []
    unit = {f: np.asarray(d, np.float64) / max(float(np.linalg.norm(d)), 1e-12) for f, d in directions.items()}
    strong = [f for f in ranked if scores[f] >= 0.5 * scores[ranked[0]]]
    chosen = [ranked[0]]
    for pool, min_angle in ((strong, min_angle_deg), (strong, 0.0), (ranked, 0.0)):
        while len(chosen) < min(count, len(ranked)):
            angles = {f: min(math.degrees(math.acos(float(np.clip(unit[f] @ unit[c], -1.0, 1.0))))
                             for c in chosen) for f in pool if f not in chosen}
            best = max(angles, key=lambda f: angles[f], default=None)  # max keeps the best-scoring of equals
            if best is None or angles[best] < min_angle:
                break
            chosen.append(best)
    return chosen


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


def depth_reader(scene: Scene, edge_jump: float) -> Callable[[int], np.ndarray]:
    """Frame id -> its depth as the views and the seen-through evidence read it: flying pixels
    at depth edges dropped (`scan/depth_edges.py`)."""
    return lambda frame_id: drop_depth_edges(scene.depth(frame_id), edge_jump)


def object_sightings(scene: Scene, object_id: int, selection: ObjectSelection | None = None
                     ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(pose, mask, depth) of every usable frame that shows the object, on the depth grid, its
    mask cleaned and its depth read as the views read theirs: every camera of the scan that saw
    it, not only the views chosen for training (what `mesh.observed_vertices` asks)."""
    selection = selection or ObjectSelection()
    read_depth = depth_reader(scene, selection.edge_jump)
    for fid in scene.frame_ids:
        mask = clean_mask(scene.to_depth_grid(scene.instance(fid)) == int(object_id), selection.kernel)
        if mask.any():
            yield scene.poses[fid], mask, read_depth(fid)


def canonical_rotation(points: np.ndarray, up: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """World -> the object's canonical frame (3, 3): z is the scan's `up`, x the points' dominant
    horizontal direction (principal axis of their projection on the floor plane), signed towards
    the mean of the `cameras` (N, 3) positions; y = z x x. The frame turns with the world, so the
    field's axis-aligned encoding sees the object the same way however the scan is rotated."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    seed = np.eye(3)[int(np.argmin(np.abs(up)))]
    a = np.cross(up, seed)
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    flat = (points - points.mean(axis=0)) @ np.stack([a, b]).T
    _, eigvecs = np.linalg.eigh(flat.T @ flat)
    x = eigvecs[0, 1] * a + eigvecs[1, 1] * b  # the larger eigenvalue's vector
    if (np.mean(cameras, axis=0) - points.mean(axis=0)) @ x < 0:
        x = -x
    return np.stack([x, np.cross(up, x), up])


def normalisation(points: np.ndarray, outlier_percentile: float,
                  rotation: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Centre (world) and scale putting the points' robust box in the unit sphere (centre of the
    box, half its diagonal); the box is axis-aligned in the frame of `rotation` (world -> frame,
    default the world's), and points beyond the per-axis percentiles are dropped first."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    local = points @ R.T
    lo, hi = np.percentile(local, [outlier_percentile, 100.0 - outlier_percentile], axis=0)
    inside = local[np.all((local >= lo) & (local <= hi), axis=1)]
    lo, hi = inside.min(axis=0), inside.max(axis=0)
    return R.T @ ((lo + hi) / 2.0), float(np.linalg.norm(hi - lo) / 2.0)


def _added_frames(scene: Scene, object_id: int, extra_frames: Iterable[int], chosen: list[int],
                  survey: _Survey) -> list[int]:
    """The sketched frames the selection left out; each must be a usable frame showing the object."""
    added = sorted({int(f) for f in extra_frames} - set(chosen))
    usable = set(scene.frame_ids)
    for f in added:
        if f not in usable:
            why = scene.skipped.get(f, "the scan has no such frame")
            raise ConfigError(f"{scene.path}: a sketch on frame {f} cannot be used: {why}")
        if f not in survey.present.get(object_id, set()):
            raise ConfigError(f"{scene.path}: a sketch on frame {f} cannot be used: object {object_id} "
                              "is not visible in that frame")
    return added


def no_such_object(scene: Scene, object_id: int, present: Iterable[int]) -> ConfigError:
    """The error for an object id no instance image shows, listing those that some image does."""
    ids = ", ".join(str(i) for i in sorted(present)) or "none"
    return ConfigError(f"{scene.path}: no object {object_id}: it does not exist in the instance images "
                       f"(objects: {ids}; `o2recon objects` lists them)")


def require_object(scene: Scene, object_id: int) -> None:
    """Raise `no_such_object` unless some instance image shows `object_id`: checked before anything
    else needs the object, so that a mistyped id is not blamed on something else (no ground truth, a
    sketch folder). Stops at the first frame showing it; only a missing object costs a whole pass."""
    present: set[int] = set()
    for fid in scene.frame_ids:
        ids = np.unique(scene.instance(fid))
        if int(object_id) in ids:
            return
        present.update(int(i) for i in ids if i > 0)
    raise no_such_object(scene, object_id, present)


def load_object_views(scene: Scene, object_id: int, selection: ObjectSelection | None = None,
                      on_progress: ProgressFn | None = None, extra_frames: Iterable[int] = (),
                      up: np.ndarray | None = None) -> ObjectViews:
    """The object's selected frames on the depth grid, with masks and its normalisation in the
    canonical object frame. The scan's up is estimated (`scan/up.py`) unless `up` gives it.

    `extra_frames` (the frames the user sketched) join the selection wherever the object is
    visible; `info["added_for_sketches"]` lists those the selection had left out, and
    `info["selection_rule"]` which rule chose the frames (`FrameRule.to_json`).
    """
    selection = selection or ObjectSelection()
    object_id = int(object_id)
    survey = _survey(scene, selection, only=object_id, on_progress=on_progress)
    if object_id not in survey.present:
        raise no_such_object(scene, object_id, survey.present)
    rule = frame_rule(scene, survey.frame_pixels.get(object_id, {}), selection)
    if rule.rule is None:
        relative = (f", nor >= {selection.relative_fraction:g} of its largest area in {selection.relative_min_frames} "
                    "(selection.relative_*)" if selection.relative else "")
        raise ConfigError(
            f"{scene.path}: object {object_id} covers >= {rule.min_px} px in only {rule.release_frames} frame(s); "
            f"{rule.min_frames} are needed (--min-pixels / --min-frames, selection.min_pixels_at_full_res / "
            f"min_frames){relative}")
    chosen = _chosen_frames(scene, rule.frames, selection)
    added = _added_frames(scene, object_id, extra_frames, chosen, survey)
    frame_ids = sorted(chosen + added)

    K = scene.depth_intrinsics
    colors = np.zeros((len(frame_ids), K.height, K.width, 3), np.uint8)
    depths = np.zeros((len(frame_ids), K.height, K.width), np.float32)
    masks = np.zeros((len(frame_ids), K.height, K.width), bool)
    points = []
    dropped, jump = 0, selection.edge_jump
    for i, fid in enumerate(frame_ids):
        frame = scene.rgbd(fid)
        masks[i] = clean_mask(frame.instance == object_id, selection.kernel)
        # flying pixels at depth jumps (and background beside them) are no surface: invalid
        colors[i], depths[i] = frame.color, drop_depth_edges(frame.depth, jump)
        dropped += int((masks[i] & (frame.depth > 0) & (depths[i] == 0)).sum())
        points.append(backproject_depth(depths[i], K, frame.pose, masks[i])[0])
    cloud = np.concatenate(points)
    if len(cloud) < 8:
        raise O2ReconError(f"{scene.path}: object {object_id} has almost no valid depth inside its masks "
                           f"({len(cloud)} points); it cannot be normalised")
    gravity = estimate_up(scene, up)
    poses = np.stack([scene.poses[f] for f in frame_ids])
    rotation = canonical_rotation(cloud, gravity.up, poses[:, :3, 3])
    center, scale = normalisation(cloud, selection.outlier_percentile, rotation)
    if not scale > 0:
        raise O2ReconError(f"{scene.path}: object {object_id}'s depth points are all at one place; cannot normalise")
    return ObjectViews(
        object_id=object_id, label=_label_of(scene, survey.label_votes.get(object_id)),
        scene_path=str(scene.path), frame_ids=frame_ids, intrinsics=K,
        poses=poses, colors=colors, depths=depths,
        visible_masks=masks, updated_masks=masks.copy(), center=center, scale=scale, rotation=rotation,
        seen_through=gather_seen_through(scene.frame_ids, depth_reader(scene, jump), scene.poses, K),
        info={"stage": "objects", "candidate_frames": len(rule.frames), "flying_depth_px": dropped,
              "selection": selection.to_json(), "selection_rule": rule.to_json(), "added_for_sketches": added,
              "up": gravity.to_json()["up"], "floor": gravity.floor, "up_estimate": gravity.to_json()})


def objects_table(summaries: list[ObjectSummary]) -> str:
    """A readable table of `list_objects`' result for the terminal."""
    rows = [("id", "label", "frames", "visible px", "occlusion", "rule", "sketch on")]
    for s in summaries:
        rows.append((str(s.id), s.label, str(s.frames), str(s.visible_px),
                     "-" if s.occlusion is None else f"{100 * s.occlusion:.0f}%", s.rule or "-",
                     " ".join(map(str, s.suggested_sketch_frames)) or "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) if i in (1, 6) else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
                     for r in rows)
