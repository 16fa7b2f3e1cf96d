"""Deterministic procedural noise: integer hashing and value noise in 2D and 3D.

Everything here is a pure function of the coordinates and an integer seed (no global random
state), so a texture computed from world positions is the same from every viewpoint and on every
machine: the stereo pair can match it, and two runs with the same seed write the same bytes.
"""
from __future__ import annotations

import numpy as np

_P1 = np.uint64(0x9E3779B97F4A7C15)
_P2 = np.uint64(0xC2B2AE3D27D4EB4F)
_P3 = np.uint64(0x165667B19E3779F9)
_P4 = np.uint64(0xD6E8FEB86659FD93)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_TO_UNIT = np.float64(1.0 / 2**53)


def _mix64(h: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    h = h ^ (h >> _S30)
    h = h * _M1
    h = h ^ (h >> _S27)
    h = h * _M2
    return h ^ (h >> _S31)


def hash_unit(seed: int, *coords: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) float64 from integer lattice coordinates and a seed (same shape as coords)."""
    with np.errstate(over="ignore"):
        h = np.full(np.shape(coords[0]), np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * _P4, dtype=np.uint64)
        for c, p in zip(coords, (_P1, _P2, _P3)):
            h = _mix64(h ^ (np.asarray(c).astype(np.int64).astype(np.uint64) * p))
    return (h >> np.uint64(11)).astype(np.float64) * _TO_UNIT


def _smooth(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def value_noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on the unit lattice (float32)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = _smooth(x - ix), _smooth(y - iy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    v00 = hash_unit(seed, ix, iy)
    v10 = hash_unit(seed, ix + 1, iy)
    v01 = hash_unit(seed, ix, iy + 1)
    v11 = hash_unit(seed, ix + 1, iy + 1)
    a = v00 + (v10 - v00) * fx
    b = v01 + (v11 - v01) * fx
    return (a + (b - a) * fy).astype(np.float32)


def value_noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on the unit lattice in 3D (float32)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    z = np.asarray(z, np.float64)
    ix, iy, iz = np.floor(x), np.floor(y), np.floor(z)
    fx, fy, fz = _smooth(x - ix), _smooth(y - iy), _smooth(z - iz)
    ix, iy, iz = ix.astype(np.int64), iy.astype(np.int64), iz.astype(np.int64)
    out = np.zeros(x.shape, np.float64)
    for dx in (0, 1):
        wx = fx if dx else 1.0 - fx
        for dy in (0, 1):
            wy = fy if dy else 1.0 - fy
            for dz in (0, 1):
                wz = fz if dz else 1.0 - fz
                out += wx * wy * wz * hash_unit(seed, ix + dx, iy + dy, iz + dz)
    return out.astype(np.float32)


def fbm2(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 3, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of 2D value noise, normalised to [0, 1); frequency doubles per octave."""
    total = np.zeros(np.shape(x), np.float32)
    amp, norm, f = 1.0, 0.0, 1.0
    for k in range(octaves):
        total += amp * value_noise2(np.asarray(x) * f, np.asarray(y) * f, seed + 7919 * k)
        norm += amp
        amp *= gain
        f *= 2.0
    return total / norm


def fbm3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int, octaves: int = 2, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of 3D value noise, normalised to [0, 1)."""
    total = np.zeros(np.shape(x), np.float32)
    amp, norm, f = 1.0, 0.0, 1.0
    for k in range(octaves):
        total += amp * value_noise3(np.asarray(x) * f, np.asarray(y) * f, np.asarray(z) * f, seed + 7919 * k)
        norm += amp
        amp *= gain
        f *= 2.0
    return total / norm
