"""``tools/bench.py odometry``: keyframe ATE and time per scan of the LiDAR odometry on a test bench.

    python tools/bench.py odometry [--variants a,b] [--set odometry.backend=gicp ...] [--cache DIR] [--out FILE]

The bench is orchards the generator builds with options the odometry was not tuned on
(sim/options.py), plus a room and a street (sim/spaces.py). Each variant is "tuned" (the defaults
of OdometryConfig were chosen looking at it) or "held-out" (only measured). Scans are simulated
LiDAR-only (generate.SimWorld: the same scans the generator writes, no cameras) once and kept in
`--cache`; keyframes are the inline-camera frames the selector picks (1 m / 15 deg) on the
odometry's interpolated poses, scored by ATE (SE(3) Umeyama, per traversal) against the ground
truth at their stamps, as tools/track.py does. Orchard variants run both traversals: train and
val, the reversed pass (the route the other way round, 0.3 m beside it). The report also has the
odometry's summary per traversal (settings in use, degenerate scans) and the load average, since
time per scan on a shared machine is not time per scan on a quiet one.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..config import load_run_config
from ..evaluation.trajectory import absolute_trajectory_error, path_length
from ..keyframes import KeyframeSelector
from ..odometry import LidarOdometry, OdometryConfig
from ..sim.generate import GENERATOR_VERSION, SimWorld
from ..sim.options import SimOptions
from ..sim.spaces import SPACES, SPACES_VERSION, SpaceWorld


@dataclass(frozen=True)
class Variant:
    name: str
    role: str                  # "tuned" or "held-out"
    scene: str                 # a preset (species_stage) or a space of sim.spaces
    frames: int                # train scans (a space: its only traversal)
    val_frames: int = 0        # orchards: val scans
    options: SimOptions = field(default_factory=SimOptions)
    seed: int = 0              # the generator's (scene, route wobble)


FOREIGN = SimOptions(lidar_beams=32, crown="ellipsoid", crown_roughness_m=0.15)
VARIANTS = [
    Variant("pear_harvesting", "tuned", "pear_harvesting", 120, 60),
    Variant("apple_dormancy", "tuned", "apple_dormancy", 120, 60),
    Variant("ellipsoid_32beam", "tuned", "pear_flowering", 120, 60, FOREIGN),
    Variant("fast_2mps", "tuned", "apple_harvesting", 120, 60, SimOptions(speed_mps=2.0)),
    Variant("room", "tuned", "room", 150),
    Variant("apple_flowering", "held-out", "apple_flowering", 120, 60),
    Variant("apple_harvesting", "held-out", "apple_harvesting", 120, 60),
    Variant("pear_dormancy", "held-out", "pear_dormancy", 120, 60),
    Variant("pear_flowering", "held-out", "pear_flowering", 120, 60),
    Variant("beams16", "held-out", "pear_harvesting", 120, 60, SimOptions(lidar_beams=16, lidar_elevation_deg=(15.0, -15.0))),
    Variant("beams128", "held-out", "apple_flowering", 80, 40, SimOptions(lidar_beams=128)),
    Variant("smooth_crowns_32beam", "held-out", "apple_dormancy", 120, 60,
            SimOptions(lidar_beams=32, crown="ellipsoid", crown_roughness_m=0.04)),
    Variant("narrow_rows_tight_turn", "held-out", "apple_harvesting", 120, 60,
            SimOptions(row_spacing_m=2.8, turn_radius_m=0.9)),
    Variant("slow_0.5mps", "held-out", "pear_dormancy", 120, 60, SimOptions(speed_mps=0.5)),
    Variant("street", "held-out", "street", 150),
    # Held out from the halves' deskewing, which was chosen looking at the street above: another
    # street (buildings, cars, wobble phases) and 62 m, through its left turn.
    Variant("street_seed2_turn", "held-out", "street", 250, seed=2),
    # Looked at by nothing before it was measured: a third street, through the same turn.
    Variant("street_seed4_turn", "held-out", "street", 250, seed=4),
]
BY_NAME = {v.name: v for v in VARIANTS}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variants", default=",".join(BY_NAME), help="comma-separated names (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. odometry.voxel_size=auto (repeatable)")
    p.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                   / "arborsplat_ti" / "odometry_bench", help="simulated scans are kept here")


def _key(v: Variant) -> str:
    spec = {**asdict(v), "generator": GENERATOR_VERSION}
    spec.pop("role")
    if spec["seed"] == 0:
        spec.pop("seed")   # the keys of the variants made before seeds were a field
    if v.scene in SPACES:
        spec["spaces"] = SPACES_VERSION
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def _simulate(v: Variant, path: Path) -> None:
    """Simulate the variant's scans and write, per traversal, one npz: points (M, 3), t (M,),
    counts (S,), scan_ns (S,), camera_ns (F,), gt (F, 4, 4) T_world_robot at the camera stamps."""
    world = (SpaceWorld(v.scene, v.frames, seed=v.seed) if v.scene in SPACES else
             SimWorld.lidar_only(v.scene, v.frames, v.val_frames, seed=v.seed, options=v.options))
    out = {}
    for i, trav in enumerate(world.traversals):
        scans = [world.scan(i, j) for j in range(trav.frames)]
        out.update({f"{trav.name}/points": np.concatenate([s.points for s in scans]),
                    f"{trav.name}/t": np.concatenate([s.t for s in scans]),
                    f"{trav.name}/counts": np.array([len(s.points) for s in scans]),
                    f"{trav.name}/scan_ns": trav.scan_ns[:-1], f"{trav.name}/camera_ns": trav.camera_ns,
                    f"{trav.name}/gt": trav.trajectory.poses(trav.seconds(trav.camera_ns))})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, T_robot_lidar=world.calib.T_robot_lidar, traversals=np.array([t.name for t in world.traversals]),
             **out)
    os.replace(tmp, path)


def track(data, name: str, config: OdometryConfig, T_robot_lidar: np.ndarray) -> dict:
    """Odometry over one cached traversal; keyframes on the camera stamps the track covers."""
    odo = LidarOdometry(config, T_robot_lidar)
    ends = np.cumsum(data[f"{name}/counts"])
    points, t = data[f"{name}/points"], data[f"{name}/t"]
    for stamp, a, b in zip(data[f"{name}/scan_ns"], np.r_[0, ends[:-1]], ends):
        odo.register(int(stamp), points[a:b], t[a:b])
    cams = data[f"{name}/camera_ns"]
    inside = np.array([odo.covers(int(c)) for c in cams])
    poses, gt = odo.poses_at(cams[inside]), data[f"{name}/gt"][inside]
    selector = KeyframeSelector(1.0, 15.0)
    kf = np.array([selector.offer(T) for T in poses])
    ate = absolute_trajectory_error(poses[kf], gt[kf])
    return {"ate_m": round(ate.rmse, 4), "ate_max_m": round(ate.max, 4), "keyframes": int(kf.sum()),
            "path_m": round(path_length(gt), 1), **odo.summary()}


def run(args: argparse.Namespace) -> dict:
    config = load_run_config(None, args.set).odometry
    overrides = {k: v for k, v in config.to_dict().items() if v != OdometryConfig().to_dict()[k]}
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = set(names) - set(BY_NAME)
    if unknown:
        raise SystemExit(f"unknown variants {sorted(unknown)}; known: {', '.join(BY_NAME)}")
    load_before = os.getloadavg()
    rows = []
    for v in (BY_NAME[n] for n in names):
        path = args.cache / f"{v.name}_{_key(v)}.npz"
        if not path.is_file():
            _simulate(v, path)
        with np.load(path) as data:
            T = data["T_robot_lidar"]
            t0 = time.perf_counter()
            per = {str(n): track(data, str(n), config, T) for n in data["traversals"]}
        rows.append({"variant": v.name, "role": v.role, "scene": v.scene, "options": v.options.changed(),
                     "wall_s": round(time.perf_counter() - t0, 1), "traversals": per})
    return {"config": {k: v for k, v in config.to_dict().items() if k in overrides} or "defaults",
            "cpus": len(os.sched_getaffinity(0)), "load_average_1_5_15_before": list(load_before),
            "load_average_1_5_15_after": list(os.getloadavg()), "variants": rows}
