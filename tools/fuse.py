#!/usr/bin/env python3
"""Build the semantic point cloud of a sequence with the fusion helper, and score it.

    python tools/fuse.py SEQUENCE_DIR --out DIR [--species pear|apple] [--no-overshoot-gate]
                         [--no-height-gate] [--beta 0.5] [--score-radius-m 0.05] [--threads 1]

Both traversals' keyframes (1.0 m / 15 deg on ground-truth poses) with their corrected labels
(precomputed segmenter scores + height prior) go through the helper process. Writes
DIR/semantic_cloud.ply (fused), DIR/semantic_cloud_naive.ply (first-view transfer) and
DIR/cloud_metrics.json (cloud_struct_miou_naive, cloud_struct_miou_fused, per-class IoU, ...),
and prints the comparison.
"""
from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.classes import CLASS_NAMES, STRUCTURAL_CLASSES  # noqa: E402
from arborsplat_ti.data.reader import open_sequence  # noqa: E402
from arborsplat_ti.evaluation.semantic import format_metric  # noqa: E402
from arborsplat_ti.fusion import FusionConfig, fuse_sequence  # noqa: E402
from arborsplat_ti.segmentation import for_species  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="sequence folder (calibration.yaml, train/, val/)")
    ap.add_argument("--out", type=Path, required=True, help="output folder for the clouds and cloud_metrics.json")
    ap.add_argument("--species", help="height-prior bands (default: sequence.yaml species)")
    ap.add_argument("--beta", type=float, default=FusionConfig.beta, help="class-share exponent of eq. 5")
    ap.add_argument("--no-overshoot-gate", action="store_true", help="ablation: keep trunk observations behind mono depth")
    ap.add_argument("--no-height-gate", action="store_true", help="ablation: no eq. 6 relabelling")
    ap.add_argument("--score-radius-m", type=float, default=0.05,
                    help="voxel footprint radius for scoring (0: one pixel per voxel centre)")
    ap.add_argument("--threads", type=int, default=1, help="CPU threads of the helper process")
    args = ap.parse_args(argv)

    console = Console()
    logging.basicConfig(level=logging.WARNING, format="%(message)s", handlers=[RichHandler(console=console)])
    sequence = open_sequence(args.sequence)
    species = args.species or sequence.species
    if species is None:
        raise SystemExit(f"{args.sequence}/sequence.yaml names no species: pass --species pear|apple")
    cfg = replace(FusionConfig(), beta=args.beta, overshoot_gate=not args.no_overshoot_gate,
                  height_gate=not args.no_height_gate)

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        tasks: dict[str, int] = {}

        def progress(traversal: str, done: int, total: int) -> None:
            if traversal not in tasks:
                tasks[traversal] = bar.add_task(f"{traversal} keyframes", total=total)
            bar.update(tasks[traversal], completed=done)

        m = fuse_sequence(sequence, args.out, cfg, for_species(species), threads=args.threads,
                          score_radius_m=args.score_radius_m, progress=progress)

    table = Table(title=f"{args.sequence.name}: semantic cloud of {m['keyframes_fused']} keyframes "
                        f"(coverage naive {100 * m['coverage_naive']:.1f} %, fused {100 * m['coverage_fused']:.1f} %)")
    table.add_column("cloud")
    for c in STRUCTURAL_CLASSES:
        table.add_column(CLASS_NAMES[c], justify="right")
    table.add_column("struct. mIoU", justify="right")
    for name in ("naive", "fused"):
        iou = m[f"cloud_iou_{name}"]
        table.add_row(name, *(format_metric(iou[CLASS_NAMES[c]]) for c in STRUCTURAL_CLASSES),
                      format_metric(m[f"cloud_struct_miou_{name}"]))
    console.print(table)
    console.print(f"one pixel per voxel centre: struct. mIoU naive {format_metric(m['cloud_struct_miou_naive_point'])}, "
                  f"fused {format_metric(m['cloud_struct_miou_fused_point'])} (coverage {100 * m['coverage_fused_point']:.1f} %)")
    t = m["fusion_ms_per_keyframe"]
    obs = m["fused_observations_per_voxel"]
    console.print(f"fusion: {m['voxels_fused']} voxels ({format_metric(obs['mean'])} observing keyframes each on average, "
                  f"{format_metric(obs['single_share'])} of them seen by one), {m['overshoot_discarded']} of {m['trunk_observations']} "
                  f"trunk depth samples gated, {m['height_gate']['relabelled']} voxels height-gated; "
                  f"{t['median']:.0f} ms per keyframe (median, max {t['max']:.0f} ms)")
    console.print(f"wrote {args.out}/semantic_cloud.ply, semantic_cloud_naive.ply, cloud_metrics.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
