"""Long routes: peak memory and time per keyframe along a generated route of L metres.

    python tools/bench.py route --length-m 60 [--alleys N] [--width 240] [--height 150] [--cache DIR] [--keep RUN]

Generates pear harvesting with a training traversal of L m at 1 m/s (10 L frames) over N alleys
(default: one per ~55 m of route, at least 2: out along one alley and back along the next; more: a
serpentine with turns at both row ends, sim/layout.py, so the rows stay ~50 m long however long the
route) and 10 validation frames, once per (length, alleys, size) under --cache, then maps it with
ground-truth poses (`arborsplat map SEQ --out RUN --poses ground-truth`, the full run with labels
and fusion; into a temporary folder, or RUN with --keep) in a child process while this one reads /proc every 0.5 s. The generator writes each
frame as it renders it, so a long sequence never sits in memory. Reports, as JSON:
- peak resident memory of the mapping process (its VmHWM) and of its whole process tree (the sum
  over the run, its label and fusion workers, sampled);
- time per keyframe (the run's main-thread wall time per training keyframe, run.json
  `train_views.extra[].main_s`; the first keyframe, which compiles the kernels, left out): medians
  over the first, middle and last tenth of the keyframes, and last / first; the same medians of
  the mapper's activation and optimisation seconds, active Gaussians, composited pairs (forward
  + backward, millions) and optimisation nanoseconds per pair;
- Gaussians in all and at most active, and where the dormant ones ended (run.json `dormant`): in
  RAM or only in RUN/dormant/, with bytes per dormant Gaussian in RAM (the in-RAM rows' tensors
  at the end and at their peak, a keyframe's working set included) and on disk (the block files;
  every block has one).
On the CPU backend the device is the host, so device memory is the process's.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..process import ends_with_parent
from ..run import RunError

FRAMES_PER_M = 10          # 10 Hz camera at 1 m/s
ALLEY_M = 55.0             # route per alley of the default serpentine
PAGE_KB = 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--length-m", type=float, required=True, help="length of the training route [m]")
    p.add_argument("--alleys", type=int, default=None,
                   help=f"alleys the route drives (default: length / {ALLEY_M:g} m, at least 2)")
    p.add_argument("--width", type=int, default=240, help="image width of the generated sequence")
    p.add_argument("--height", type=int, default=150)
    p.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "arborsplat_route",
                   help="generated sequences are kept here and reused")
    p.add_argument("--keep", type=Path, default=None, metavar="RUN",
                   help="map into this run folder and keep it (default: a temporary folder, deleted)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="configuration override passed to the run (repeatable)")


def alleys_for(length_m: float) -> int:
    return max(2, int(round(length_m / ALLEY_M)))


def _sequence(args, alleys: int) -> Path:
    from ..sim.generate import generate
    from ..sim.options import SimOptions

    frames = int(round(args.length_m * FRAMES_PER_M))
    serpentine = f"_{alleys}alleys" if alleys > 2 else ""
    seq = args.cache / f"pear_harvesting_{frames}f{serpentine}_{args.width}x{args.height}"
    if not (seq / "sequence.yaml").is_file() or "complete: false" in (seq / "sequence.yaml").read_text():
        generate("pear_harvesting", seq, frames=frames, val_frames=10, width=args.width, height=args.height,
                 overwrite=True, progress=False, jobs=2, options=SimOptions(alleys=alleys))
    return seq


def _tree_rss_kb(pid: int) -> tuple[int, int]:
    """(VmHWM of `pid`, summed VmRSS of `pid` and its descendants) in kB, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    hwm, total, todo = 0, 0, [pid]
    while todo:
        p = todo.pop()
        todo.extend(children.get(p, []))
        try:
            status = Path(f"/proc/{p}/status").read_text()
        except OSError:
            continue
        for line in status.splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1])
            elif line.startswith("VmHWM:") and p == pid:
                hwm = int(line.split()[1])
    return hwm, total


def _map(seq: Path, run: Path, overrides: list[str]) -> dict:
    cmd = [sys.executable, "-m", "arborsplat_ti.cli", "map", str(seq), "--out", str(run), "--poses",
           "ground-truth", "--quiet", *(a for s in overrides for a in ("--set", s))]
    t0 = time.perf_counter()
    hwm = tree = 0
    with tempfile.TemporaryFile("w+") as err:         # a file, not a pipe: a full pipe would stall it
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True, preexec_fn=ends_with_parent)
        while proc.poll() is None:
            h, t = _tree_rss_kb(proc.pid)
            hwm, tree = max(hwm, h), max(tree, t)
            time.sleep(0.5)
        if proc.returncode != 0:
            err.seek(0)
            lines = [ln for ln in err.read().splitlines() if ln.strip()]
            raise RunError(f"{seq}: the mapping run failed (exit {proc.returncode}): "
                           f"{lines[-1].strip() if lines else 'no message'}")
    return {"wall_s": time.perf_counter() - t0, "peak_rss_mb": hwm / 1024, "peak_tree_rss_mb": tree / 1024}


def _tenths(values: list[float]) -> dict[str, float]:
    """Medians over the first, middle and last tenth of a per-keyframe series."""
    n = len(values)
    k = max(1, n // 10)
    first, middle, last = values[:k], values[n // 2 - k // 2: n // 2 - k // 2 + k], values[-k:]
    return {"first_tenth": statistics.median(first), "middle_tenth": statistics.median(middle),
            "last_tenth": statistics.median(last)}


def _keyframe_times(train_views: dict) -> dict:
    """Time per keyframe along the route, and what it is made of: the mapper's activation and
    optimisation, the active set and the pairs the steps composited (time per pair flat means the
    time follows what the keyframe sees, not the route behind it). The first keyframe, which
    compiles the kernels, is left out."""
    records, extra = train_views["records"][1:], train_views["extra"][1:]
    seconds = _tenths([e["main_s"] for e in extra])
    return {
        "keyframe_s_median": seconds, "last_over_first": seconds["last_tenth"] / seconds["first_tenth"],
        "activate_s_median": _tenths([r["seconds"]["activate"] for r in records]),
        "optimize_s_median": _tenths([r["seconds"]["optimize"] for r in records]),
        "n_active_median": _tenths([r["n_active_peak"] for r in records]),
        "mpairs_median": _tenths([r["pairs"] / 1e6 for r in records]),
        "optimize_ns_per_pair_median": _tenths([1e9 * r["seconds"]["optimize"] / max(r["pairs"], 1) for r in records]),
    }


def _dormant(summary: dict) -> dict:
    """Bytes per dormant Gaussian in RAM (the in-RAM rows at the end and at their peak along the
    route, a keyframe's working set included, over all dormant ones at the end) and on disk."""
    n = summary["gaussians"]
    return {**summary, "ram_bytes_per_dormant": summary["ram_bytes"] / n if n else None,
            "peak_ram_bytes_per_dormant": summary["ram_bytes_peak"] / n if n else None,
            "disk_bytes_per_dormant": summary["disk_bytes"] / n if n else None}


def run(args) -> dict:
    if not args.length_m > 0:
        raise ValueError(f"--length-m must be positive, got {args.length_m}")
    alleys = args.alleys if args.alleys is not None else alleys_for(args.length_m)   # generate checks it
    seq = _sequence(args, alleys)
    with tempfile.TemporaryDirectory(prefix="bench_route_") as tmp:
        run_dir = args.keep if args.keep is not None else Path(tmp) / "run"
        proc = _map(seq, run_dir, args.set)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        info = json.loads((run_dir / "run.json").read_text())
    dormant = _dormant(info["dormant"])
    return {
        "benchmark": "route", "length_m": args.length_m, "alleys": alleys, "sequence": str(seq),
        "run": None if args.keep is None else str(args.keep), "size": [args.width, args.height],
        "overrides": args.set, "keyframes": metrics["n_keyframes_train"], "n_gaussians": metrics["n_gaussians"],
        "max_active": metrics["max_active_gaussians"], **proc,
        "mapping_wall_s": metrics["wall_s"],          # the run before its evaluation (wall_s: both)
        **_keyframe_times(info["train_views"]), "dormant": dormant,
        "psnr_train_db": metrics["psnr_train_db"], "miou_tv": metrics["miou_tv"],
    }
