"""Map an orchard sequence online and evaluate it: ``python tools/map.py [SEQUENCE_DIR] --out RUN_DIR
[--config FILE] [--set key=value ...] [--arch auto|cpu|cuda] [--steps-per-keyframe N | --realtime
[--speed X]] [--rerun FILE.rrd] [--mcap FILE.mcap] [--variant NAME] [--poses odometry|ground-truth]
[--resume]``.

Without SEQUENCE_DIR the built-in demo sequence is generated once (cached under data/) and mapped.
The default config is configs/cpu.yaml (configs/apple.yaml, configs/pear.yaml: species bands;
configs/paper.yaml: paper scale for CUDA); ``--set mapper.budget=2000`` overrides any key.
Runs the pipeline of the paper's Fig. 1 (arborsplat_ti/pipeline.py) and writes RUN_DIR/metrics.json,
report.md, map.ply, semantic_cloud.ply, trajectory_{train,val}.tum, gt_{train,val}.tum. Ctrl-C keeps
what was done; ``--resume`` continues. ``--steps-per-keyframe N`` is the deterministic mode (on the
CPU Taichi and KISS-ICP then run one thread each unless set: their float sums are
order-dependent across threads).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# torch's OpenMP workers otherwise spin after each op and steal the cores from Taichi's threads
# (tests/conftest.py does the same); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.mapping import VARIANTS  # noqa: E402
from arborsplat_ti.pipeline import map_command  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sequence", type=Path, nargs="?", default=None,
                   help="sequence folder (AgriGS layout); default: the built-in demo")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--config", type=Path, default=None, help="run config YAML (default configs/cpu.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. mapper.budget=2000 or species=apple")
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--steps-per-keyframe", type=int, default=None, metavar="N",
                      help="deterministic: N steps per keyframe (default mode, N from the config)")
    mode.add_argument("--realtime", action="store_true",
                      help="optimise each keyframe until the next is due in a replay at the recorded rate")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor for --realtime")
    p.add_argument("--rerun", type=Path, default=None, help="write a rerun recording (.rrd)")
    p.add_argument("--mcap", type=Path, default=None, help="write an MCAP recording (Foxglove JSON schemas)")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="full", help="ablation variant (Table IV)")
    p.add_argument("--poses", choices=["odometry", "ground-truth"], default="odometry")
    p.add_argument("--max-keyframes", type=int, default=None, help="map only the first N training keyframes")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--checkpoint-every-s", type=float, default=None, metavar="S",
                   help="least wall time between checkpoints; default: after every keyframe in the "
                        "deterministic mode, every 60 s with --realtime")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    a = p.parse_args(argv)
    return map_command(a.sequence, a.out, a.config, a.set, a.arch, a.steps_per_keyframe, a.realtime, a.speed,
                       a.rerun, a.mcap, a.variant, a.poses, a.resume, a.max_keyframes, not a.quiet,
                       a.checkpoint_every_s)


if __name__ == "__main__":
    sys.exit(main())
