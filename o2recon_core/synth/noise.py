"""Sensor-noise model of a structured-light depth camera (ScanNet's Structure Sensor) and a colour camera.

Depth, in this order (all in `DepthNoise`):
1. Gaussian noise on disparity, d = f * b / z, with f the sensor's native focal length (577.87 px
   at 640x480, whatever the output resolution) and baseline b, so the error grows like z^2.
2. Disparity quantisation to 1/8 px (depth steps of z^2 / (8 f b): ~3 mm at 1 m, ~26 mm at 3 m).
3. Depth edges: pixels whose 3x3 neighbourhood spans a jump of more than 4% of their depth are
   either dropped or become flying pixels (a random mix of the near and far depth).
4. Holes: surfaces seen at grazing angles (|cos| below a ramp), beyond the maximum or under the
   minimum range, a few random blobs per frame, and sparse single-pixel dropouts.
Colour: a per-frame exposure gain and Gaussian noise per channel, before JPEG compression.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthNoise:
    focal_px: float = 577.87
    baseline_m: float = 0.075
    subpixel: float = 1.0 / 8.0
    sigma_disparity_px: float = 0.08
    min_range_m: float = 0.35
    max_range_m: float = 5.0
    grazing_cos: tuple[float, float] = (0.1, 0.22)  # always dropped below, never above, ramp between
    edge_jump: float = 0.04  # relative depth jump that makes a pixel an edge pixel
    edge_drop_prob: float = 0.5  # otherwise it becomes a flying pixel
    blobs_per_frame: float = 1.5  # Poisson mean
    blob_radius: tuple[float, float] = (0.01, 0.04)  # fraction of the image width
    dropout_prob: float = 0.003

    def settings(self) -> dict:
        return asdict(self)

    def apply(self, depth: np.ndarray, view_cosine: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy z-depth (metres, 0 = invalid) from exact z-depth and |cos| of the viewing angle."""
        z = depth.astype(np.float64)
        fb = self.focal_px * self.baseline_m
        disparity = fb / np.maximum(z, 1e-6) + rng.normal(0.0, self.sigma_disparity_px, z.shape)
        disparity = np.round(disparity / self.subpixel) * self.subpixel
        noisy = np.where(disparity > 0, fb / np.maximum(disparity, 1e-9), 0.0)

        zf = z.astype(np.float32)
        kernel = np.ones((3, 3), np.uint8)
        z_max, z_min = cv2.dilate(zf, kernel), cv2.erode(zf, kernel)
        edge = (z_max - z_min) > self.edge_jump * z
        drop_edge = edge & (rng.random(z.shape) < self.edge_drop_prob)
        flying = edge & ~drop_edge
        mix = rng.random(z.shape)
        noisy = np.where(flying, mix * z_min + (1.0 - mix) * z_max, noisy)

        lo, hi = self.grazing_cos
        keep_prob = np.clip((view_cosine - lo) / (hi - lo), 0.0, 1.0)
        holes = drop_edge | (rng.random(z.shape) >= keep_prob) | (rng.random(z.shape) < self.dropout_prob)
        holes |= (z < self.min_range_m) | (z > self.max_range_m)
        holes |= self._blobs(z.shape, rng)
        return np.where(holes, 0.0, noisy)

    def _blobs(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """Random elliptical holes (specular or dark surfaces the projector pattern misses)."""
        mask = np.zeros(shape, np.uint8)
        h, w = shape
        for _ in range(rng.poisson(self.blobs_per_frame)):
            centre = (int(rng.integers(w)), int(rng.integers(h)))
            r = rng.uniform(*self.blob_radius) * w
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.4, 1.0))))
            cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        return mask.astype(bool)


@dataclass(frozen=True)
class ColorNoise:
    gain: tuple[float, float] = (0.93, 1.07)
    sigma: float = 2.5  # grey levels

    def settings(self) -> dict:
        return asdict(self)

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noise = rng.standard_normal(image.shape, dtype=np.float32)
        noise *= np.float32(self.sigma)
        out = image.astype(np.float32)
        out *= np.float32(rng.uniform(*self.gain))
        out += noise  # in place: a full-size frame is 15 MB per float32 temporary
        return np.clip(np.round(out, out=out), 0, 255, out=out).astype(np.uint8)


def depth_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """ScanNet's depth encoding: uint16 millimetres, 0 = invalid (also beyond 65.535 m)."""
    mm = np.round(np.nan_to_num(depth_m, nan=0.0, posinf=0.0) * 1000.0)
    return np.where((mm > 0) & (mm < 65536), mm, 0).astype(np.uint16)
