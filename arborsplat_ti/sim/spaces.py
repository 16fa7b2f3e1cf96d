"""Two non-orchard scenes for the odometry bench: an indoor room and a town street.

Both are boxes and cylinders on a flat floor, swept by the same simulated LiDAR as the orchard
(lidar.py, mounted as on the robot, rig.py) along a route driven like the orchard robot's
(trajectory.py: speed variation, lateral and yaw wobble). `SpaceWorld` offers what the bench
reads from `generate.SimWorld`: `traversals` (routes and stamps), `calib.T_robot_lidar` and
`scan(trav_index, j)`; it has one traversal, "train".

- room: 7 m x 5 m x 2.8 m with 14 pieces of furniture (tables, shelves, cabinets, two pillars);
  ranges 0.3-6 m. The robot drives a rounded rectangle at 0.5 m/s.
- street: a 16 m wide street between blocks of buildings (6-20 m high) with parked cars and
  poles, a crossing street at x = 46 m; ranges to 60 m and beyond. Straight 40 m, a left turn of
  radius 8 m into the crossing street, at 2.5 m/s. No car is parked within `ROUTE_CLEARANCE_M`
  of the route (a kerb in the intersection is on the turn's arc).
"""
from __future__ import annotations

import math

import numpy as np

from . import meshes as M
from .generate import CAMERA_OFFSET_NS, PERIOD_NS, T0_NS, LidarWorld, Traversal
from .lidar import LidarModel, LidarSimulator
from .rig import make_calibration
from .scene import Hits, Material, cast_rays, raycasting_scene
from .trajectory import Route, Segment, Trajectory


class FlatGround:
    """The floor the wheels follow: z = 0 everywhere (the interface of terrain.Terrain.low)."""

    def low(self, x, y) -> np.ndarray:
        return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)


class MeshScene:
    """A triangle mesh to ray-cast (what LidarSimulator needs of an Orchard)."""

    def __init__(self, mesh: M.Mesh):
        self.mesh = mesh
        self.scene = raycasting_scene(mesh)

    def cast(self, rays: np.ndarray) -> Hits:
        return cast_rays(self.scene, rays)


def _boxes(b: M.MeshBuilder, boxes: np.ndarray) -> None:
    """Boxes (K, 6) as lo x, y, z, hi x, y, z [m], all of one material."""
    for lo_hi in boxes:
        v, f = M.box(lo_hi[:3], lo_hi[3:])
        b.add(v, f, (0.5, 0.5, 0.5), 255, Material.WALL, 0)


def _poles(b: M.MeshBuilder, xy: np.ndarray, radius: float, height: float) -> None:
    z = np.linspace(0.0, height, 8)
    pts = np.concatenate([np.repeat(xy[:, None, :], len(z), 1), np.broadcast_to(z[None, :, None], (len(xy), len(z), 1))], 2)
    v, f = M.tubes(pts, np.full(pts.shape[:2], radius), 12, cap=True)
    b.add(v, f, (0.5, 0.5, 0.5), 255, Material.POST, 0)


def room_mesh(rng: np.random.Generator) -> M.Mesh:
    b = M.MeshBuilder()
    L, W, H, t = 7.0, 5.0, 2.8, 0.1
    walls = [(-t, -t, -t, L + t, W + t, 0.0), (-t, -t, H, L + t, W + t, H + t),       # floor, ceiling
             (-t, -t, 0, 0, W + t, H), (L, -t, 0, L + t, W + t, H), (0, -t, 0, L, 0, H), (0, W, 0, L, W + t, H)]
    furniture = []
    for _ in range(12):  # against the walls and in the corners: tables, shelves, cabinets
        w, d, h = rng.uniform(0.4, 1.6), rng.uniform(0.3, 0.8), rng.uniform(0.4, 2.0)
        side = rng.integers(4)
        u = rng.uniform(0.3, (L if side < 2 else W) - 1.9)
        x, y = ((u, 0.0), (u, W - d), (0.0, u), (L - d, u))[side]
        sx, sy = (w, d) if side < 2 else (d, w)
        furniture.append((x, y, 0.0, x + sx, y + sy, h))
    _boxes(b, np.array(walls + furniture))
    _poles(b, np.array([[2.6, 2.5], [4.4, 2.5]]), 0.15, H)
    return b.build()


def room_route() -> Route:
    """Rounded rectangle around the pillars: 3.4 m x 1.6 m straights, corner radius 0.6 m."""
    r, a, c = 0.6, 3.4, 1.6
    x0, y0 = 1.8, 1.1
    return Route([Segment(x0, y0, 0.0, a, 0.0), Segment(x0 + a, y0, 0.0, 0.5 * math.pi * r, 1 / r),
                  Segment(x0 + a + r, y0 + r, 0.5 * math.pi, c, 0.0),
                  Segment(x0 + a + r, y0 + r + c, 0.5 * math.pi, 0.5 * math.pi * r, 1 / r),
                  Segment(x0 + a, y0 + 2 * r + c, math.pi, a, 0.0),
                  Segment(x0, y0 + 2 * r + c, math.pi, 0.5 * math.pi * r, 1 / r),
                  Segment(x0 - r, y0 + r + c, 1.5 * math.pi, c, 0.0),
                  Segment(x0 - r, y0 + r, 1.5 * math.pi, 0.5 * math.pi * r, 1 / r),
                  Segment(x0, y0, 2 * math.pi, a, 0.0)])


SPACES_VERSION = 2           # 2: no car on the street route (the bench's cached scans are keyed by it)
ROUTE_CLEARANCE_M = 1.5      # the robot's half width, its lateral wobble and a margin


def _clear_of(route: Route, boxes: np.ndarray, clearance_m: float) -> np.ndarray:
    """(K,) whether each (K, 6) box's footprint is farther than `clearance_m` from the route's
    centre line (sampled every 0.1 m)."""
    x, y, _ = route.sample(np.arange(0.0, route.starts[-1], 0.1))
    gap_x = np.maximum(np.maximum(boxes[:, None, 0] - x[None], x[None] - boxes[:, None, 3]), 0.0)
    gap_y = np.maximum(np.maximum(boxes[:, None, 1] - y[None], y[None] - boxes[:, None, 4]), 0.0)
    return np.hypot(gap_x, gap_y).min(axis=1) > clearance_m


def street_mesh(rng: np.random.Generator) -> M.Mesh:
    """Blocks of 30 m between streets 16 m wide, along x (y = 0) and y (x = 46 m)."""
    b = M.MeshBuilder()
    ground = np.array([(-80.0, -80.0, -0.2, 160.0, 160.0, 0.0)])
    houses, cars = [], []
    for bx in (-46.0, 0.0, 46.0, 92.0):
        for by in (-46.0, 0.0, 46.0, 92.0):
            x0, y0 = bx + 8.0, by + 8.0  # the block spans [x0, x0 + 30] x [y0, y0 + 30]
            for k in range(4):  # one to three buildings along each side of the block, random gaps
                u = 0.0
                while u < 26.0:
                    length, depth, height = rng.uniform(6, 14), rng.uniform(6, 10), rng.uniform(6, 20)
                    end = min(u + length, 30.0)
                    x, y = ((x0 + u, y0), (x0 + u, y0 + 30 - depth), (x0, y0 + u), (x0 + 30 - depth, y0 + u))[k]
                    sx, sy = (end - u, depth) if k < 2 else (depth, end - u)
                    houses.append((x, y, 0.0, x + sx, y + sy, height))
                    u = end + rng.uniform(1.0, 6.0)
    for _ in range(40):  # parked cars along the kerbs of both streets
        along, side = rng.uniform(-40, 140), rng.choice([-5.5, 5.5])
        x, y = (along, side) if rng.random() < 0.5 else (46.0 + side, along)
        sx, sy = (4.2, 1.8) if abs(y) == 5.5 else (1.8, 4.2)
        cars.append((x - sx / 2, y - sy / 2, 0.0, x + sx / 2, y + sy / 2, 1.5))
    cars = np.array(cars)
    _boxes(b, np.concatenate([ground, np.array(houses), cars[_clear_of(street_route(), cars, ROUTE_CLEARANCE_M)]]))
    s = np.arange(-40.0, 140.0, 12.0)
    poles = np.concatenate([np.c_[s, np.full_like(s, 7.2)], np.c_[s, np.full_like(s, -7.2)],
                            np.c_[np.full_like(s, 38.8), s], np.c_[np.full_like(s, 53.2), s]])
    _poles(b, poles, 0.12, 6.0)
    return b.build()


def street_route() -> Route:
    r = 8.0
    return Route([Segment(0.0, -2.0, 0.0, 46.0 - 2.0 - r, 0.0),
                  Segment(46.0 - 2.0 - r, -2.0, 0.0, 0.5 * math.pi * r, 1 / r),
                  Segment(46.0 - 2.0, -2.0 + r, 0.5 * math.pi, 100.0, 0.0)])


SPACES = {"room": (room_mesh, room_route, 0.5), "street": (street_mesh, street_route, 2.5)}


class SpaceWorld(LidarWorld):
    """One traversal of `frames` scans through a space of SPACES, swept by a 64-beam LiDAR."""

    def __init__(self, name: str, frames: int, seed: int = 0, lidar: LidarModel = LidarModel()):
        mesh_fn, route_fn, speed = SPACES[name]
        rng = np.random.default_rng([seed, 91])
        self.seed = seed
        self.scene = MeshScene(mesh_fn(rng))
        self.calib = make_calibration(64, 40)
        k = np.arange(frames + 1, dtype=np.int64)
        trajectory = Trajectory(route_fn(), FlatGround(), seed, speed)
        self.traversals = [Traversal("train", 0, trajectory, frames, T0_NS, T0_NS + k * PERIOD_NS,
                                     T0_NS + CAMERA_OFFSET_NS + k[:-1] * PERIOD_NS)]
        self.lidar = LidarSimulator(self.scene, lidar, self.calib.T_robot_lidar)
