"""Run the paper's experiments on generated sequences and write markdown tables:
``python tools/experiments.py {ablations,presets} --out DIR [--repeats 3] [--config FILE] [--set k=v ...]
[--steps-per-keyframe N] [--frames 150 --val-frames 75 --width 480 --height 300] [--arch ...]``.

ablations: pear harvesting, the full system and each Table IV variant; presets: the six species x
stage sequences with the full system. Finished runs are reused, so an interrupted study continues.
See arborsplat_ti/experiments.py.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# torch's OpenMP workers otherwise spin and starve Taichi (tests/conftest.py); before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", "1")   # deterministic runs (see tools/map.py)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.experiments import ABLATIONS, run_experiments_command  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", choices=["ablations", "presets"])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--config", type=Path, default=None, help="run config (default configs/cpu.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--steps-per-keyframe", type=int, default=None)
    p.add_argument("--variants", nargs="+", default=list(ABLATIONS))
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--val-frames", type=int, default=75)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=300)
    p.add_argument("--data-root", type=Path, default=Path("data/experiments"))
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    a = p.parse_args(argv)
    print(run_experiments_command(a.study, a.out, a.config, a.set, a.steps_per_keyframe, a.repeats, a.arch,
                                  a.data_root, a.frames, a.val_frames, a.width, a.height, tuple(a.variants)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
