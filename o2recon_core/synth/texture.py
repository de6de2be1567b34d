"""Procedural materials: a base colour plus a pattern, evaluated on surface texture coordinates.

Colour must carry signal for photometric losses and in-painting, so every surface gets a
pattern at a scale of centimetres to decimetres (wood grain, fabric weave, book spines, floor
planks, plaster noise). Everything is a pure function of the coordinates and the material's
seed: renders are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

PATTERNS = ("plain", "wood", "fabric", "books", "planks", "tiles")


@dataclass(frozen=True)
class Material:
    base: tuple[float, float, float]  # linear-ish RGB in [0, 1]
    accent: tuple[float, float, float]
    pattern: str = "plain"
    scale: float = 0.05  # pattern period in metres
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown pattern {self.pattern!r}; one of {PATTERNS}")


_LATTICE = 32  # value-noise period in lattice cells (patterns repeat every 32 cells)


@lru_cache(maxsize=64)
def _lattice(seed: int) -> np.ndarray:
    """Random values in [0, 1) on a periodic 3-D lattice, one table per material seed."""
    return np.random.default_rng(seed).random((_LATTICE, _LATTICE, _LATTICE))


def _hash(ix: np.ndarray | float, iy: np.ndarray | float, iz: np.ndarray | float, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point (broadcasting)."""
    m = _LATTICE - 1
    ix, iy, iz = (np.asarray(a).astype(np.int64) & m for a in (ix, iy, iz))
    return _lattice(seed)[ix, iy, iz]


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at points (N, 3) given in lattice units."""
    base = np.floor(p)
    f = p - base
    f = f * f * (3.0 - 2.0 * f)
    i = base.astype(np.int64)
    table = _lattice(seed)
    m = _LATTICE - 1
    ix, iy, iz = i[:, 0] & m, i[:, 1] & m, i[:, 2] & m
    ix1, iy1, iz1 = (ix + 1) & m, (iy + 1) & m, (iz + 1) & m
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    c00 = table[ix, iy, iz] * (1 - fx) + table[ix1, iy, iz] * fx
    c10 = table[ix, iy1, iz] * (1 - fx) + table[ix1, iy1, iz] * fx
    c01 = table[ix, iy, iz1] * (1 - fx) + table[ix1, iy, iz1] * fx
    c11 = table[ix, iy1, iz1] * (1 - fx) + table[ix1, iy1, iz1] * fx
    return (c00 * (1 - fy) + c10 * fy) * (1 - fz) + (c01 * (1 - fy) + c11 * fy) * fz


def albedo(material: Material, uvw: np.ndarray) -> np.ndarray:
    """Surface colour (N, 3) in [0, 1] at texture coordinates `uvw` (N, 3), metres."""
    base, accent = np.asarray(material.base), np.asarray(material.accent)
    s, seed = material.scale, material.seed
    grain = value_noise(uvw / (4.0 * s), seed)  # low-frequency variation common to all patterns
    if material.pattern == "plain":
        mix = 0.35 * grain
    elif material.pattern == "wood":
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (uvw[:, 1] + uvw[:, 2] + 0.6 * s * grain) / s)
        mix = 0.55 * rings ** 3 + 0.2 * grain
    elif material.pattern == "fabric":
        weave = (np.floor(uvw[:, 0] / s) + np.floor(uvw[:, 1] / s) + np.floor(uvw[:, 2] / s)) % 2
        mix = 0.35 * weave + 0.25 * grain
    elif material.pattern == "books":  # spines along the first axis, one colour per spine
        spine = np.floor(uvw[:, 0] / s + 0.6 * value_noise(uvw[:, :1].repeat(3, 1) / s, seed))
        mix = _hash(spine, 1, 2, seed)
    elif material.pattern == "planks":  # floor boards along x, staggered joints
        row = np.floor(uvw[:, 1] / s)
        joint = np.floor(uvw[:, 0] / (6 * s) + _hash(row, row, row, seed))
        board = _hash(row, joint, 0, seed + 1)
        gap = (np.abs(uvw[:, 1] / s - np.round(uvw[:, 1] / s)) < 0.04)
        mix = 0.45 * board + 0.25 * grain
        mix = np.where(gap, 0.95, mix)
    else:  # tiles: squares with grout lines
        fu, fv = uvw[:, 0] / s, uvw[:, 1] / s
        grout = (np.abs(fu - np.round(fu)) < 0.03) | (np.abs(fv - np.round(fv)) < 0.03)
        tile = (np.floor(fu) + np.floor(fv)) % 2
        mix = np.where(grout, 1.0, 0.25 * tile + 0.2 * grain)
    mix = np.clip(mix, 0.0, 1.0)[:, None]
    return np.clip(base * (1.0 - mix) + accent * mix, 0.0, 1.0)
