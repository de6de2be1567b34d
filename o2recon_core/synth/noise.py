"""Sensor-noise model of a structured-light depth camera (ScanNet's Structure Sensor) and a colour camera.

Depth, in this order (all in `DepthNoise`):
1. Gaussian noise on disparity, d = f * b / z, with f the sensor's native focal length (577.87 px
   at 640x480, whatever the output resolution) and baseline b, so the error grows like z^2.
2. Disparity quantisation to 1/8 px (depth steps of z^2 / (8 f b): ~3 mm at 1 m, ~26 mm at 3 m).
3. Depth edges, 1-2 px of the sensor's 640 wide on either side of a jump of more than 4% of the
   depth (every pixel whose 3x3 neighbourhood spans one, and half of those whose 5x5 one does;
   on a smaller image that half shrinks with the focal length): each is either dropped or
   becomes a flying pixel, a random mix of the near and far depth of its window.
4. Projector shadow: the pattern comes from a projector `baseline_m` to the camera's right, so
   the background just left of a nearer surface (a band as wide as the disparity step) gets no
   pattern and no depth.
5. Holes: surfaces seen at grazing angles (|cos| below a ramp), beyond the maximum or under the
   minimum range, a few random blobs per frame, and sparse single-pixel dropouts.
Colour: a per-frame exposure gain and Gaussian noise per channel, before JPEG compression.

`SENSOR_MODEL` names this version of the depth model; `scene_meta.json` records it with the
parameters, so a number can say which sensor it was measured on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

#: Version of the depth model: 1 had one-pixel edges and no projector shadow (scenes before
#: issue 23's sensor work); 2 is the model above.
SENSOR_MODEL = 2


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
    edge_second_px_prob: float = 0.5  # a pixel 2 px (at 640 px wide) from the jump is an edge pixel too
    edge_drop_prob: float = 0.5  # otherwise it becomes a flying pixel
    projector_shadow: bool = True  # no depth where the projector's pattern is hidden
    blobs_per_frame: float = 1.5  # Poisson mean
    blob_radius: tuple[float, float] = (0.01, 0.04)  # fraction of the image width
    dropout_prob: float = 0.003

    def settings(self) -> dict:
        return {"sensor_model": SENSOR_MODEL, **asdict(self)}

    def apply(self, depth: np.ndarray, view_cosine: np.ndarray, rng: np.random.Generator,
              fx: float | None = None) -> np.ndarray:
        """Noisy z-depth (metres, 0 = invalid) from exact z-depth and |cos| of the viewing angle;
        `fx` is the image's own focal length in px (the shadow's width), by default the sensor's."""
        z = depth.astype(np.float64)
        fb = self.focal_px * self.baseline_m
        disparity = fb / np.maximum(z, 1e-6) + rng.normal(0.0, self.sigma_disparity_px, z.shape)
        disparity = np.round(disparity / self.subpixel) * self.subpixel
        noisy = np.where(disparity > 0, fb / np.maximum(disparity, 1e-9), 0.0)

        fx = self.focal_px if fx is None else fx
        z_min, z_max, edge = self._edge_band(z, rng, self.edge_second_px_prob * min(1.0, fx / self.focal_px))
        dropped = edge & (rng.random(z.shape) < self.edge_drop_prob)
        flying = edge & ~dropped
        mix = rng.random(z.shape)
        noisy = np.where(flying, mix * z_min + (1.0 - mix) * z_max, noisy)
        if self.projector_shadow:
            dropped |= self.shadow(z, fx)

        lo, hi = self.grazing_cos
        keep_prob = np.clip((view_cosine - lo) / (hi - lo), 0.0, 1.0)
        holes = dropped | (rng.random(z.shape) >= keep_prob) | (rng.random(z.shape) < self.dropout_prob)
        holes |= (z < self.min_range_m) | (z > self.max_range_m)
        holes |= self._blobs(z.shape, rng)
        return np.where(holes, 0.0, noisy)

    def _edge_band(self, z: np.ndarray, rng: np.random.Generator,
                   second_px_prob: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel the nearest and farthest depth of its window and whether it is an edge pixel:
        its 3x3 window spans a jump, or (with `second_px_prob`) its 5x5 one does."""
        zf = z.astype(np.float32)
        small, large = np.ones((3, 3), np.uint8), np.ones((5, 5), np.uint8)
        z_min, z_max = cv2.erode(zf, small), cv2.dilate(zf, small)
        near = (z_max - z_min) > self.edge_jump * z
        z_min5, z_max5 = cv2.erode(zf, large), cv2.dilate(zf, large)
        second = ~near & ((z_max5 - z_min5) > self.edge_jump * z) & (rng.random(z.shape) < second_px_prob)
        z_min, z_max = np.where(second, z_min5, z_min), np.where(second, z_max5, z_max)
        return z_min.astype(np.float64), z_max.astype(np.float64), near | second

    def shadow(self, z: np.ndarray, fx: float) -> np.ndarray:
        """Pixels the projector cannot light: with the projector `baseline_m` along the camera's
        +x, a point at column u is lit at projector column u - fx b / z, and it is hidden when a
        pixel further right maps further left (a nearer surface on the projector's ray)."""
        u = np.arange(z.shape[1], dtype=np.float64)
        valid = np.isfinite(z) & (z > 0)
        proj = np.where(valid, u - fx * self.baseline_m / np.where(valid, z, 1.0), np.inf)
        right_min = np.minimum.accumulate(proj[:, ::-1], axis=1)[:, ::-1]  # min over columns >= u
        beyond = np.concatenate([right_min[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
        return valid & (beyond < proj - 0.1)  # 0.1 px: a lit plane's columns never cross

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
