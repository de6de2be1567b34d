"""The object's bounding sphere from its updated masks, so hidden parts fit inside it.

`ObjectViews` are normalised by the fused *visible* depth, but an occluded object's complete
shape can reach far beyond that: rays through the in-painted mask would miss the renderer's unit
sphere and the hidden part could never be reconstructed. A sphere of centre c and radius r
projects (near enough) to a disc of radius f r / z_c, so: c is triangulated from the updated
masks' centroids (least squares over the centroid rays, pulled gently towards the visible
centre because a narrow arc of cameras fixes depth poorly), and r is the smallest radius whose
disc holds every view's updated mask and that still holds every visible point. The views are
then re-normalised to that sphere, so the renderer's radius, the SDF truncation and the init
radius keep their meaning. (A visual hull does not work here: cameras of one room see objects
from a narrow arc, and hull cones run on for metres behind the occluders.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from o2recon_core.camera import backproject_depth, camera_rays, project
from o2recon_core.views import ObjectViews


def mask_centroid_point(views: ObjectViews, prior_weight: float = 0.1) -> np.ndarray:
    """World point closest to the rays through the updated masks' centroids (and to the centre)."""
    A = prior_weight * len(views) * np.eye(3)
    b = A @ np.asarray(views.center, dtype=np.float64)
    for pose, mask in zip(views.poses, views.updated_masks):
        vv, uu = np.nonzero(mask)
        if len(uu) == 0:
            continue
        o, d = camera_rays(views.intrinsics, pose, np.array([uu.mean()]), np.array([vv.mean()]))
        P = np.eye(3) - np.outer(d[0], d[0])
        A += P
        b += P @ o[0]
    return np.linalg.solve(A, b)


def covering_radius(views: ObjectViews, centre: np.ndarray, percentile: float = 99.5) -> float:
    """World radius about `centre` whose projected disc holds each view's updated mask."""
    K = views.intrinsics
    f = min(K.fx, K.fy)
    radius = 0.0
    for pose, mask in zip(views.poses, views.updated_masks):
        vv, uu = np.nonzero(mask)
        uv, z = project(centre[None], K, pose)
        if len(uu) == 0 or z[0] <= 0:
            continue
        px = np.hypot(uu - uv[0, 0], vv - uv[0, 1])
        radius = max(radius, float(np.percentile(px, percentile)) * z[0] / f)
    return radius


def fit_bounding_sphere(views: ObjectViews, margin: float = 1.1, max_growth: float = 4.0,
                        stride: int = 4) -> ObjectViews:
    """Views re-normalised so the masks' bounding sphere becomes the unit sphere.

    The sphere always holds the visible points (sampled every `stride`-th pixel) and is at most
    `max_growth` times the visible normalisation (a mask gone wild would otherwise swallow the
    room). `views.info["bounds"]` records the visible normalisation it replaces.
    """
    if not views.updated_masks.any():
        return views
    centre = mask_centroid_point(views)
    radius = covering_radius(views, centre) * margin
    for depth, pose, mask in zip(views.depths, views.poses, views.visible_masks):
        sub = np.zeros_like(mask)
        sub[::stride, ::stride] = mask[::stride, ::stride]
        pts = backproject_depth(depth, views.intrinsics, pose, sub)[0]
        if len(pts):
            radius = max(radius, float(np.linalg.norm(pts - centre, axis=1).max()))
    radius = min(radius, max_growth * views.scale)
    info = {**views.info, "bounds": {"visible_center": [float(c) for c in views.center],
                                     "visible_scale": float(views.scale), "growth": radius / views.scale}}
    return dataclasses.replace(views, center=centre, scale=radius, info=info)
