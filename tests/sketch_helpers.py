"""Sketch frames for the in-painting stage's own tests: chosen by ground truth, so a test of a
stage step does not change when the pipeline's choice of where to sketch does."""

from __future__ import annotations

import numpy as np

from o2recon_core.views import ObjectViews


def most_hidden_frames(views: ObjectViews, amodal: np.ndarray, k: int = 2) -> list[int]:
    """The k frames hiding the most of the object (amodal ground truth), none within 15 degrees
    of another (the rule `--simulate-sketch` used before it followed the suggestions)."""
    hidden = (amodal & ~views.visible_masks).reshape(len(views), -1).sum(axis=1)
    forward = views.poses[:, :3, 2]
    chosen: list[int] = []
    for i in np.argsort(-hidden, kind="stable"):
        if len(chosen) < k and hidden[i] > 0 and all(forward[i] @ forward[j] < np.cos(np.radians(15)) for j in chosen):
            chosen.append(int(i))
    return [views.frame_ids[i] for i in chosen]
