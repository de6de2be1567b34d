"""One SDF from two: the fused depth where the object's own depth saw it, the field elsewhere.

The trained field completes what nobody saw, but its surface is smoother and, with a handful of
frequency bands, a few centimetres off the sensor's where there is data. Extraction therefore
replaces the field's SDF by the fused distance (`fusion/tsdf.py`) inside observed space, before
marching cubes runs once over the result: one level set, so there is no double surface, and the
confidence that decides between the two ramps over a few voxels, so there is no seam.

Per extraction sample, with ``t`` the fused distance in truncation units (-1..1), ``g`` it in
the field's units and ``f`` the field:

- in front of the observed surface (t >= 0) the fusion is trusted outright (``g``); where it is
  truncated (observed empty space) the result is ``max(f, g)``, so the field cannot bulge into
  space the sensor saw through;
- behind it (t < 0) the fusion only knows that the object starts here, not how deep it goes:
  it is trusted outright for the first half truncation (so that marching cubes interpolates
  the crossing between fused values only), then its share falls as ``(2 (1 + t))^2`` to 0 at
  one truncation, so that the field decides where a thin part's back lies;
- space that at least two frames saw through (their depth, at any pixel, lies more than a
  truncation behind it) is carved: the result is at least ``free * truncation`` there, so a
  field that bulges where nothing was in the way loses the bulge, however far from the object's
  own surface (up to `fusion.free_space_m`). In front of the observed surface the lift is at
  most the fused distance itself: grazing rays see through voxels a centimetre from the
  surface, and lifting those to a whole truncation pulled the crossing inwards;
- the confidence ``c`` mixes that with the field: ``c * observed + (1 - c) * f``. It counts the
  frames that saw the voxel, up to `full_weight`, and falls to 0 over one fusion voxel at the
  edge of observed space. At the edge of what was seen the count itself ramps down (fewer
  frames see past an occluder's outline), so the two surfaces meet gradually. It is not
  blurred: a blur would also reach across the thin band of fused voxels and let the field
  shift the observed surface itself.
"""

from __future__ import annotations

import numpy as np

from o2recon_core.fusion.tsdf import TSDFVolume
from o2recon_core.mesh import Grid

def observed_confidence(weight: np.ndarray, share: np.ndarray, full_weight: float) -> np.ndarray:
    """How far the fused distance is trusted at samples (0..1): frames that saw it, and 0 where
    fewer than half of the neighbouring voxels were observed."""
    return np.clip(weight / np.maximum(share, 1e-6) / full_weight, 0.0, 1.0) * np.clip(2.0 * share - 1.0, 0.0, 1.0)


def keep_observed(field_sdf: np.ndarray, grid: Grid, volume: TSDFVolume, full_weight: float,
                  chunk: int = 1 << 20) -> tuple[np.ndarray, float]:
    """The blended SDF (metres) on a world `grid` from the field's (metres), and the share of
    samples where the fusion had any say. On a grid whose nodes include the volume's, the fused
    surface is the volume's own where it is fully trusted (`train/extract.py` builds it so)."""
    f = np.asarray(field_sdf, dtype=np.float32).reshape(-1)
    out = np.empty(grid.size, np.float32)
    trunc = np.float32(volume.truncation)
    touched = 0
    # chunk by chunk, blend included: a dozen whole-grid temporaries were GBs at 384^3
    for start in range(0, grid.size, chunk):
        stop = min(start + chunk, grid.size)
        world = grid.points(start, stop)
        sdf_m, weight, share = volume.sample(world)
        t = (sdf_m / volume.truncation).astype(np.float32)
        conf = observed_confidence(weight, share, full_weight).astype(np.float32)
        free = np.clip(2.0 * volume.free_share(world) - 1.0, 0.0, 1.0).astype(np.float32)
        out[start:stop] = _blend(f[start:stop], t, conf, free, trunc)
        touched += int(((conf > 0) | (free > 0)).sum())
    return out.reshape(grid.shape), touched / grid.size


def _blend(f: np.ndarray, t: np.ndarray, conf: np.ndarray, free: np.ndarray, trunc: np.float32) -> np.ndarray:
    """The rules of the module docstring at samples: field `f`, fused distance `t` (truncation
    units), confidence `conf`, seen-through share `free`; all float32, the result too."""
    g = t * trunc
    alpha = np.square(np.clip(2.0 * (1.0 + t), 0.0, 1.0))
    observed = np.where(t >= 0.999, np.maximum(f, g), np.where(t >= 0, g, alpha * g + (1 - alpha) * f))
    blended = conf * observed + (1 - conf) * f
    # seen-through space holds no surface; in front of the observed surface the fused distance
    # already says how far it is, and a larger lift there would pull the crossing inwards
    lift = np.where((t >= 0) & (conf > 0), np.minimum(free * trunc, g), free * trunc)
    carved = np.where(free > 0, np.maximum(blended, lift), blended)
    return carved.astype(np.float32)


def vertex_observation(field_colors: np.ndarray, vertices_world: np.ndarray, volume: TSDFVolume,
                       full_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """One look-up at the mesh's vertices gives both what extraction needs of the fusion there:
    the vertex colours (the frames' own where the fusion saw the surface, the field's elsewhere)
    and which vertices lie on the fused surface itself (fully trusted, within a quarter
    truncation of its zero crossing), whose parts are data and never dropped as fragments."""
    sdf_m, weight, share = volume.sample(vertices_world)
    conf = observed_confidence(weight, share, full_weight)
    on_surface = (conf >= 1.0) & (np.abs(sdf_m) < 0.25 * volume.truncation)
    conf = conf * (volume.color_weight.max() > 0)
    colors = conf[:, None] * volume.colors_at(vertices_world) + (1 - conf[:, None]) * np.asarray(field_colors, dtype=np.float64)
    return colors, on_surface


def snap_to_solid(blended: np.ndarray, solid: np.ndarray, band_m: float) -> tuple[np.ndarray, float]:
    """`blended` (metres, `keep_observed`'s) with the confident solid's SDF (`solid`, the same
    grid) wherever both lie within `band_m` of their surfaces, and the share of the grid so
    taken: where the fused surface agrees with a solid's face, the face is the solid's, flat;
    the sensor's noise, averaged over a few frames, left it speckled (issue 23). A detail that
    stands out of the face by more than the band (a handle, a book) keeps the fused surface,
    and so does space the sensor saw empty: its fused distance is a truncation."""
    near = (np.abs(solid) < band_m) & (np.abs(blended) < band_m)
    return np.where(near, solid, blended).astype(np.float32), float(near.mean())
