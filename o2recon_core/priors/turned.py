"""A turned solid: where the seen part of an object is round about a vertical axis (a pouf, a
round ottoman, a lamp's turned base, a pedestal table), the hidden part is the seen profile
turned round that axis.

Behind a table's corner, a pouf shows the arc of its side that faces the cameras and its top;
silhouettes from one side make the far side a bulge, and the solid box does not fit (its normals
are not axis-aligned). Decided per object from the evidence, not its label, in the canonical
frame (z up, metres about ``views.center``), and only when no box-made template was confident:

- *the axis*: one circle centre for every height (`_axis`): the side points' (normals within
  `SIDE_NZ` of horizontal) x^2 + y^2 = 2 a x + 2 b y + c_k, a linear least-squares fit with one
  c_k per `BIN_M` height bin (a pouf bulges: its radius changes with height, its axis does not),
  refitted on the points within `tolerance_m` of it.
- *the profile*: per height bin, the radius is the side points' median distance from the axis
  (a bin of the top, where the side rolls over, the `TOP_PERCENTILE` of every point's), bins
  without enough points interpolated from their neighbours, the bottom on the floor
  (`support.floor_height`) where it reached within `FLOOR_REACH_M` of it, or grown down
  towards it while the masks claim the slab below (`_grown_bottom`: a pouf's rolled-in bottom).
- *tests* (the solid box's thresholds, `BoxSettings`, but `priors.turned_min_on_faces`): the
  seen arc about the axis at least `MIN_ARC_DEG` (a flat face fits a huge circle over a narrow
  arc) and the radius in `RADIUS_RANGE_M`; `on_faces`, the share of the fused visible surface
  within `tolerance_m` of the solid's skin (a profile free at every height fits a box seen
  across its corner to 0.65, a round pouf to 0.96 or more); `silhouette_iou`; `seen_empty`,
  the share of its inside the views or the scan's frames saw through. Confidence = on_faces x silhouette_iou.
- *targets and extraction*: as the box's (`solid_box.solid_targets`, `extract.solid_sdf`): its
  signed distance in unseen space; at extraction it stands in for the field's and the fused
  depth is blended over it where it was seen.

A solid whose section is not round (an oval pouf, a sculpted vase) fails the faces' test and
gets none: the field and the other priors make its hidden part as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.priors.box_parts import Silhouettes, inside_points
from o2recon_core.priors.solid_box import INSIDE_CELL_M, MIN_POINTS, BoxSettings, grow_face, hulls_iou, seen_empty
from o2recon_core.priors.support import canonical_floor
from o2recon_core.views import ObjectViews

#: Side points: normals within this |z| of horizontal.
SIDE_NZ = 0.7
#: The profile's height bins (metres), at most `MAX_BINS` of them (taller solids: coarser bins).
BIN_M = 0.01
MAX_BINS = 64
#: A bin's radius needs this many points; a top bin's is this percentile of its points' radii.
MIN_BIN_POINTS = 12
#: A height bin with fewer than this share of the median bin's points is stray points, not the solid.
DENSE_SHARE = 0.2
TOP_PERCENTILE = 90.0
#: The seen arc about the axis, in `ARC_STEP_DEG` sectors each holding at least `MIN_BIN_POINTS`.
MIN_ARC_DEG = 120.0
ARC_STEP_DEG = 10.0
#: The radii a turned piece of furniture has (metres).
RADIUS_RANGE_M = (0.03, 0.8)
#: A bottom this close above the floor stands on it (metres); one further up grows down while the
#: masks claim the square inside the lowest seen ring, this high (`_grown_bottom`).
FLOOR_REACH_M = 0.05
BOTTOM_RING_M = 0.03
#: Points per ring of the silhouettes' slabs.
RING_POINTS = 16


@dataclass
class Turned:
    """A solid of revolution about a vertical axis at `centre` (canonical x, y): radius `r[k]` at
    height `z[k]` (canonical metres), and how well the evidence fits it."""

    centre: np.ndarray  # (2,)
    z: np.ndarray  # (K,) ascending
    r: np.ndarray  # (K,)
    arc_deg: float
    on_faces: float
    silhouette_iou: float
    seen_empty: float
    confident: bool

    #: Canonical axes (the `solid_box.Solid` protocol): the solid has no faces that are lower bounds.
    axes = np.eye(3)
    open_faces = (False,) * 6

    @property
    def confidence(self) -> float:
        return self.on_faces * self.silhouette_iou

    @property
    def lo(self) -> np.ndarray:
        m = float(self.r.max())
        return np.array([self.centre[0] - m, self.centre[1] - m, self.z[0]])

    @property
    def hi(self) -> np.ndarray:
        m = float(self.r.max())
        return np.array([self.centre[0] + m, self.centre[1] + m, self.z[-1]])

    def sdf(self, canonical: np.ndarray) -> np.ndarray:
        """Signed distance (P,) in metres of canonical points (P, 3) to the solid: in the (radius,
        height) half-plane, the distance to its profile's outline (base, side, top), negative
        inside."""
        p = np.asarray(canonical, dtype=np.float64)
        q = np.stack([np.linalg.norm(p[:, :2] - self.centre, axis=1), p[:, 2]], axis=1)
        outline = np.concatenate([[[0.0, self.z[0]]], np.stack([self.r, self.z], axis=1), [[0.0, self.z[-1]]]])
        dist = np.full(len(q), np.inf)
        for a, b in zip(outline[:-1], outline[1:]):
            ab = b - a
            t = np.clip(((q - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            dist = np.minimum(dist, np.linalg.norm(q - (a + t[:, None] * ab), axis=1))
        inside = (q[:, 1] >= self.z[0]) & (q[:, 1] <= self.z[-1]) & (q[:, 0] <= np.interp(q[:, 1], self.z, self.r))
        return np.where(inside, -dist, dist)

    def slabs(self) -> np.ndarray:
        """Canonical points (S * 2 * RING_POINTS, 3): per slab between two profile heights, its two
        rings, each slab one convex piece (`solid_box.hulls_iou` with that group size)."""
        angles = np.linspace(0.0, 2 * np.pi, RING_POINTS, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        out = []
        for k in range(len(self.z) - 1):
            for j in (k, k + 1):
                out.append(np.concatenate([self.centre + self.r[j] * ring, np.full((RING_POINTS, 1), self.z[j])],
                                          axis=1))
        return np.concatenate(out)

    @classmethod
    def from_json(cls, entry: dict) -> "Turned":
        """The solid `to_json` wrote (under `turned` in `WORK/priors/priors.json`)."""
        profile = np.asarray(entry["profile_m"], dtype=np.float64)
        return cls(np.asarray(entry["centre_m"], dtype=np.float64), profile[:, 1], profile[:, 0],
                   float(entry["arc_deg"]), float(entry["on_faces"]), float(entry["silhouette_iou"]),
                   float(entry["seen_empty"]), bool(entry["confident"]))

    def to_json(self) -> dict:
        return {"centre_m": np.round(self.centre, 4).tolist(),
                "profile_m": np.round(np.stack([self.r, self.z], axis=1), 4).tolist(),
                "size_m": np.round(self.hi - self.lo, 4).tolist(), "arc_deg": round(self.arc_deg, 1),
                "on_faces": round(self.on_faces, 4), "silhouette_iou": round(self.silhouette_iou, 4),
                "seen_empty": round(self.seen_empty, 4), "confidence": round(self.confidence, 4),
                "confident": bool(self.confident)}


def _axis(side: np.ndarray, bins: np.ndarray, count: int, tolerance: float) -> np.ndarray | None:
    """The circle centre (2,) shared by every height bin (see the module doc), or None where the
    side points do not pin one."""
    keep = np.ones(len(side), bool)
    centre = None
    for _ in range(3):
        x, y, b = side[keep, 0], side[keep, 1], bins[keep]
        if len(x) < MIN_POINTS:
            return None
        design = np.zeros((len(x), 2 + count))
        design[:, 0], design[:, 1] = 2 * x, 2 * y
        design[np.arange(len(x)), 2 + b] = 1.0
        solution, *_ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
        centre = solution[:2]
        rho = np.linalg.norm(side[:, :2] - centre, axis=1)
        radius = np.full(count, np.nan)
        for k in np.unique(b):
            radius[k] = np.median(rho[keep & (bins == k)])
        keep = np.abs(rho - radius[bins]) <= tolerance
        keep &= np.isfinite(radius[bins])
    return centre


def _bins(z: np.ndarray, lo: float, hi: float, count: int) -> np.ndarray:
    """Each height's bin of `count` equal ones over [lo, hi] (those outside: the end bins)."""
    return np.clip(((z - lo) / (hi - lo) * count).astype(int), 0, count - 1)


def _profile(u: np.ndarray, side: np.ndarray, centre: np.ndarray, lo: float, hi: float, count: int
             ) -> tuple[np.ndarray, np.ndarray] | None:
    """(z, r): the profile's heights and radii from `lo` to `hi` in `count` bins (see the module
    doc), or None where fewer than two bins hold enough points."""
    edges = np.linspace(lo, hi, count + 1)
    rho = np.linalg.norm(u[:, :2] - centre, axis=1)
    bins = _bins(u[:, 2], lo, hi, count)
    radius = np.full(count, np.nan)
    for k in range(count):
        in_bin = bins == k
        sided = in_bin & side
        if sided.sum() >= MIN_BIN_POINTS:
            radius[k] = np.median(rho[sided])
        elif in_bin.sum() >= MIN_BIN_POINTS:
            radius[k] = np.percentile(rho[in_bin], TOP_PERCENTILE)
    found = np.isfinite(radius)
    if found.sum() < 2:
        return None
    centres = (edges[:-1] + edges[1:]) / 2
    radius = np.interp(centres, centres[found], radius[found])
    smooth = np.array([np.median(radius[max(0, k - 1):k + 2]) for k in range(count)])
    return np.concatenate([[lo], centres, [hi]]), np.concatenate([[smooth[0]], smooth, [smooth[-1]]])


def _bin_count(lo: float, hi: float) -> int:
    """The profile's height bins over [lo, hi]: `BIN_M` each, 2 to `MAX_BINS` of them."""
    return int(min(MAX_BINS, max(2, np.ceil((hi - lo) / BIN_M))))


def _grown_bottom(views: ObjectViews, side: np.ndarray, centre: np.ndarray, lo: float, floor: float) -> float:
    """The solid's bottom where the seen side ends at `lo` more than `FLOOR_REACH_M` above the
    `floor`: grown down (`solid_box.grow_face`) while the masks claim the square inscribed in the
    lowest seen ring (the side points' median radius within `BOTTOM_RING_M` above `lo`), on the
    floor where it comes within `FLOOR_REACH_M` of it. A pouf's bottom rolls in under its bulge
    and no camera above sees it: seed 48's seen side ended 9 cm above the floor."""
    low = side[side[:, 2] <= lo + BOTTOM_RING_M]
    half = float(np.median(np.linalg.norm(low[:, :2] - centre, axis=1))) / np.sqrt(2.0) if len(low) else 0.0
    box_lo = np.array([centre[0] - half, centre[1] - half, lo])
    box_hi = np.array([centre[0] + half, centre[1] + half, lo + BOTTOM_RING_M])
    lo -= grow_face(views, np.eye(3), box_lo, box_hi, 2, -1, lo - floor)
    return floor if lo - floor <= FLOOR_REACH_M else lo


def _arc_deg(side: np.ndarray, centre: np.ndarray) -> float:
    """The seen arc about the axis: `ARC_STEP_DEG` times the sectors with enough side points."""
    angles = np.degrees(np.arctan2(side[:, 1] - centre[1], side[:, 0] - centre[0])) % 360.0
    counts = np.bincount((angles // ARC_STEP_DEG).astype(int), minlength=int(360 / ARC_STEP_DEG))
    return float((counts >= MIN_BIN_POINTS).sum() * ARC_STEP_DEG)


def _height_range(z: np.ndarray) -> tuple[float, float] | None:
    """(lo, hi): the longest run of `BIN_M` height bins (gaps of one bin bridged) that each hold
    at least `DENSE_SHARE` of the median bin's points, or None where none does: stray points
    (flying pixels at an occluder's edge) above or below the solid are sparse."""
    edges = np.arange(float(z.min()), float(z.max()) + BIN_M, BIN_M)
    if len(edges) < 3:
        return None
    counts = np.histogram(z, bins=edges)[0]
    dense = counts >= max(MIN_BIN_POINTS, DENSE_SHARE * float(np.median(counts[counts > 0])))
    dense[1:-1] |= dense[:-2] & dense[2:]  # bridge single-bin gaps
    best, start = (0, 0), None
    for k, on in enumerate(np.append(dense, False)):
        if on and start is None:
            start = k
        elif not on and start is not None:
            best, start = max(best, (k - start, start)), None
    length, first = best
    return (float(edges[first]), float(edges[first + length])) if length >= 2 else None


def fit_turned(views: ObjectViews, surface: np.ndarray, normals: np.ndarray, settings: BoxSettings) -> Turned | None:
    """The turned solid the evidence supports (see the module doc) for the fused visible `surface`
    (canonical points) and its `normals` (`axes.fused_normals`), or None with too little surface
    or no axis."""
    if len(surface) < MIN_POINTS or len(normals) != len(surface):
        return None
    u = np.asarray(surface, dtype=np.float64)
    heights = _height_range(u[:, 2])
    if heights is None:
        return None
    lo, hi = heights
    body = (u[:, 2] >= lo) & (u[:, 2] <= hi)
    floor_u = canonical_floor(views)
    if floor_u is not None and lo - floor_u <= FLOOR_REACH_M:
        lo = floor_u
    sided = body & (np.abs(normals[:, 2]) < SIDE_NZ)
    side = u[sided]
    count = _bin_count(lo, hi)
    centre = _axis(side, _bins(side[:, 2], lo, hi, count), count, settings.tolerance_m)
    if centre is None:
        return None
    if floor_u is not None and lo - floor_u > FLOOR_REACH_M:
        lo = _grown_bottom(views, side, centre, lo, floor_u)
        count = _bin_count(lo, hi)
    profile = _profile(u[body], sided[body], centre, lo, hi, count)
    if profile is None:
        return None
    z, r = profile
    turned = Turned(centre, z, r, _arc_deg(side, centre), 0.0, 0.0, 0.0, False)
    turned.on_faces = float((np.abs(turned.sdf(u)) <= settings.tolerance_m).mean())
    silhouettes = Silhouettes(views, np.eye(3))
    turned.silhouette_iou = hulls_iou(views.poses, silhouettes.K, silhouettes.masks,
                                      views.canonical_to_world(turned.slabs()), group=2 * RING_POINTS)
    margin = settings.tolerance_m / 2
    inner = Turned(centre, z[1:-1], np.maximum(r[1:-1] - margin, 0.0), 0.0, 0.0, 0.0, 0.0, False)
    grid = inside_points(np.stack([turned.lo, turned.hi])[None], margin, INSIDE_CELL_M)
    grid = grid[inner.sdf(grid) < 0]
    if len(grid):
        turned.seen_empty = float(seen_empty(views, views.canonical_to_world(grid)).mean())
    turned.confident = (turned.arc_deg >= MIN_ARC_DEG and RADIUS_RANGE_M[0] <= float(r.max()) <= RADIUS_RANGE_M[1]
                        and turned.on_faces >= settings.min_on_faces
                        and turned.silhouette_iou >= settings.min_silhouette_iou
                        and turned.seen_empty <= settings.max_seen_empty)
    return turned
