"""Spinning LiDAR (Ouster OS1-64-like) with per-column timing and motion distortion.

- 64 beams evenly spaced over +22.5° .. -22.5° elevation, 1024 columns per turn, 10 Hz.
- Column c is fired at t_c = c / 1024 * 0.1 s after the start of the sweep, from the sensor pose
  at that instant; azimuth starts behind the sensor (180°) and turns clockwise seen from above,
  as an Ouster does. Each return is reported in the sensor frame *at its own firing time*, so a
  scan of a moving robot is distorted exactly as a real one: deskewing needs the per-point `t`.
- The scan's stamp is the start of the sweep; `t` (seconds) is measured from that stamp.
- Range noise: Gaussian, 1.5 cm + 0.1 % of range. Returns are dropped at random (2 %), more at
  grazing incidence and on dark surfaces, and outside 0.3–100 m; the sky returns nothing.
- Intensity: material reflectivity × |cos(incidence)| × 255 with 5 % multiplicative noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import REFLECTIVITY, Orchard
from .trajectory import Trajectory


@dataclass(frozen=True)
class LidarModel:
    beams: int = 64
    columns: int = 1024
    elevation_deg: tuple[float, float] = (22.5, -22.5)   # first (top) and last beam
    rate_hz: float = 10.0
    range_noise_m: float = 0.015
    range_noise_rel: float = 0.001
    dropout: float = 0.02
    min_range_m: float = 0.3
    max_range_m: float = 100.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def directions(self) -> np.ndarray:
        """(columns, beams, 3) unit ray directions in the sensor frame."""
        el = np.deg2rad(np.linspace(self.elevation_deg[0], self.elevation_deg[1], self.beams))
        az = np.pi - 2.0 * np.pi * np.arange(self.columns) / self.columns
        ce = np.cos(el)[None, :]
        return np.stack([np.cos(az)[:, None] * ce, np.sin(az)[:, None] * ce,
                         np.broadcast_to(np.sin(el)[None, :], (self.columns, self.beams))], -1)


@dataclass
class Scan:
    points: np.ndarray     # (N, 3) float32, sensor frame at each point's firing time
    intensity: np.ndarray  # (N,) float32
    t: np.ndarray          # (N,) float32 seconds from the sweep start


class LidarSimulator:
    def __init__(self, orchard: Orchard, model: LidarModel, T_robot_lidar: np.ndarray):
        self.orchard = orchard
        self.model = model
        self.T_robot_lidar = T_robot_lidar
        self._dirs = model.directions()
        self._col_t = np.arange(model.columns) * (model.period_s / model.columns)

    def scan(self, trajectory: Trajectory, t_start: float, rng: np.random.Generator) -> Scan:
        """One sweep starting at `t_start` (seconds of the traversal)."""
        m = self.model
        T = trajectory.poses(t_start + self._col_t) @ self.T_robot_lidar          # (C, 4, 4)
        R, o = T[:, :3, :3], T[:, :3, 3]
        d_world = np.einsum("cij,cbj->cbi", R, self._dirs)                        # (C, B, 3)
        rays = np.empty((m.columns, m.beams, 6), np.float32)
        rays[..., :3] = o[:, None, :]
        rays[..., 3:] = d_world
        hits = self.orchard.cast(rays.reshape(-1, 6))
        r = hits.t.astype(np.float64)
        n = len(r)
        mat = self.orchard.mesh.tri_material[hits.prim]
        refl = REFLECTIVITY[mat]
        cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, rays.reshape(-1, 6)[:, 3:]))
        p_drop = m.dropout + 0.25 * (1.0 - cos_inc) ** 6 + 0.05 * (refl < 0.3)
        r_noisy = r + rng.normal(0.0, 1.0, n) * (m.range_noise_m + m.range_noise_rel * np.where(hits.hit, r, 0.0))
        keep = hits.hit & (rng.random(n) >= p_drop) & (r_noisy > m.min_range_m) & (r_noisy < m.max_range_m)
        dirs = np.broadcast_to(self._dirs, (m.columns, m.beams, 3)).reshape(-1, 3)
        pts = dirs[keep] * r_noisy[keep, None]
        inten = refl[keep] * cos_inc[keep] * 255.0 * (1.0 + 0.05 * rng.standard_normal(int(keep.sum())))
        t = np.broadcast_to(self._col_t[:, None], (m.columns, m.beams)).reshape(-1)[keep]
        return Scan(points=pts.astype(np.float32), intensity=np.clip(inten, 0, None).astype(np.float32),
                    t=t.astype(np.float32))
