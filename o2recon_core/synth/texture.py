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
    return _lattice(seed).ravel().take((ix * _LATTICE + iy) * _LATTICE + iz)  # take: cheaper than 3-D indexing


@lru_cache(maxsize=64)
def _wrapped(seed: int) -> np.ndarray:
    """The lattice with its first plane repeated after the last along each axis, raveled: the corner
    after cell i is at i + 1, never wrapped, so every corner of a cell is one constant offset away."""
    return np.pad(_lattice(seed), ((0, 1),) * 3, mode="wrap").ravel()


_W = _LATTICE + 1  # side of the wrapped table
_CORNERS = {(dx, dy, dz): (dx * _W + dy) * _W + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)}


def _axis(coord: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One coordinate's lattice cell (wrapped) and smoothstep weight (f * f) * (3 - 2 f) of its fraction."""
    base = np.floor(coord)
    w = np.subtract(coord, base)
    ramp = np.multiply(w, -2.0)
    ramp += 3.0
    w *= w
    w *= ramp
    cell = base.astype(np.int64)
    cell &= _LATTICE - 1
    return cell, w


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1] at points (N, 3) given in lattice units.

    One coordinate at a time, in place, and each corner one `take` from a view of the wrapped
    table shifted by the corner's offset: the hot loop of shading, several times cheaper than
    3-D fancy indexing and (N, 3) temporaries. Where every z is 0 (the room's faces, whose third
    texture coordinate is 0) the upper corners' weight is exactly 0 and they are skipped. The
    result is the same to the bit as the plain trilinear formula.
    """
    (ix, wx), (iy, wy) = _axis(p[:, 0]), _axis(p[:, 1])
    cell = ix * (_W * _W)
    cell += iy * _W
    flat = not p[:, 2].any()
    if not flat:
        iz, wz = _axis(p[:, 2])
        cell += iz
    table = _wrapped(seed)
    vx, vy = 1 - wx, 1 - wy

    def bilinear(dz: int) -> np.ndarray:
        def corner(dx: int, dy: int) -> np.ndarray:
            return table[_CORNERS[dx, dy, dz]:].take(cell)

        c0 = corner(0, 0) * vx
        c0 += corner(1, 0) * wx
        c1 = corner(0, 1) * vx
        c1 += corner(1, 1) * wx
        c0 *= vy
        c1 *= wy
        c0 += c1
        return c0

    lower = bilinear(0)
    if flat:
        return lower
    lower *= 1 - wz
    upper = bilinear(1)
    upper *= wz
    lower += upper
    return lower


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
    mix = np.clip(mix, 0.0, 1.0)
    rest = 1.0 - mix
    colour = np.empty((len(mix), 3))
    for k in range(3):  # base * (1 - mix) + accent * mix, per channel: faster than broadcasting (N, 1) by (3,)
        np.multiply(rest, base[k], out=colour[:, k])
        colour[:, k] += accent[k] * mix
    return np.clip(colour, 0.0, 1.0, out=colour)
