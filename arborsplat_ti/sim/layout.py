"""Orchard layout: where the rows, alleys, row ends and the boundary are, sized to the route.

World frame: z up, rows run along +x. With the default two alleys, five rows stand at
y = k * row_spacing, k = -1..3. The train traversal drives alley A (between rows 0 and 1,
y = 0.5 s) in +x from x = 0, turns left around the end of row 1 and returns in -x along alley B
(between rows 1 and 2, y = 1.5 s), as in the paper's Fig. 3. The rows end `EXIT_M` before the turn
starts, so the robot leaves the alley before turning; they start `ROWS_BEHIND_M` behind the start
of the route. The leg length adapts to the number of frames: the middle of the turn falls at the
middle of the traversal, with a first leg of at least `min_leg_m`. With the default (1 m) every
sequence of 60 frames or more reaches the turn and 70 frames hold all of it (the shortest ones
start at the row end); with 8 m every frame of a short sequence looks down a real alley (under
~80 frames no turn, all of it from ~140).

A longer route is a serpentine over `alleys` alleys (n + 3 rows, k = -1..n+1): every alley after
the first is driven along the whole row, turning around the row ends at both ends (the west turn
starts `EXIT_M` before the rows' first trees), and the last alley as far as the first leg, so the
rows stay about as long as the route over the number of alleys.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .presets import Species

SPEED_MPS = 1.0          # nominal driving speed
CAMERA_HZ = 10.0
LIDAR_HZ = 10.0
EXIT_M = 1.0             # straight drive between the last post of the rows and the start of the turn
LEG_MIN_M = 1.0          # default shortest first leg: 70 frames hold the whole U-turn
ROWS_BEHIND_M = 6.0      # rows extend this far behind the start of the train route
HEADLAND_M = 7.0         # row ends / outer rows to the hedge
TREELINE_M = 10.0        # hedge to the distant tree line
VAL_OFFSET_M = 0.3       # lateral offset of the val traversal


@dataclass(frozen=True)
class Layout:
    species: Species
    rows_y: np.ndarray       # (5,) row lines, along +x
    x_start: float           # first trees of every row
    x_end: float             # last trees of every row
    leg_m: float             # first straight leg of the train route
    turn_x: float            # x of the U-turn centre (the turn starts here)
    turn_y: float            # y of the U-turn centre (row 1)
    turn_radius_m: float     # train U-turn radius (half the row spacing)
    alley_y: tuple[float, ...]  # centre lines of the alleys the train route drives (A, B, ...)
    hedge: tuple[float, float, float, float]     # x0, x1, y0, y1 of the hedge rectangle
    treeline: tuple[float, float, float, float]  # the distant tree line
    min_leg_m: float = LEG_MIN_M                 # the shortest first leg this layout was planned with
    speed_mps: float = SPEED_MPS                 # nominal driving speed of both traversals

    @property
    def turn_gap_m(self) -> float:
        """Lateral distance the train U-turn covers: alley A to alley B (one row spacing)."""
        return self.species.row_spacing_m

    @property
    def west_turn_x(self) -> float:
        """x where a serpentine's turns at the rows' start begin (the robot heading -x)."""
        return self.x_start - EXIT_M

    @property
    def route_x_range(self) -> tuple[float, float]:
        """x extent of the train route's turns: (west, east) [m]; the west end is the route's
        start where it does not turn there (two alleys)."""
        west = self.west_turn_x - self.turn_radius_m if len(self.alley_y) > 2 else self.x_start
        return west, self.turn_x + self.turn_radius_m


def turn_length(gap_m: float, radius_m: float) -> float:
    """Path length [m] of a U-turn across `gap_m` with arcs of `radius_m` (<= gap / 2): two
    quarter arcs joined by a straight of gap - 2 radius (a half circle when radius = gap / 2)."""
    return math.pi * radius_m + (gap_m - 2.0 * radius_m)


def leg_length(duration_s: float, turn_m: float, speed: float = SPEED_MPS, leg_min: float = LEG_MIN_M,
               alleys: int = 2) -> float:
    """First-leg length of a route over `alleys` alleys with a U-turn `turn_m` long between each two:
    the first and the last alley are driven this far, the ones between along the whole row (this plus
    the `ROWS_BEHIND_M + EXIT_M` behind the route's start). With two alleys the middle of the
    U-turn falls at the middle of the traversal."""
    whole_rows = alleys - 2
    return max(leg_min, (duration_s * speed - (alleys - 1) * turn_m - whole_rows * (ROWS_BEHIND_M + EXIT_M)) / alleys)


def plan_layout(species: Species, train_frames: int, min_leg_m: float = LEG_MIN_M, speed_mps: float = SPEED_MPS,
                turn_radius_m: float | None = None, alleys: int = 2) -> Layout:
    """Rows, alleys and boundary for a train traversal of `train_frames` frames at `speed_mps` whose
    first leg is at least `min_leg_m` long; `turn_radius_m` (default and at most: half the row
    spacing) is the radius of the U-turn's arcs; `alleys` (>= 2) the alleys the route drives."""
    s = species.row_spacing_m
    if alleys < 2:
        raise ValueError(f"alleys must be at least 2, got {alleys}")
    rows_y = np.arange(-1, alleys + 2, dtype=np.float64) * s
    r = 0.5 * s if turn_radius_m is None else float(turn_radius_m)
    if not 0.0 < r <= 0.5 * s:
        raise ValueError(f"turn radius must be in (0, {0.5 * s}] m (half the row spacing), got {r}")
    if not speed_mps > 0:
        raise ValueError(f"speed must be positive, got {speed_mps}")
    leg = leg_length(train_frames / CAMERA_HZ, turn_length(s, r), speed_mps, max(min_leg_m, EXIT_M), alleys)
    x_end = leg - EXIT_M
    x_start = -ROWS_BEHIND_M
    hedge = (x_start - HEADLAND_M, leg + r + HEADLAND_M, rows_y[0] - HEADLAND_M, rows_y[-1] + HEADLAND_M)
    treeline = (hedge[0] - TREELINE_M, hedge[1] + TREELINE_M, hedge[2] - TREELINE_M, hedge[3] + TREELINE_M)
    return Layout(species=species, rows_y=rows_y, x_start=x_start, x_end=x_end, leg_m=leg, turn_x=leg,
                  turn_y=float(rows_y[2]), turn_radius_m=r, alley_y=tuple(0.5 * s + k * s for k in range(alleys)),
                  hedge=hedge,
                  treeline=treeline, min_leg_m=float(min_leg_m), speed_mps=float(speed_mps))
