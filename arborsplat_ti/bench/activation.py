"""Activation on a long route's map: the last keyframes' active/dormant swaps replayed on a kept run.

    python tools/bench.py activation --run RUN [--keyframes 25]

RUN is a finished run folder with its checkpoint and spill folder (e.g. `tools/bench.py route
--keep RUN`). The run's final checkpoint is loaded into a mapper with the run's configuration,
its spill folder copied into a temporary one (the run is not changed), and the last N training
keyframes (trajectory_train.tum, the sequence's frames) each activate the map again:
`GaussianStore.activate` with the keyframe's stereo points and visible space, as the run did
(without the keyframe's LiDAR returns, which the run adds to the points). A resumed map starts
with every dormant block on disk, so the first activation reads what its view meets; the median
leaves it out. Reports, as JSON: seconds per activation (median, every one), Gaussians brought
back and blocks tested per activation (medians), block files read and written and their bytes
by the first activation and per activation after it (means), and the most dormant rows in RAM at once
(`DormantSet.ram_bytes_peak`).
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

from ..configtree import update
from ..data.reader import open_sequence
from ..evaluation.trajectory import read_tum
from ..mapping.config import MapperConfig
from ..mapping.map_io import load_checkpoint
from ..mapping.mapper import Mapper
from ..mapping.views import prepare_view


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", type=Path, required=True, help="a finished run folder with checkpoint.pt and dormant/")
    p.add_argument("--keyframes", type=int, default=25, help="how many of the last training keyframes to replay")


def run(args) -> dict:
    run_dir: Path = args.run
    for need in ("run.json", "checkpoint.pt", "trajectory_train.tum"):
        if not (run_dir / need).is_file():
            raise FileNotFoundError(f"{run_dir / need}: missing (a finished run folder with its checkpoint is needed)")
    if args.keyframes < 2:
        raise ValueError(f"--keyframes must be at least 2, got {args.keyframes}")
    info = json.loads((run_dir / "run.json").read_text())
    cfg = update(MapperConfig(), info["config"]["mapper"], "mapper.")
    stamps, poses = read_tum(run_dir / "trajectory_train.tum")
    frames = {f.stamp_ns: f for f in open_sequence(info["sequence"]).train.inline_frames}
    with tempfile.TemporaryDirectory(prefix="arborsplat_activation_") as tmp:
        spill = Path(tmp) / "dormant"
        if (run_dir / "dormant").is_dir():
            shutil.copytree(run_dir / "dormant", spill)
        mapper = Mapper(cfg, "cpu", spill_dir=spill)
        mapper.load_state_dict(load_checkpoint(run_dir / "checkpoint.pt")["mapper"])
        store, dormant = mapper.store, mapper.store.dormant
        seconds, back, tested, io = [], [], [], []
        for stamp, T_world_robot in list(zip(stamps, poses))[-args.keyframes:]:
            frame = frames[int(stamp)]
            view = prepare_view(frame, T_world_robot @ frame.camera.T_robot_cam, None, cfg, torch.device("cpu"))
            frame.release()
            before = dict(dormant.io)
            t0 = time.perf_counter()
            stats = store.activate(view.points_world, view.visible)
            seconds.append(time.perf_counter() - t0)
            back.append(stats.reactivated)
            tested.append(stats.blocks_tested)
            io.append({k: dormant.io[k] - before[k] for k in before})
    later = io[1:]
    return {
        "benchmark": "activation", "run": str(run_dir), "keyframes": len(seconds),
        "n_gaussians": len(store), "n_active_end": store.n_active, "dormant_blocks": len(dormant.blocks),
        "activate_s_median": statistics.median(seconds[1:]), "activate_s": [round(s, 4) for s in seconds],
        "reactivated_median": statistics.median(back), "blocks_tested_median": statistics.median(tested),
        "first_activation_io": io[0],
        "per_activation_after_first": {k: sum(d[k] for d in later) / len(later) for k in later[0]},
        "ram_bytes_peak": dormant.ram_bytes_peak,
    }
