"""Planes: the object's visible faces, continued into its hidden pixels as depth and normal targets.

In the hidden part the field learns only silhouettes, and the visual hull of cameras on one side
of an object is a bulge. The paper fills that gap with a learned normal estimator on the
in-painted images; here the evidence is the visible surface itself (ManhattanSDF's planar
regions, normal clustering for Manhattan scenes): a cabinet's front seen at the top is the same
plane at the bottom, behind the sofa.

*Detection* (`detect_planes`) works in the object's canonical frame (``views.rotation``, metres
about ``views.center``) on the visible masks' depth: per point a normal from its nearest
neighbours (PCA), then greedy RANSAC: the plane through a random point along its normal with the
most points within `tolerance_m` whose normals agree within `angle_deg`, refitted by least
squares, cut to its largest connected patch on a grid in the plane, removed, repeated. Each
plane gets its *support* (share of the visible points), *area*, *bend* (the sag over its own
half-extent of a quadric fitted to its points: a patch of a sphere that passes as a plane within
the tolerance bends by about that much, a flat face by the sensor's noise) and a *confidence* =
flatness x min(1, area / `ref_area_m2`).

*Targets* (`hidden_targets`): per training view, the hidden pixels (updated mask minus visible
mask) whose ray meets a confident plane where that plane continues its face:
- the hit lies within the plane's visible extent grown by `grow` times its size on each side;
- it lies behind the depth the sensor measured at that pixel (the occluder stands in front);
- the views' updated masks claim it and no frame saw it empty (`observations.evidence`, and the
  scan's seen-through frames where the views carry them);
- in the image it is connected, through hidden pixels that hit the same plane, to pixels where
  the view sees the face itself.
The first such plane along the ray wins; its hit becomes a z-depth target, its normal (facing the
camera) a normal target, weighted by the plane's confidence.

A face of a solid has the object behind it. A plane is *continued* only if, behind its hits
(`BACKING_DEPTHS_M` along the inward normal), at most `max_unbacked` of them are seen empty (by
two of the scan's frames, or two of the views where the views carry no scan evidence): a
chair's backrest, continued down, would stand in front of the open space under the seat that
the side views see through; a cabinet's front has its drawers behind it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from o2recon_core.camera import backproject_depth, camera_rays, ray_z_scale
from o2recon_core.priors.observations import evidence
from o2recon_core.views import ObjectViews

#: Visible points the detector works on (a fixed random subset), and neighbours per normal.
MAX_POINTS = 30_000
NORMAL_NEIGHBOURS = 16
#: RANSAC hypotheses per plane.
TRIALS = 300
#: Smallest grazing cosine between a ray and a plane for the ray's hit to count.
MIN_RAY_COS = 0.15
#: Depths behind a continued face that must not be seen empty (metres), and hits probed per plane.
BACKING_DEPTHS_M = (0.05, 0.1, 0.2)
BACKING_PROBES = 4000


@dataclass
class Plane:
    """``normal . x = offset`` in the canonical frame (metres about the views' centre)."""

    normal: np.ndarray  # (3,) unit
    offset: float
    axes: np.ndarray  # (2, 3) unit in-plane directions
    lo: np.ndarray  # (2,) visible extent along the axes
    hi: np.ndarray  # (2,)
    support: float
    area_m2: float
    rms_m: float
    bend_m: float
    confidence: float
    confident: bool = False
    unbacked: float | None = None  # share of its hidden hits with seen-empty space behind them
    continued: bool = False  # it gives hidden targets

    def coords(self, points: np.ndarray) -> np.ndarray:
        """In-plane coordinates (P, 2) of canonical points."""
        return points @ self.axes.T

    def to_json(self) -> dict:
        r = lambda a: [round(float(x), 4) for x in a]  # noqa: E731
        return {"normal": r(self.normal), "offset_m": round(self.offset, 4), "extent_lo_m": r(self.lo),
                "extent_hi_m": r(self.hi), "support": round(self.support, 4), "area_m2": round(self.area_m2, 4),
                "rms_m": round(self.rms_m, 4), "bend_m": round(self.bend_m, 4),
                "confidence": round(self.confidence, 4), "confident": bool(self.confident),
                "unbacked": None if self.unbacked is None else round(self.unbacked, 4),
                "continued": bool(self.continued)}


@dataclass
class PlaneSettings:
    tolerance_m: float = 0.015  # a point lies on the plane
    angle_deg: float = 20.0  # its normal agrees with the plane's
    cell_m: float = 0.03  # the in-plane grid that decides which points form one patch
    min_points: int = 300  # smallest patch kept as a plane
    min_area_m2: float = 0.04  # smallest confident plane (20 x 20 cm)
    ref_area_m2: float = 0.09  # area at which the area term saturates
    min_confidence: float = 0.6
    max_planes: int = 12
    grow: float = 1.0  # how far a face continues past its visible extent, in its own sizes
    max_unbacked: float = 0.05  # share of a plane's hits with seen-empty space behind it
    seed: int = 0


def canonical_cloud(views: ObjectViews, max_points: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    """The visible masks' depth as canonical points (P, 3), at most `max_points` (fixed subset)."""
    pts = [backproject_depth(d, views.intrinsics, pose, m)[0]
           for d, pose, m in zip(views.depths, views.poses, views.visible_masks)]
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(points) > max_points:
        points = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
    return views.to_canonical(points)


def point_normals(points: np.ndarray, k: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unoriented unit normals (P, 3): the least principal axis of each point's k neighbours."""
    k = min(k, len(points))
    _, nn = cKDTree(points).query(points, k=k)
    nbrs = points[nn] - points[nn].mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", nbrs, nbrs)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def _fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    n = vt[2]
    return n, float(n @ centroid)


def _in_plane_axes(normal: np.ndarray) -> np.ndarray:
    """Two in-plane unit axes; for a vertical plane the second is the canonical up (+z)."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    a = np.cross(helper, normal)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(normal, a)])


def _largest_patch(uv: np.ndarray, cell: float) -> np.ndarray:
    """Indices of the points in the largest 8-connected patch of occupied grid cells."""
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(int)
    grid = np.zeros(ij.max(axis=0) + 1, bool)
    grid[ij[:, 0], ij[:, 1]] = True
    labels, n = ndimage.label(grid, structure=np.ones((3, 3)))
    if n <= 1:
        return np.arange(len(uv))
    point_label = labels[ij[:, 0], ij[:, 1]]
    biggest = np.bincount(point_label)[1:].argmax() + 1
    return np.nonzero(point_label == biggest)[0]


def _bend(uv: np.ndarray, h: np.ndarray) -> float:
    """Sag over the patch's half-extent of the quadric h(u, v) fitted to the points' heights."""
    c = uv - uv.mean(axis=0)
    A = np.stack([c[:, 0] ** 2, c[:, 0] * c[:, 1], c[:, 1] ** 2, c[:, 0], c[:, 1], np.ones(len(c))], axis=1)
    coef, *_ = np.linalg.lstsq(A, h, rcond=None)
    curvature = np.abs(np.linalg.eigvalsh(np.array([[2 * coef[0], coef[1]], [coef[1], 2 * coef[2]]]))).max()
    half = 0.5 * float((c.max(axis=0) - c.min(axis=0)).max())
    return float(curvature * half ** 2 / 2.0)


def detect_planes(points: np.ndarray, settings: PlaneSettings = PlaneSettings()) -> list[Plane]:
    """The planes of a canonical point cloud (P, 3), largest first, each with its confidence."""
    s = settings
    if len(points) < s.min_points:
        return []
    normals = point_normals(points)
    rng = np.random.default_rng(s.seed)
    cos_min = np.cos(np.deg2rad(s.angle_deg))
    remaining = np.arange(len(points))
    planes: list[Plane] = []
    while len(planes) < s.max_planes and len(remaining) >= s.min_points:
        p, nrm = points[remaining], normals[remaining]
        seeds = rng.choice(len(p), min(TRIALS, len(p)), replace=False)
        hyp_n, hyp_d = nrm[seeds], np.einsum("ij,ij->i", nrm[seeds], p[seeds])
        counts = np.zeros(len(seeds), int)
        for start in range(0, len(seeds), 50):  # (P, 50) blocks bound the memory
            sl = slice(start, start + 50)
            on = (np.abs(p @ hyp_n[sl].T - hyp_d[sl]) < s.tolerance_m) & (np.abs(nrm @ hyp_n[sl].T) > cos_min)
            counts[sl] = on.sum(axis=0)
        best = int(counts.argmax())
        n, d = hyp_n[best], float(hyp_d[best])
        for _ in range(2):  # least-squares refits on the inliers
            inl = np.nonzero((np.abs(p @ n - d) < s.tolerance_m) & (np.abs(nrm @ n) > cos_min))[0]
            if len(inl) < 3:
                break
            n, d = _fit(p[inl])
        axes = _in_plane_axes(n)
        inl = np.nonzero((np.abs(p @ n - d) < s.tolerance_m) & (np.abs(nrm @ n) > cos_min))[0]
        if len(inl) < s.min_points:
            break
        patch = inl[_largest_patch(p[inl] @ axes.T, s.cell_m)]
        if len(patch) < s.min_points:
            # a scattered set of coplanar points is no face: take them out and look on
            remaining = np.delete(remaining, inl)
            continue
        uv, h = p[patch] @ axes.T, p[patch] @ n - d
        ij = np.unique(np.floor(uv / s.cell_m).astype(int), axis=0)
        area = len(ij) * s.cell_m ** 2
        bend = _bend(uv, h)
        flat = float(np.clip(1.0 - bend / (2.0 * s.tolerance_m), 0.0, 1.0))
        confidence = flat * min(1.0, area / s.ref_area_m2)
        planes.append(Plane(n, d, axes, uv.min(axis=0), uv.max(axis=0), len(patch) / len(points), area,
                            float(np.sqrt(np.mean(h ** 2))), bend, confidence,
                            confidence >= s.min_confidence and area >= s.min_area_m2))
        remaining = np.delete(remaining, patch)
    return planes


def planar_share(points: np.ndarray, planes: list[Plane], tolerance_m: float) -> float:
    """Share of canonical `points` within `tolerance_m` of a confident plane's visible patch (a
    plane's support counts only its largest patch; this counts every coplanar point)."""
    on = np.zeros(len(points), bool)
    for p in planes:
        if p.confident:
            uv = p.coords(points)
            on |= (np.abs(points @ p.normal - p.offset) < tolerance_m) & np.all((uv >= p.lo) & (uv <= p.hi), axis=1)
    return float(on.mean()) if len(points) else 0.0


@dataclass
class HiddenTargets:
    """Per view, the hidden pixels with a plane target: flat pixel indices (sorted), z-depth
    (metres), world unit normal facing the camera, weight (the plane's confidence), and which
    confident plane (its index among the confident ones)."""

    flat: list[np.ndarray]
    depth: list[np.ndarray]
    normal: list[np.ndarray]
    weight: list[np.ndarray]
    plane: list[np.ndarray] = field(default_factory=list)

    @property
    def count(self) -> int:
        return int(sum(len(f) for f in self.flat))

    def lookup(self, i: int, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth (R,), normal (R, 3) and weight (R,) of view `i`'s pixels `flat`; weight 0 where none."""
        keys, r = self.flat[i], len(flat)
        if len(keys) == 0:
            return np.zeros(r), np.zeros((r, 3)), np.zeros(r)
        pos = np.clip(np.searchsorted(keys, flat), 0, len(keys) - 1)
        hit = keys[pos] == flat
        depth = np.where(hit, self.depth[i][pos], 0.0)
        normal = np.where(hit[:, None], self.normal[i][pos], 0.0)
        weight = np.where(hit, self.weight[i][pos], 0.0)
        return depth, normal, weight


def _face_pixels(views: ObjectViews, i: int, plane: Plane, tolerance: float) -> np.ndarray:
    """(H, W) bool: view `i`'s visible pixels whose depth lies on `plane` within its visible extent."""
    h, w = views.depths.shape[1:]
    pts, pix = backproject_depth(views.depths[i], views.intrinsics, views.poses[i], views.visible_masks[i])
    out = np.zeros((h, w), bool)
    if len(pts) == 0:
        return out
    c = views.to_canonical(pts)
    uv = plane.coords(c)
    on = ((np.abs(c @ plane.normal - plane.offset) < tolerance)
          & np.all((uv >= plane.lo - tolerance) & (uv <= plane.hi + tolerance), axis=1))
    out[pix[on, 0], pix[on, 1]] = True
    return out


def hidden_targets(views: ObjectViews, planes: list[Plane], settings: PlaneSettings = PlaneSettings(),
                   margin_m: float = 0.03) -> HiddenTargets:
    """The confident planes continued into every view's hidden pixels (see the module's doc)."""
    R = np.asarray(views.rotation)
    confident = [p for p in planes if p.confident]
    h, w = views.depths.shape[1:]
    out = HiddenTargets([], [], [], [], [])
    for i in range(len(views)):
        hidden = views.updated_masks[i] & ~views.visible_masks[i]
        flat = np.flatnonzero(hidden)
        best_t = np.full(len(flat), np.inf)
        best_j = np.full(len(flat), -1)
        if confident and len(flat):
            vv, uu = np.divmod(flat, w)
            origins, dirs = camera_rays(views.intrinsics, views.poses[i], uu, vv)
            o_c, d_c = (origins - views.center) @ R.T, dirs @ R.T
            zs = ray_z_scale(dirs, views.poses[i])
            sensor = views.depths[i].reshape(-1)[flat].astype(np.float64)
            sensor = np.where(np.isfinite(sensor), sensor, 0.0)
            for j, plane in enumerate(confident):
                cos = d_c @ plane.normal
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = (plane.offset - o_c @ plane.normal) / cos
                ok = (np.abs(cos) > MIN_RAY_COS) & (t > 0) & np.isfinite(t)
                hit = o_c + np.where(ok, t, 0.0)[:, None] * d_c
                uv = plane.coords(hit)
                size = plane.hi - plane.lo
                ok &= np.all((uv >= plane.lo - settings.grow * size) & (uv <= plane.hi + settings.grow * size), axis=1)
                ok &= (sensor <= 0) | (t * zs >= sensor - margin_m)  # behind what the sensor saw there
                cand = np.nonzero(ok & (t < best_t))[0]
                if len(cand) == 0:
                    continue
                world = hit[cand] @ R + views.center
                ev = evidence(views, world, margin_m)
                allowed = ev.claimed.copy()
                if views.seen_through is not None:
                    allowed &= ~views.seen_through.empty(world, margin_m)
                # connected in the image to where this view sees the face itself
                region = _face_pixels(views, i, plane, settings.tolerance_m)
                face = region.copy()
                region.reshape(-1)[flat[cand[allowed]]] = True
                n_lab, labels = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
                touching = np.unique(labels[face])
                keep_label = np.zeros(n_lab, bool)
                keep_label[touching[touching > 0]] = True
                good = cand[allowed]
                good = good[keep_label[labels.reshape(-1)[flat[good]]]]
                best_t[good], best_j[good] = t[good], j
            sel = np.nonzero(best_j >= 0)[0]
            normals = np.stack([confident[j].normal for j in best_j[sel]]) @ R if len(sel) else np.zeros((0, 3))
            normals = np.where((np.einsum("ij,ij->i", normals, dirs[sel]) > 0)[:, None], -normals, normals)
            out.flat.append(flat[sel])
            out.depth.append((best_t[sel] * zs[sel]).astype(np.float32))
            out.normal.append(normals.astype(np.float32))
            out.weight.append(np.array([confident[j].confidence for j in best_j[sel]], np.float32))
            out.plane.append(best_j[sel])
        else:
            for lst in (out.flat, out.plane):
                lst.append(np.zeros(0, np.int64))
            out.depth.append(np.zeros(0, np.float32))
            out.normal.append(np.zeros((0, 3), np.float32))
            out.weight.append(np.zeros(0, np.float32))
    return _keep_backed(views, confident, out, settings, margin_m)


def target_points(views: ObjectViews, targets: HiddenTargets, i: int) -> np.ndarray:
    """World points (T, 3) of view `i`'s targets."""
    vv, uu = np.divmod(targets.flat[i], views.intrinsics.width)
    origins, dirs = camera_rays(views.intrinsics, views.poses[i], uu, vv)
    return origins + dirs * (targets.depth[i] / ray_z_scale(dirs, views.poses[i]))[:, None]


def _keep_backed(views: ObjectViews, confident: list[Plane], targets: HiddenTargets, settings: PlaneSettings,
                 margin_m: float) -> HiddenTargets:
    """Drop the targets of planes whose hits have seen-empty space behind them (a face of a solid
    has the object behind it); record each plane's share and whether it is continued."""
    rng = np.random.default_rng(settings.seed)
    points = [target_points(views, targets, i) for i in range(len(views))]
    allp, alln, allj = (np.concatenate(a) if a else np.zeros(0) for a in
                        (points, targets.normal, targets.plane))
    for j, plane in enumerate(confident):
        mine = np.nonzero(allj == j)[0]
        if len(mine) == 0:
            plane.unbacked, plane.continued = None, False
            continue
        probe = mine[rng.choice(len(mine), min(BACKING_PROBES, len(mine)), replace=False)]
        empty = np.zeros(len(probe), bool)
        for depth in BACKING_DEPTHS_M:
            behind = allp[probe] - alln[probe] * depth  # the normals face the cameras: inward is -n
            if views.seen_through is not None:
                empty |= views.seen_through.empty(behind, margin_m)
            else:
                empty |= evidence(views, behind, margin_m).empty
        plane.unbacked = float(empty.mean())
        plane.continued = plane.unbacked <= settings.max_unbacked
    keep_plane = np.array([p.continued for p in confident], bool)
    for i in range(len(views)):
        keep = keep_plane[targets.plane[i]] if len(targets.plane[i]) else np.zeros(0, bool)
        for name in ("flat", "depth", "normal", "weight", "plane"):
            getattr(targets, name)[i] = getattr(targets, name)[i][keep]
    return targets
