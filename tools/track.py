#!/usr/bin/env python3
"""Track both traversals of a sequence with LiDAR odometry and score them against ground truth.

    python tools/track.py SEQUENCE_DIR --out DIR [--translation-m 1.0] [--rotation-deg 15]
                          [--set voxel_size=0.25 --set fixed_threshold=0.5 ...]

Writes DIR/keyframes_{train,val}.tum, DIR/gt_{train,val}.tum (ground truth at the keyframe
stamps) and DIR/odometry_{train,val}.tum (every scan's pose), and prints the ATE per traversal.
`--set` overrides a field of arborsplat_ti.odometry.OdometryConfig.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import yaml
from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.data.reader import open_sequence  # noqa: E402
from arborsplat_ti.keyframes import track_sequence  # noqa: E402
from arborsplat_ti.odometry import OdometryConfig  # noqa: E402


def parse_overrides(items: list[str]) -> dict:
    values = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        values[key.strip()] = yaml.safe_load(value)  # numbers, true/false, null
    return values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="sequence folder (calibration.yaml, train/, val/)")
    ap.add_argument("--out", type=Path, required=True, help="output folder for the TUM files")
    ap.add_argument("--translation-m", type=float, default=1.0, help="keyframe translation threshold [m]")
    ap.add_argument("--rotation-deg", type=float, default=15.0, help="keyframe rotation threshold [deg]")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an OdometryConfig field (repeatable)")
    args = ap.parse_args(argv)

    console = Console()
    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(console=console)])
    config = OdometryConfig.from_dict({**OdometryConfig().to_dict(), **parse_overrides(args.set)})
    sequence = open_sequence(args.sequence)

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        tasks = {}

        def progress(name, done, total):
            if name not in tasks:
                tasks[name] = bar.add_task(f"{name} scans", total=total)
            bar.update(tasks[name], completed=done)

        results = track_sequence(sequence, config, args.out, args.translation_m, args.rotation_deg, progress)

    table = Table(title=f"{args.sequence.name}: keyframe ATE (RMSE after SE(3) Umeyama, no scale)")
    for col in ("trav", "path m", "scans", "keyframes", "ATE m", "max m", "ms/scan", "pred"):
        table.add_column(col, justify="right")
    for name, tr in results.items():
        ate = tr.ate
        table.add_row(name, f"{tr.gt_path_length_m:.1f}", str(len(tr.scans)), str(len(tr.keyframes)),
                      f"{ate.rmse:.4f}" if ate else "-", f"{ate.max:.4f}" if ate else "-",
                      f"{tr.ms_per_scan:.1f}", str(tr.n_predicted))
    console.print(table)
    for name, tr in results.items():
        print(f"ATE {name}: {tr.ate.rmse:.4f} m" if tr.ate else f"ATE {name}: no ground truth at keyframes")
    console.print(f"wrote {args.out}/keyframes_*.tum, gt_*.tum, odometry_*.tum")
    return 0


if __name__ == "__main__":
    sys.exit(main())
