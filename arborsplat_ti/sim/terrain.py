"""Uneven orchard ground: smooth bumps, raised tree rows and a few centimetres of grass roughness.

`low(x, y)` is the smooth surface the robot's wheels follow (bumps of ~±10 cm over 4–18 m and a
5 cm berm along every tree row); `height(x, y)` adds the geometric grass roughness (a few cm at
0.1–0.8 m scale, rougher in the unmown row strips) that gives LiDAR odometry and stereo texture.
"""
from __future__ import annotations

import numpy as np

from .layout import Layout
from .noise import value_noise2

BERM_M = 0.05
BERM_WIDTH_M = 0.6
# (cell size m, amplitude m) of the roughness octaves; each is faded out where the mesh is coarser
ROUGHNESS = ((0.10, 0.012), (0.30, 0.014), (0.80, 0.020))


class Terrain:
    def __init__(self, layout: Layout, seed: int):
        rng = np.random.default_rng([seed, 11])
        n = 6
        wavelength = rng.uniform(4.0, 18.0, n)
        direction = rng.uniform(0.0, np.pi, n)
        self._k = (2.0 * np.pi / wavelength)[:, None] * np.stack([np.cos(direction), np.sin(direction)], 1)
        self._phase = rng.uniform(0.0, 2.0 * np.pi, n)
        amp = rng.uniform(0.5, 1.0, n) * wavelength / 18.0
        self._amp = amp * (0.10 / amp.sum())
        self._rows_y = np.asarray(layout.rows_y, np.float64)
        self._x_range = (layout.x_start - 1.0, layout.x_end + 1.0)
        self._seed = int(seed) * 1009 + 17

    def low(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        h = np.zeros(np.broadcast(x, y).shape)
        for (kx, ky), a, p in zip(self._k, self._amp, self._phase):
            h += a * np.sin(kx * x + ky * y + p)
        return h + BERM_M * self.row_strip(x, y)

    def row_strip(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """1 on a tree row line, falling to 0 about a berm width away (and beyond the row ends)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        dy = np.min(np.abs(y[..., None] - self._rows_y), axis=-1)
        across = np.exp(-(dy / BERM_WIDTH_M) ** 2)
        x0, x1 = self._x_range
        along = np.clip(np.minimum(x - x0, x1 - x) + 1.0, 0.0, 1.0)
        return across * along

    def roughness(self, x: np.ndarray, y: np.ndarray, spacing: np.ndarray | float = 0.05) -> np.ndarray:
        """Grass roughness; octaves finer than twice the mesh spacing are faded out (no aliasing)."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        spacing = np.asarray(spacing, np.float64)
        strip = 1.0 + 0.6 * self.row_strip(x, y)
        r = np.zeros(np.broadcast(x, y).shape)
        for k, (cell, amp) in enumerate(ROUGHNESS):
            fade = np.clip(2.0 - spacing / (0.5 * cell), 0.0, 1.0)
            r += amp * fade * (2.0 * value_noise2(x / cell, y / cell, self._seed + k) - 1.0)
        return r * strip

    def height(self, x: np.ndarray, y: np.ndarray, spacing: np.ndarray | float = 0.05) -> np.ndarray:
        return self.low(x, y) + self.roughness(x, y, spacing)
