"""The seen surface flat where it is flat: mesh vertices on the fused surface projected onto the
confident visible planes (`planes.detect_planes`) they lie on within the noise band.

The mesh keeps the fused depth where the sensor saw the object (`fusion/blend.py`), and so
keeps the sensor's noise: a cabinet door seen from 3 m bends by 1-2 cm and renders dimpled. A
confident plane is the least-squares fit of thousands of its points, so on it the plane is a
better estimate of the surface than any one fused voxel. A vertex moves only if it is on the
fused surface (`seen`), within the plane's visible extent (grown by the band), within
`band_m` of the plane and with its normal within `angle_deg` of the plane's: a drawer front set
back 2 cm, or the edge where two faces meet, stays as fused. It moves all the way within half
the band, less and less out to its edge (no step where the pull ends). The normals must be
taken at a scale above the noise (`surface_normals`): marching cubes' own vertex normals on a
noisy 1 cm fusion turn every which way, and gating by them left unmoved spikes among moved
neighbours (NC 0.730 -> 0.698 on the seed-0 cabinet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from o2recon_core.priors.planes import Plane, point_normals


@dataclass
class Flattening:
    vertices: np.ndarray  # (V, 3) world
    moved: int
    mean_shift_m: float
    planes_used: int

    def to_json(self) -> dict:
        return {"moved_vertices": int(self.moved), "mean_shift_m": round(self.mean_shift_m, 5),
                "planes_used": int(self.planes_used)}


def surface_normals(vertices: np.ndarray, neighbours: int = 32) -> np.ndarray:
    """Unit normals (V, 3) of mesh vertices from their `neighbours` nearest vertices (PCA, unoriented)."""
    return point_normals(np.asarray(vertices, dtype=np.float64), neighbours)


def flatten_on_planes(vertices: np.ndarray, normals: np.ndarray, seen: np.ndarray, planes: list[Plane],
                      center: np.ndarray, rotation: np.ndarray, band_m: float, angle_deg: float) -> Flattening:
    """World `vertices` (V, 3) with unit `normals` (V, 3); those marked `seen` moved onto the
    nearest confident plane (canonical frame: ``rotation (x - center)``) that takes them."""
    R = np.asarray(rotation, dtype=np.float64)
    c = (np.asarray(vertices, dtype=np.float64) - center) @ R.T
    n_c = np.asarray(normals, dtype=np.float64) @ R.T
    cos = np.cos(np.deg2rad(angle_deg))
    best = np.full(len(c), np.inf)
    shift = np.zeros_like(c)
    used = 0
    for p in planes:
        if not p.confident:
            continue
        dist = c @ p.normal - p.offset
        uv = p.coords(c)
        take = (seen & (np.abs(dist) < band_m) & (np.abs(n_c @ p.normal) >= cos)
                & np.all((uv >= p.lo - band_m) & (uv <= p.hi + band_m), axis=1) & (np.abs(dist) < best))
        if take.any():
            used += 1
            best[take] = np.abs(dist[take])
            # all the way within half the band, then less to none at its edge: no step where it ends
            pull = np.clip(2.0 - 2.0 * np.abs(dist[take]) / band_m, 0.0, 1.0)
            shift[take] = -(pull * dist[take])[:, None] * p.normal
    moved = np.isfinite(best)
    out = (c + shift) @ R + center
    return Flattening(out, int(moved.sum()), float(np.linalg.norm(shift[moved], axis=1).mean()) if moved.any() else 0.0,
                      used)
