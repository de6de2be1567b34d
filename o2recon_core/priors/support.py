"""Support: an object that stands on the floor reaches it, on every side of its centre.

The earlier "standing" depth fill took the contact from the sketch, so a sketch spilling below
the base moved it 3-4 cm per pixel of spill. Here nothing comes from the sketch: the floor is the
scene's (`views.info["floor"]` where the scan's up and floor were estimated, else the lowest
dense height of the views' depth, `inpaint.floor.estimate_floor`, in a z-up world), and the
prior is a soft term on the field in space nobody saw:

- *contact*: candidate points just above the floor, under the object's horizontal footprint,
  that the views do not show empty (seen through, or seen to be the floor outside the object's
  masks: `observations.evidence`), fall into the four quadrants about the object's centre (a body at
  rest on the floor has support around its centre of mass); in each quadrant that has any, the
  field's minimum SDF is pushed to <= 0, so some part reaches the floor there. Visible floor
  (between a chair's visible legs) holds no candidate, so the term never fills it.
- *below*: nothing of the object lies under the floor (SDF >= the depth below it).

Standing is decided from what the views say, not from the sketch's outline: an object whose
visible bottom is within `max_gap_m` of the floor stands on it; one whose visible bottom is
higher stands only if its updated masks reach the floor line under it, that is if at least
`MIN_FLOOR_CLAIMED` of its visible footprint at floor level projects inside the masks more often
than outside and is nowhere seen empty. That is the case of a cabinet or a bookshelf whose lower
part hides behind a sofa (the sketch covers it down to the floor), and not of a wall cabinet or a
monitor on a desk (the floor under them is seen, or lies outside their masks): no prior there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.priors.observations import evidence, horizontal_basis, up_vector, visible_cloud
from o2recon_core.views import ObjectViews

#: Height of the contact candidates above the floor, and the depths of the below-floor points (m).
CONTACT_HEIGHT_M = 0.015
BELOW_DEPTHS_M = (0.02, 0.05)
#: Share of the visible footprint at floor level the masks must claim for an object whose visible
#: bottom is high above the floor to stand on it (measured: 0.55-0.98 for the generated
#: cabinets, bookshelves and chairs hidden down to the floor).
MIN_FLOOR_CLAIMED = 0.25


@dataclass
class SupportPrior:
    """World-frame candidate points and what the trainer needs of them."""

    floor: float  # height along up (metres)
    floor_source: str  # "views.info" or "estimated"
    gap_m: float  # the visible bottom's height above the floor
    standing: str  # why it stands: "visible bottom near the floor" or "masks reach the floor"
    floor_claimed: float | None  # share of the visible footprint at floor level the masks claim (high bottoms)
    contact: np.ndarray  # (C, 3) world points just above the floor, not seen empty
    quadrant: np.ndarray  # (C,) int 0..3
    below: np.ndarray  # (B, 3) world points under the floor
    below_depth: np.ndarray  # (B,) metres under the floor

    def to_json(self) -> dict:
        return {"floor_m": round(self.floor, 4), "floor_source": self.floor_source, "gap_m": round(self.gap_m, 4),
                "standing": self.standing,
                "floor_claimed": None if self.floor_claimed is None else round(self.floor_claimed, 3),
                "contact_points": int(len(self.contact)),
                "quadrants": sorted(int(q) for q in np.unique(self.quadrant))}


def floor_height(views: ObjectViews) -> tuple[float | None, str]:
    """The floor's height along up and where it came from (None: no floor known)."""
    if views.info.get("floor") is not None:
        return float(views.info["floor"]), "views.info"
    if np.allclose(up_vector(views), (0.0, 0.0, 1.0)):
        from o2recon_core.inpaint.floor import estimate_floor

        floor = estimate_floor(views)
        return floor, "estimated"
    return None, "none"


def canonical_floor(views: ObjectViews) -> float | None:
    """The floor's height along up in the canonical frame (metres about ``views.center``), where
    the templates stand their bottoms; None where no floor is known (`floor_height`)."""
    floor, _ = floor_height(views)
    return None if floor is None else float(floor - np.asarray(views.center) @ views.up)


def build_support(views: ObjectViews, radius_norm: float, max_gap_m: float = 0.35, cell_m: float = 0.02,
                  seed: int = 0) -> tuple[SupportPrior | None, str]:
    """The support prior's points for `views` (already normalised to the bounding sphere, whose
    sphere of `radius_norm` the field fills), or None and why not."""
    floor, source = floor_height(views)
    if floor is None:
        return None, "no floor found in the views"
    points, _ = visible_cloud(views, 30_000, seed)
    if len(points) == 0:
        return None, "no visible depth"
    up = up_vector(views)
    gap = float((points @ up).min() - floor)
    if gap < -0.05:
        return None, f"the visible bottom is {-gap:.2f} m below the floor estimate: the floor is not this object's"
    e1, e2 = horizontal_basis(up)
    a, b = points @ e1, points @ e2
    center = np.asarray(views.center, dtype=np.float64)
    # the footprint: the visible points' horizontal box, grown to the bounding sphere's disc at floor level
    reach = np.sqrt(max((radius_norm * views.scale) ** 2 - (center @ up - floor) ** 2, 0.0))
    ca, cb = center @ e1, center @ e2
    lo = np.minimum([a.min(), b.min()], [ca - reach, cb - reach])
    hi = np.maximum([a.max(), b.max()], [ca + reach, cb + reach])
    ga, gb = np.meshgrid(np.arange(lo[0], hi[0], cell_m), np.arange(lo[1], hi[1], cell_m), indexing="ij")
    ga, gb = ga.ravel(), gb.ravel()

    def at(height: float) -> np.ndarray:
        return ga[:, None] * e1 + gb[:, None] * e2 + height * up

    contact = at(floor + CONTACT_HEIGHT_M)
    inside = np.linalg.norm((contact - center) / views.scale, axis=1) < 0.98 * radius_norm
    contact = contact[inside]
    ev = evidence(views, contact)
    standing, claimed = "visible bottom near the floor", None
    if gap > max_gap_m:
        # the share of the visible box at floor level that the masks claim
        box = ((ga[inside] >= a.min()) & (ga[inside] <= a.max()) & (gb[inside] >= b.min()) & (gb[inside] <= b.max()))
        claimed = float(ev.claimed[box].mean()) if box.any() else 0.0
        if claimed < MIN_FLOOR_CLAIMED:
            return None, (f"the visible bottom is {gap:.2f} m above the floor (more than {max_gap_m} m) and the masks "
                          f"claim {claimed:.0%} of its footprint there (under {MIN_FLOOR_CLAIMED:.0%}): not standing")
        standing = "masks reach the floor"
    contact = contact[~ev.empty]
    if len(contact) == 0:
        return None, "the floor under the object is seen empty everywhere or lies outside the field's sphere"
    rel = contact - center
    quadrant = (rel @ e1 > 0).astype(int) + 2 * (rel @ e2 > 0).astype(int)
    below = np.concatenate([at(floor - d) for d in BELOW_DEPTHS_M])
    below_depth = np.repeat(BELOW_DEPTHS_M, len(ga))
    keep = np.linalg.norm((below - center) / views.scale, axis=1) < radius_norm
    return SupportPrior(floor, source, gap, standing, claimed, contact, quadrant, below[keep], below_depth[keep]), "on"

