"""Analytic test data for the reconstruction tests: a sphere seen by a ring of cameras."""

from __future__ import annotations

import numpy as np

from o2recon_core.camera import Intrinsics, backproject_depth, camera_rays, look_at, ray_z_scale
from o2recon_core.views import ObjectViews

CENTER = np.array([1.0, 2.0, 0.5])
RADIUS = 0.3


def sphere_views(n_views: int = 6, width: int = 32, height: int = 24, distance: float = 1.2,
                 hide_right_half: bool = False) -> ObjectViews:
    """Exact depth, masks and normal-shaded colours of a sphere; `hide_right_half` removes the
    right half of every visible mask (an "occluder") while the updated masks stay complete."""
    K = Intrinsics(fx=width * 0.9, fy=width * 0.9, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)
    poses, colors, depths, masks = [], [], [], []
    for k in range(n_views):
        a = 2 * np.pi * k / n_views
        eye = CENTER + distance * np.array([np.cos(a), np.sin(a), 0.3])
        pose = look_at(eye, CENTER)
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        o, d = camera_rays(K, pose, u.ravel(), v.ravel())
        oc = o - CENTER
        b = (oc * d).sum(1)
        disc = b * b - ((oc * oc).sum(1) - RADIUS ** 2)
        hit = disc > 0
        t = np.where(hit, -b - np.sqrt(np.clip(disc, 0, None)), 0.0)
        z = (t * ray_z_scale(d, pose)).reshape(height, width)
        n = (o + t[:, None] * d - CENTER) / RADIUS
        col = np.where(hit[:, None], (n * 0.5 + 0.5) * 255, 0).reshape(height, width, 3)
        poses.append(pose)
        colors.append(col.astype(np.uint8))
        depths.append(np.where(hit.reshape(height, width), z, 0.0).astype(np.float32))
        masks.append(hit.reshape(height, width))
    masks_a = np.stack(masks)
    visible = masks_a.copy()
    if hide_right_half:
        visible[:, :, width // 2:] = False
    return ObjectViews(object_id=1, label="ball", scene_path="", frame_ids=list(range(n_views)), intrinsics=K,
                       poses=np.stack(poses), colors=np.stack(colors), depths=np.stack(depths),
                       visible_masks=visible, updated_masks=masks_a, center=CENTER.copy(),
                       scale=float(RADIUS * np.sqrt(3.0)))


def hide_positive_x(views: ObjectViews) -> ObjectViews:
    """Drop the sphere's +x half from every visible mask (as behind an occluder), in place; the
    updated masks keep the whole sphere."""
    for i in range(len(views)):
        points, vu = backproject_depth(views.depths[i], views.intrinsics, views.poses[i], views.updated_masks[i])
        hidden = vu[points[:, 0] > CENTER[0]]
        views.visible_masks[i, hidden[:, 0], hidden[:, 1]] = False
    return views
