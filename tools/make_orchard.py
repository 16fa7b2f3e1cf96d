#!/usr/bin/env python3
"""Generate a simulated orchard sequence with full ground truth (docs/dataset.md).

    python tools/make_orchard.py --preset pear_harvesting --out data/sim/pear_harvesting
    python tools/make_orchard.py --demo --out data        # the README's small default sequence
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.sim.generate import demo_path, generate  # noqa: E402
from arborsplat_ti.sim.layout import LEG_MIN_M  # noqa: E402
from arborsplat_ti.sim.presets import DEMO, PRESETS  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), help="species_stage")
    ap.add_argument("--out", required=True, type=Path, help="sequence folder (with --demo: the folder to put it in)")
    ap.add_argument("--frames", type=int, default=300, help="train camera frames (and LiDAR scans), 10 Hz")
    ap.add_argument("--val-frames", type=int, default=None, help="val traversal frames (default: frames // 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--min-leg", type=float, default=LEG_MIN_M,
                    help="shortest first leg [m] (default %(default)s: 70 frames hold the whole U-turn; "
                         "8: every frame of a short sequence looks down an alley)")
    ap.add_argument("--overwrite", action="store_true", help="replace a simulated sequence already in --out")
    ap.add_argument("--jobs", type=int, default=min(2, len(os.sched_getaffinity(0))),
                    help="worker processes (default: 2, or 1 on a single core); the output does not depend on it")
    ap.add_argument("--demo", action="store_true",
                    help=f"the default demo ({DEMO.preset}, {DEMO.frames}+{DEMO.val_frames} frames, "
                         f"{DEMO.width}x{DEMO.height}) into OUT/{demo_path('.').name}")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the full summary as JSON")
    args = ap.parse_args(argv)
    if args.demo:
        out = demo_path(args.out)
        s = generate(DEMO.preset, out, frames=DEMO.frames, val_frames=DEMO.val_frames, seed=DEMO.seed,
                     width=DEMO.width, height=DEMO.height, overwrite=args.overwrite, progress=not args.no_progress,
                     jobs=args.jobs)
    else:
        if not args.preset:
            ap.error("--preset is required (or --demo)")
        s = generate(args.preset, args.out, frames=args.frames, val_frames=args.val_frames, seed=args.seed,
                     width=args.width, height=args.height, overwrite=args.overwrite, progress=not args.no_progress,
                     jobs=args.jobs, min_leg_m=args.min_leg)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"{s['preset']} (seed {s['seed']}, {s['width']}x{s['height']}) -> {s['out']}")
    for name, t in s["traversals"].items():
        print(f"  {name:5s}: {t['frames']} frames, {t['scans']} scans, {t['duration_s']:.1f} s, "
              f"path {t['path_length_m']:.1f} m, segmenter raw mIoU {t['segmenter_raw_miou']:.3f}")
    shares = ", ".join(f"{k} {100 * v:.1f}%" for k, v in s["class_pixel_share"].items())
    print(f"  class pixel shares: {shares}")
    ious = ", ".join(f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in s["segmenter_raw_iou"].items())
    print(f"  segmenter raw mIoU {s['segmenter_raw_miou']:.3f} ({ious})")
    print(f"  stereo bleed: {100 * s['stereo_bleed_fraction']:.1f}% of trunk/trellis pixels with stereo depth "
          f"lie > 0.5 m behind the truth")
    print(f"  {s['scene_triangles']} triangles; wall time {s['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
