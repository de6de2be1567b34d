"""What the views say about points in space, for the priors: the fused visible points, and per
point how many frames saw that it is not the object, saw it inside the object's (updated)
masks or hid it.

The priors reason about points the sensor did not measure (a reflected half, the floor under a
hidden base), so they need the same three-way answer the fusion gives per voxel, at arbitrary
points: empty (seen through by some frame's depth), claimed by the masks, or unknown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from o2recon_core.camera import backproject_depth, project_to_pixels
from o2recon_core.views import ObjectViews

#: A frame's depth more than this behind a point means the frame saw through it; within it, the
#: frame saw the point's surface (metres).
FREE_MARGIN_M = 0.03
#: Frames that must see a point empty before it counts as empty (one could be a stray pixel).
FREE_MIN_FRAMES = 2


def up_vector(views: ObjectViews) -> np.ndarray:
    """The world's unit up: `views.info["up"]` where the scan's gravity was estimated, else z."""
    up = np.asarray(views.info.get("up", (0.0, 0.0, 1.0)), dtype=np.float64)
    return up / np.linalg.norm(up)


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to `up` (right-handed with it)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def visible_cloud(views: ObjectViews, max_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World points (P, 3) of the visible masks' depth and their colours (P, 3) in [0, 1], at most
    `max_points` of them (a fixed random subset)."""
    pts, cols = [], []
    for depth, pose, mask, color in zip(views.depths, views.poses, views.visible_masks, views.colors):
        p, pix = backproject_depth(depth, views.intrinsics, pose, mask)
        pts.append(p)
        cols.append(color[pix[:, 0], pix[:, 1]].astype(np.float64) / 255.0)
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    colors = np.concatenate(cols) if cols else np.zeros((0, 3))
    if len(points) > max_points:
        keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[keep], colors[keep]
    return points, colors


@dataclass
class Evidence:
    """Per point, over the views: frames that saw it is not the object (their depth lies beyond
    it, or on it outside the updated mask: another surface, such as the floor), frames where it
    projects inside the updated mask, and frames where it is hidden (depth in front of it)
    outside the updated mask."""

    not_object: np.ndarray  # (P,) int
    in_mask: np.ndarray  # (P,) int
    hidden_outside_mask: np.ndarray  # (P,) int

    @property
    def empty(self) -> np.ndarray:
        """Observed not to be the object: seen through, or seen to be something else."""
        return self.not_object >= FREE_MIN_FRAMES

    @property
    def outside_masks(self) -> np.ndarray:
        """The in-painted masks say "not the object" more often than "the object"."""
        return self.hidden_outside_mask > self.in_mask

    @property
    def claimed(self) -> np.ndarray:
        """The updated masks say "the object" (at least once, and more often than not) and no
        frame saw it empty."""
        return (self.in_mask > 0) & ~self.outside_masks & ~self.empty


def evidence(views: ObjectViews, points: np.ndarray, margin: float = FREE_MARGIN_M) -> Evidence:
    """What the views' depth and updated masks say about world `points` (P, 3)."""
    n = len(points)
    not_object, inside, hidden_out = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    K = views.intrinsics
    for depth, pose, mask in zip(views.depths, views.poses, views.updated_masks):
        idx, pu, pv, z = project_to_pixels(points, K, pose)
        d = depth[pv, pu]
        valid = np.isfinite(d) & (d > 0)
        m = mask[pv, pu]
        behind = d - z
        not_object[idx[valid & ((behind > margin) | (~m & (behind >= -margin)))]] += 1
        inside[idx[m]] += 1
        hidden_out[idx[valid & ~m & (behind < -margin)]] += 1
    return Evidence(not_object, inside, hidden_out)


def unseen_grid(views: ObjectViews, radius_norm: float, cells: int, seed: int = 0,
                max_visible: int = 40_000) -> np.ndarray:
    """The centres (P, 3), normalised frame, of a `cells`^3 grid over the field's bounding cube that
    lie inside its sphere and in `unseen` space (against `max_visible` visible points): where the
    axis-normals prior and the solid box may put targets."""
    ticks = (np.arange(cells) + 0.5) / cells * 2 * radius_norm - radius_norm
    grid = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 3)
    grid = grid[np.linalg.norm(grid, axis=1) < radius_norm]
    seen, _ = visible_cloud(views, max_visible, seed)
    return grid[unseen(views, views.to_world(grid), cKDTree(seen))]


def unseen(views: ObjectViews, points: np.ndarray, visible: cKDTree, margin: float = FREE_MARGIN_M) -> np.ndarray:
    """(P,) bool: world `points` no view accounts for: farther than `margin` from every visible
    point (`visible`, a tree of them), not seen empty by the views nor by the scan's frames
    (`views.seen_through`), and not outside the in-painted masks. Only there may a prior put a
    target without contradicting what was seen."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, bool)
    far = visible.query(points, distance_upper_bound=margin)[0] > margin
    ev = evidence(views, points, margin)
    out = far & ~ev.empty & ~ev.outside_masks
    if views.seen_through is not None:
        out &= ~views.seen_through.empty(points, margin)
    return out
