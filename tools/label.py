#!/usr/bin/env python3
"""Label a sequence's keyframes with the segmenter and the height prior, and score them.

    python tools/label.py SEQUENCE_DIR --out DIR [--traversal train] [--species pear|apple]
                          [--segmenter precomputed|sam3 --sam3-dir DIR --device cuda]
                          [--no-height-prior] [--label-size 240x150]

Keyframes: the pipeline's selector (1.0 m / 15 deg) on the ground-truth poses. Writes
DIR/<stamp>.png (corrected labels at the label resolution, class ids, 255 = ignore) and
DIR/labels.json (per-class IoU and mIoU of the raw and the corrected labels against ground truth:
miou_raw, miou_corrected), and prints the table.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.classes import CLASS_NAMES  # noqa: E402
from arborsplat_ti.data.formats import DatasetError  # noqa: E402
from arborsplat_ti.data.reader import open_sequence  # noqa: E402
from arborsplat_ti.evaluation.semantic import format_metric  # noqa: E402
from arborsplat_ti.segmentation import (  # noqa: E402
    SegmenterUnavailable, for_species, label_sequence, make_segmenter,
)


def parse_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(w), int(h)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="sequence folder (calibration.yaml, train/, val/)")
    ap.add_argument("--out", type=Path, required=True, help="output folder for the label PNGs and labels.json")
    ap.add_argument("--traversal", default="train", help="traversal to label (train or val)")
    ap.add_argument("--species", help="height-prior bands (default: sequence.yaml species)")
    ap.add_argument("--segmenter", default="precomputed", choices=("precomputed", "sam3"))
    ap.add_argument("--sam3-dir", type=Path, help="local facebook/sam3 checkpoint folder (never downloaded)")
    ap.add_argument("--device", default="cpu", help="torch device for SAM 3")
    ap.add_argument("--no-height-prior", action="store_true", help="ablation: raw segmenter labels (with sky)")
    ap.add_argument("--label-size", type=parse_size, default=(240, 150), help="label resolution WxH")
    ap.add_argument("--translation-m", type=float, default=1.0, help="keyframe translation threshold [m]")
    ap.add_argument("--rotation-deg", type=float, default=15.0, help="keyframe rotation threshold [deg]")
    args = ap.parse_args(argv)

    console = Console()
    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(console=console)])
    try:
        sequence = open_sequence(args.sequence)
        species = args.species or sequence.species
        if species is None:
            raise SystemExit(f"error: {args.sequence}/sequence.yaml names no species: pass --species pear|apple")
        try:
            cfg = for_species(species, label_width=args.label_size[0], label_height=args.label_size[1],
                              enabled=not args.no_height_prior)
        except ValueError as exc:
            raise SystemExit(f"error: {exc}") from None
        options = {"model_dir": args.sam3_dir, "device": args.device} if args.segmenter == "sam3" else {}
        segmenter = make_segmenter(args.segmenter, **options)
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console) as bar:
            task = bar.add_task(f"{args.traversal} keyframes", total=None)
            report = label_sequence(sequence, args.out, cfg, segmenter, args.traversal,
                                    args.translation_m, args.rotation_deg,
                                    progress=lambda done, total: bar.update(task, completed=done, total=total))
    except (DatasetError, SegmenterUnavailable) as exc:
        raise SystemExit(f"error: {exc}") from None

    table = Table(title=f"{args.sequence.name} {args.traversal}: {report['keyframes']} keyframes, "
                        f"IoU vs ground truth at {cfg.label_width}x{cfg.label_height}")
    table.add_column("labels")
    for name in CLASS_NAMES:
        table.add_column(name, justify="right")
    table.add_column("mIoU", justify="right")
    for kind in ("raw", "corrected"):
        iou = report[f"iou_{kind}"]
        table.add_row(kind, *(format_metric(iou[n]) for n in CLASS_NAMES), format_metric(report[f"miou_{kind}"]))
    console.print(table)
    console.print(f"planes: {report['plane_status']}")
    print(f"miou_raw {format_metric(report['miou_raw'])}  miou_corrected {format_metric(report['miou_corrected'])}")
    console.print(f"wrote {args.out}/<stamp>.png and {args.out}/labels.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
