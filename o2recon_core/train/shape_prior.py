"""The learned shape prior as training targets: the network's occupancy, in unseen space only.

Decided per object when training starts (`shape_targets`): the evidence grid of the trainer's
views (`shape_grid.evidence_grid`) goes through the network (`shape_net`); its occupancy
(p >= 0.5) becomes a signed distance grid (normalised units, clipped to the SDF truncation).
Targets are drawn only in *unseen* voxels: the evidence's unknown channel, minus the voxels
within the SDF truncation of seen surface, inside the renderer's sphere. Seen surface and seen free space keep the
sensor's own terms alone. Each target is weighted by the network's confidence there
(|p - 0.5| * 2). The prior is off for an object with too little unseen space in its hull
(`priors.shape_prior_min_unknown`): there the sensor says enough. What was decided goes under
`shape_prior` in `WORK/priors/priors.json`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from o2recon_core.field.model import NeuSField
from o2recon_core.priors.shape_grid import CHANNELS, RESOLUTION, evidence_grid
from o2recon_core.priors.shape_net import ShapeCompletionNet, from_pretrained, weights_path
from o2recon_core.progress import Reporter
from o2recon_core.train.losses import sdf_target_loss
from o2recon_core.views import ObjectViews

SURFACE, FREE, UNKNOWN, HULL = (CHANNELS.index(c) for c in ("surface", "free", "unknown", "hull"))


def sdf_from_occupancy(occupied: np.ndarray, voxel: float, truncation: float) -> np.ndarray:
    """Signed distance (R, R, R) of an occupancy grid, negative inside, clipped to +-truncation:
    voxel centres' distance to the nearest voxel of the other kind, less half a voxel."""
    if not occupied.any():
        return np.full(occupied.shape, truncation, np.float32)
    outside = ndimage.distance_transform_edt(~occupied) - 0.5
    inside = ndimage.distance_transform_edt(occupied) - 0.5
    sdf = np.where(occupied, -inside, outside) * voxel
    return np.clip(sdf, -truncation, truncation).astype(np.float32)


def unseen_voxels(evidence: np.ndarray, radius: float, margin: int = 1) -> np.ndarray:
    """(R, R, R) bool: where the prior may set targets. Unknown voxels, more than `margin` voxels
    from seen surface (a cube), whose centre lies inside the renderer's sphere."""
    R = evidence.shape[-1]
    near_surface = ndimage.binary_dilation(evidence[SURFACE] > 0, np.ones((3, 3, 3), bool), iterations=margin)
    c = (np.arange(R) + 0.5) * (2.0 / R) - 1.0
    inside = np.sum(np.stack(np.meshgrid(c, c, c, indexing="ij")) ** 2, axis=0) < radius ** 2
    return (evidence[UNKNOWN] > 0) & ~near_surface & inside


@dataclass
class ShapeTargets:
    """The prior's grids in the field's normalised frame, and the voxels targets are drawn in."""

    sdf: torch.Tensor  # (1, 1, R, R, R) target SDF, normalised units
    confidence: torch.Tensor  # (1, 1, R, R, R) |p - 0.5| * 2
    voxels: torch.Tensor  # (V, 3) long: the unseen voxels
    truncation: float

    @property
    def resolution(self) -> int:
        return self.sdf.shape[-1]

    def sample(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`n` points uniformly in the unseen voxels, their target SDF and weight (confidence)."""
        device = self.sdf.device
        pick = torch.randint(0, len(self.voxels), (n,), device=device, generator=generator)
        jitter = torch.rand((n, 3), device=device, generator=generator)
        x = (self.voxels[pick].to(torch.float32) + jitter) * (2.0 / self.resolution) - 1.0
        grid = x[:, [2, 1, 0]].reshape(1, -1, 1, 1, 3)  # grid_sample reads (W, H, D) = (z, y, x)
        both = torch.cat([self.sdf, self.confidence], dim=1)
        values = F.grid_sample(both, grid, mode="bilinear", padding_mode="border", align_corners=False)
        target, weight = values.reshape(2, -1)
        return x, target, weight

    def loss(self, field: NeuSField, samples: int, generator: torch.Generator) -> torch.Tensor:
        x, target, weight = self.sample(samples, generator)
        return sdf_target_loss(field.sdf_only(x), target, weight, self.truncation)


def predict(model: ShapeCompletionNet, evidence: np.ndarray, device: torch.device) -> np.ndarray:
    """Occupancy probabilities (R, R, R) for one evidence grid."""
    with torch.no_grad():
        logits = model.to(device)(torch.as_tensor(evidence, dtype=torch.float32, device=device)[None])
    return torch.sigmoid(logits)[0].cpu().numpy()


def shape_targets(views: ObjectViews, setting: str, min_unknown: float, truncation: float, radius: float,
                  device: torch.device, report: dict[str, Any], reporter: Reporter,
                  model: ShapeCompletionNet | None = None, seed: int = 0) -> ShapeTargets | None:
    """Decide the prior for this object and build its targets (None when off); report either way.
    `model` overrides the weights `setting` names (tests)."""
    path = weights_path(setting)
    if model is None:
        if path is None:
            return None
        model = from_pretrained(path, device)
    evidence = evidence_grid(views, RESOLUTION, seed)
    hull = evidence[HULL] > 0
    hull_voxels = int(hull.sum())
    unknown_share = float((hull & (evidence[UNKNOWN] > 0)).sum() / max(hull_voxels, 1))
    entry: dict[str, Any] = {"weights": str(path) if path else "given", "resolution": RESOLUTION,
                             "hull_voxels": hull_voxels, "unknown_share_of_hull": round(unknown_share, 4)}
    report["shape_prior"] = entry
    if hull_voxels == 0 or unknown_share < min_unknown:
        entry["status"] = f"off: {unknown_share:.0%} of the hull is unseen (< priors.shape_prior_min_unknown)"
        reporter.log(f"shape prior: {entry['status']}")
        return None
    p = predict(model, evidence, device)
    confidence = np.abs(p - 0.5) * 2.0
    # the sensor's SDF band is the seen surface's: the prior's coarse surface stays out of it
    unseen = unseen_voxels(evidence, radius, margin=int(np.ceil(truncation / (2.0 / RESOLUTION))))
    occupied = p >= 0.5
    entry.update({"occupied_voxels": int(occupied.sum()), "occupied_unseen_voxels": int((occupied & unseen).sum()),
                  "target_voxels": int(unseen.sum()),
                  "mean_confidence_unseen": round(float(confidence[unseen].mean()) if unseen.any() else 0.0, 4)})
    if not unseen.any() or not occupied.any():
        entry["status"] = "off: no unseen voxel to set a target in" if not unseen.any() else \
            "off: the network predicts no occupancy"
        reporter.log(f"shape prior: {entry['status']}")
        return None
    entry["status"] = "on"
    reporter.log(f"shape prior: on, {entry['occupied_voxels']} voxels occupied ({entry['occupied_unseen_voxels']} "
                 f"unseen), targets in {entry['target_voxels']} unseen voxels, mean confidence "
                 f"{entry['mean_confidence_unseen']:.2f}")
    sdf = sdf_from_occupancy(occupied, 2.0 / RESOLUTION, truncation)
    as_grid = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)[None, None]  # noqa: E731
    return ShapeTargets(as_grid(sdf), as_grid(confidence),
                        torch.as_tensor(np.argwhere(unseen), dtype=torch.long, device=device), truncation)
