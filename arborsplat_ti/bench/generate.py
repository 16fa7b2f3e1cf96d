"""``tools/bench.py generate``: wall time of generating a simulated orchard sequence.

Times `arborsplat_ti.sim.generate.generate` end to end (scene build, rendering of both stereo
images, SGBM, monocular depth, segmenter, LiDAR, and writing every file) for one preset, by
default the issue's figure: 300 train frames at 960x600 plus the default 150 val frames. The
sequence goes to a temporary folder that is removed afterwards unless ``--keep DIR`` is given.
The report has the wall time and this process's CPU time (all threads) with the load average, so
that a run on a busy shared machine can be told from one on an idle one.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from arborsplat_ti.sim.generate import generate
from arborsplat_ti.sim.presets import PRESETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="pear_harvesting", choices=sorted(PRESETS))
    parser.add_argument("--frames", type=int, default=300, help="train frames")
    parser.add_argument("--val-frames", type=int, default=None, help="val frames (default: frames // 2)")
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=min(2, len(os.sched_getaffinity(0))),
                        help="worker processes (default: 2, or 1 on a single core)")
    parser.add_argument("--keep", type=Path, default=None, help="write the sequence here and keep it")


def run(args: argparse.Namespace) -> dict:
    tmp = None
    if args.keep is None:
        tmp = tempfile.mkdtemp(prefix="bench_generate_")
        out = Path(tmp) / "sequence"
    else:
        out = args.keep
    cpu0 = os.times()
    try:
        s = generate(args.preset, out, frames=args.frames, val_frames=args.val_frames, seed=args.seed,
                     width=args.width, height=args.height, overwrite=args.keep is not None, progress=False,
                     jobs=args.jobs)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    cpu1 = os.times()
    frames = sum(t["frames"] for t in s["traversals"].values())
    load = os.getloadavg()
    cpu = sum(getattr(cpu1, k) - getattr(cpu0, k) for k in ("user", "system", "children_user", "children_system"))
    return {
        "preset": s["preset"], "width": s["width"], "height": s["height"], "jobs": args.jobs,
        "train_frames": s["traversals"]["train"]["frames"], "val_frames": s["traversals"]["val"]["frames"],
        "wall_time_s": s["wall_time_s"],
        # CPU seconds of this process and its worker processes (all threads): on a machine shared
        # with other jobs, this over the number of cores estimates the wall time on an idle one
        "cpu_time_s": cpu,
        "per_frame_ms": 1e3 * (s["wall_time_s"] - s["scene_build_s"]) / frames,
        "scene_build_s": s["scene_build_s"],
        "scene_triangles": s["scene_triangles"],
        "stage_time_s": s["timing_s"],
        "cpus": len(os.sched_getaffinity(0)),
        "load_average_1_5_15": list(load),
        "kept": None if args.keep is None else str(args.keep),
    }
