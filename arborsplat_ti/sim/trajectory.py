"""Robot motion: alley -> U-turn at the row end -> next alley (-> U-turn at the other end -> ...,
over the layout's alleys), at about 1 m/s with small wobble.

A route is a chain of straight and circular segments in the ground plane. Along it the robot
drives at 1 m/s (±3 % slow speed variation), with a lateral wobble (6 cm over ~7 m plus 2.5 cm over
~2.3 m) and a crab/yaw wobble (±0.8°); its height, pitch and roll follow the smooth ground under
its four wheels (0.7 m × 0.6 m track), plus a 0.1° vibration. `Trajectory.poses(t)` gives
T_world_robot (robot x forward, y left, z up; origin on the ground between the wheels) at any
time t in seconds from the start of the traversal, vectorised, so every LiDAR column and every
camera exposure gets the pose at its own time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .layout import SPEED_MPS, VAL_OFFSET_M, Layout, leg_length, turn_length
from .terrain import Terrain

WHEEL_HALF_BASE = 0.35
VAL_LEG_MIN_M = 6.0
WHEEL_HALF_TRACK = 0.30


@dataclass(frozen=True)
class Segment:
    x: float
    y: float
    heading: float
    length: float
    curvature: float  # 0 for a straight segment, +1/r turns left


class Route:
    def __init__(self, segments: list[Segment]):
        self.segments = segments
        self.starts = np.concatenate([[0.0], np.cumsum([s.length for s in segments])])

    def sample(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length -> x, y, heading (beyond the end, the last segment continues)."""
        s = np.asarray(s, np.float64)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, len(self.segments) - 1)
        x = np.empty_like(s)
        y = np.empty_like(s)
        th = np.empty_like(s)
        for i, seg in enumerate(self.segments):
            m = k == i
            if not m.any():
                continue
            u = s[m] - self.starts[i]
            if seg.curvature == 0.0:
                x[m] = seg.x + u * math.cos(seg.heading)
                y[m] = seg.y + u * math.sin(seg.heading)
                th[m] = seg.heading
            else:
                c = seg.curvature
                a = seg.heading + c * u
                x[m] = seg.x + (np.sin(a) - math.sin(seg.heading)) / c
                y[m] = seg.y - (np.cos(a) - math.cos(seg.heading)) / c
                th[m] = a
        return x, y, th


def u_turn(x: float, y: float, gap: float, r: float, side: float, heading: float = 0.0) -> list[Segment]:
    """Segments of a U-turn from (x, y) heading `heading` to the point `gap` to its side (side +1: to
    the left, a left turn), heading back: one half circle when r = gap / 2, else quarter arc,
    straight, quarter arc."""
    c = side / r
    if 2.0 * r == gap:
        return [Segment(x, y, heading, math.pi * r, c)]
    fx, fy = math.cos(heading), math.sin(heading)        # forward
    lx, ly = -fy, fx                                     # left
    return [Segment(x, y, heading, 0.5 * math.pi * r, c),
            Segment(x + r * fx + side * r * lx, y + r * fy + side * r * ly, heading + side * 0.5 * math.pi,
                    gap - 2.0 * r, 0.0),
            Segment(x + r * fx + side * (gap - r) * lx, y + r * fy + side * (gap - r) * ly,
                    heading + side * 0.5 * math.pi, 0.5 * math.pi * r, c)]


def train_route(layout: Layout) -> Route:
    """Alley A in +x from x = 0 to the row end, a left U-turn into alley B, and on over the layout's
    alleys: each further alley driven along the whole row, turning around the row ends at both ends
    (always towards the next alley, +y); the last one straight on past the end of the traversal."""
    r, gap = layout.turn_radius_m, layout.turn_gap_m
    alleys = layout.alley_y
    east, west = layout.turn_x, layout.west_turn_x
    segments = [Segment(0.0, alleys[0], 0.0, layout.leg_m, 0.0)]
    for k in range(1, len(alleys)):
        eastwards = k % 2 == 0          # the heading along alley k
        end = west if eastwards else east
        heading = math.pi if eastwards else 0.0
        segments += u_turn(end, alleys[k - 1], gap, r, -1.0 if eastwards else 1.0, heading)
        last = k == len(alleys) - 1
        length = layout.leg_m + 20.0 if last else east - west
        segments.append(Segment(end, alleys[k], 0.0 if eastwards else math.pi, length, 0.0))
    return Route(segments)


def val_route(layout: Layout, frames: int, rate_hz: float) -> Route:
    """The train route reversed (alley B in +x, right turn, alley A in -x), offset 0.3 m outwards
    (to the driver's left), centred on the turn; its first leg is at least half the train route's
    minimum (at most VAL_LEG_MIN_M)."""
    r = layout.turn_radius_m + VAL_OFFSET_M
    gap = layout.turn_gap_m + 2 * VAL_OFFSET_M
    yb = layout.turn_y + 0.5 * gap
    leg_min = min(VAL_LEG_MIN_M, 0.5 * layout.min_leg_m)
    leg = min(leg_length(frames / rate_hz, turn_length(gap, r), layout.speed_mps, leg_min=leg_min),
              layout.turn_x - layout.x_start)
    x0 = layout.turn_x - leg
    return Route([
        Segment(x0, yb, 0.0, leg, 0.0),
        *u_turn(layout.turn_x, yb, gap, r, -1.0),
        Segment(layout.turn_x, yb - gap, math.pi, leg + 20.0, 0.0),
    ])


def _rot_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(yaw.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


class Trajectory:
    def __init__(self, route: Route, terrain: Terrain, seed: int, speed: float = SPEED_MPS):
        rng = np.random.default_rng([seed, 71])
        self.route = route
        self.terrain = terrain
        self.speed = speed
        self._v_phase = rng.uniform(0, 2 * np.pi)
        self._lat = [(0.06, rng.uniform(6.0, 8.0), rng.uniform(0, 2 * np.pi)),
                     (0.025, rng.uniform(2.0, 2.6), rng.uniform(0, 2 * np.pi))]
        self._yaw = (np.deg2rad(0.8), rng.uniform(2.8, 3.6), rng.uniform(0, 2 * np.pi))
        self._vib = (np.deg2rad(0.1), rng.uniform(1.5, 2.0), rng.uniform(0, 2 * np.pi))

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        """s(t) = v (t + 0.03 * P/(2 pi) * (cos(phi) - cos(2 pi t / P + phi))), P = 7 s."""
        t = np.asarray(t, np.float64)
        P = 7.0
        w = 2 * np.pi / P
        return self.speed * (t + 0.03 / w * (math.cos(self._v_phase) - np.cos(w * t + self._v_phase)))

    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_world_robot (N, 4, 4) at times t (seconds from the start of the traversal)."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        s = self.arc_length(t)
        x, y, th = self.route.sample(s)
        d = np.zeros_like(s)
        dd = np.zeros_like(s)
        for a, lam, ph in self._lat:
            k = 2 * np.pi / lam
            d += a * np.sin(k * s + ph)
            dd += a * k * np.cos(k * s + ph)
        a, lam, ph = self._yaw
        yaw = th + np.arctan(dd) + a * np.sin(2 * np.pi * s / lam + ph)
        px = x - d * np.sin(th)
        py = y + d * np.cos(th)
        cy, sy = np.cos(yaw), np.sin(yaw)
        wheel = {}
        for name, (fx, fy) in {"fl": (1, 1), "fr": (1, -1), "rl": (-1, 1), "rr": (-1, -1)}.items():
            wx = px + cy * fx * WHEEL_HALF_BASE - sy * fy * WHEEL_HALF_TRACK
            wy = py + sy * fx * WHEEL_HALF_BASE + cy * fy * WHEEL_HALF_TRACK
            wheel[name] = self.terrain.low(wx, wy)
        front = 0.5 * (wheel["fl"] + wheel["fr"])
        rear = 0.5 * (wheel["rl"] + wheel["rr"])
        left = 0.5 * (wheel["fl"] + wheel["rl"])
        right = 0.5 * (wheel["fr"] + wheel["rr"])
        va, vf, vp = self._vib
        pitch = np.arctan2(rear - front, 2 * WHEEL_HALF_BASE) + va * np.sin(2 * np.pi * vf * t + vp)
        roll = np.arctan2(left - right, 2 * WHEEL_HALF_TRACK)
        pz = 0.5 * (front + rear)
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = _rot_zyx(yaw, pitch, roll)
        T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = px, py, pz
        T[:, 3, 3] = 1.0
        return T


def path_length(T: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
