"""The command line: ``arborsplat COMMAND ...`` (and ``python tools/COMMAND.py ...``, the same).

    arborsplat map [SEQUENCE_DIR] --out RUN_DIR     map a sequence online and evaluate it
    arborsplat track SEQUENCE_DIR --out DIR         odometry and keyframes only (ATE)
    arborsplat label SEQUENCE_DIR --out DIR         + labels of the keyframes, scored
    arborsplat fuse SEQUENCE_DIR --out DIR          + the semantic point cloud, scored
    arborsplat evaluate RUN_DIR                     score a finished run folder again
    arborsplat inventory RUN_DIR                    trees, fruit and posts of a run (CSV), scored
    arborsplat render MAP.ply --sequence SEQ ...    render a pose from a saved map
    arborsplat bench NAME ...                       benchmarks (JSON)
    arborsplat experiments ablations|presets ...    the paper's tables
    arborsplat compare RUN_A RUN_B [--metric M]     B - A with its 95 % paired bootstrap interval
    arborsplat make-orchard --preset P --out SEQ    generate a sequence
    arborsplat import-bag BAG --out SEQ             a ROS 1/ROS 2 bag as one traversal of a sequence
    arborsplat precompute SEQ                       SAM 3 scores and Depth Anything for a sequence

map, track, label and fuse are one run (`arborsplat_ti.run.OnlineRun`) with more or fewer
stages; all take the run config (`--config FILE`, default configs/cpu.yaml) and overrides of any
key in one grammar, ``--set section.key=value`` (``--set mapper.budget=2000``, ``--set
odometry.voxel_size=0.25``, ``--set species=apple``). Bad input ends in one line naming the file
or key and exit code 2; Ctrl-C keeps what was done (exit 130).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import fields, replace
from pathlib import Path

# torch's OpenMP workers otherwise spin after each op and steal the cores from Taichi's threads
# (tests/conftest.py does the same); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# Taichi prints a version banner on stdout when imported; stdout is the commands' output (the
# benchmarks' JSON, tables), so the banner is off unless asked for (taichi/_lib/utils.py reads it).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")

# What each offline study runs and on which poses by default (map: everything, odometry poses).
STUDIES = {
    "track": (("track",), "odometry"),
    "label": (("track", "label"), "ground-truth"),
    "fuse": (("track", "label", "fuse"), "ground-truth"),
    "map": (("track", "label", "fuse", "map"), "odometry"),
}


class RunProgress:
    """Live progress of a run: keyframes per traversal, steps, Gaussians, timings."""

    def __init__(self):
        from .progress import progress_bar

        self.bar = progress_bar()
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, p) -> None:
        if p.traversal not in self.tasks:
            self.tasks[p.traversal] = self.bar.add_task(f"{p.traversal} keyframes", total=None, info="")
        r = p.result
        if r is not None:
            info = (f"{r.steps} steps  PSNR {r.psnr_db:.2f} dB  active {r.n_active}  dormant {r.n_dormant}  "
                    f"+{r.seeded} seeded  +{r.refine.selected} densified  -{r.refine.pruned} pruned  "
                    f"{p.seconds:.1f} s/kf  fusion queue {p.fusion_pending}")
        else:
            info = f"{p.seconds:.2f} s/kf  fusion queue {p.fusion_pending}"
        self.bar.update(self.tasks[p.traversal], completed=p.keyframe, info=info)


# ----------------------------------------------------------------------------------------------
# map, track, label, fuse: one run
# ----------------------------------------------------------------------------------------------
def _run_arguments(p: argparse.ArgumentParser, study: str) -> None:
    from .mapping import VARIANTS

    stages, poses = STUDIES[study]
    if study == "map":
        p.add_argument("sequence", type=Path, nargs="?", default=None,
                       help="sequence folder (AgriGS layout) or a ROS bag; default: the built-in demo")
    else:
        p.add_argument("sequence", type=Path, help="sequence folder (calibration.yaml, train/, val/)")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--config", type=Path, default=None, help="run config YAML (default configs/cpu.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. mapper.budget=2000, odometry.voxel_size=0.25, species=apple")
    p.add_argument("--poses", choices=["odometry", "ground-truth"], default=poses)
    p.add_argument("--segmenter", choices=["precomputed", "sam3", "none"], default=None,
                   help="= --set segmenter=...: precomputed scores, SAM 3 live, or none (colour and geometry only)")
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--rerun", type=Path, default=None, help="write a rerun recording (.rrd)")
    p.add_argument("--mcap", type=Path, default=None, help="write an MCAP recording (Foxglove JSON schemas)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(stages=stages, steps_per_keyframe=None, realtime=False, speed=1.0, variant="full",
                   max_keyframes=None, resume=False, checkpoint_every_s=None, refine_steps=None)
    if study != "map":
        return
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--steps-per-keyframe", type=int, default=None, metavar="N",
                      help="deterministic: N steps per keyframe (default mode, N from the config)")
    mode.add_argument("--realtime", action="store_true",
                      help="optimise each keyframe until the next is due in a replay at the recorded rate")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor for --realtime")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="full", help="ablation variant (Table IV)")
    p.add_argument("--max-keyframes", type=int, default=None, help="map only the first N training keyframes")
    p.add_argument("--refine-steps", type=int, default=None, metavar="N",
                   help="= --set mapper.refine_steps=N: a final pass of N steps over all keyframes")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--checkpoint-every-s", type=float, default=None, metavar="S",
                   help="least wall time between checkpoints; default: after every keyframe in the "
                        "deterministic mode, every 60 s with --realtime")


def deterministic(cfg):
    """The deterministic mode: Taichi's atomics and the registration's parallel reductions
    (small_gicp's OpenMP, KISS-ICP's TBB) sum floats in thread order, so both run on one thread
    unless the config says otherwise."""
    os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", "1")
    if cfg.odometry.max_num_threads == 0:
        cfg = replace(cfg, odometry=replace(cfg.odometry, max_num_threads=1))
    return cfg


def _run(a) -> dict:
    from .backend import select_backend
    from .config import DEFAULT_CONFIG, DEMO_ROOT, load_run_config
    from .data.bag import imported_sequence, is_bag
    from .run import OnlineRun, RunOptions
    from .sim.generate import ensure_demo

    overrides = (list(a.set) + ([f"segmenter={a.segmenter}"] if a.segmenter else [])
                 + ([f"mapper.refine_steps={a.refine_steps}"] if a.refine_steps is not None else []))
    cfg = load_run_config(a.config if a.config is not None else DEFAULT_CONFIG, overrides)
    if a.sequence is None:
        sequence = ensure_demo(DEMO_ROOT, progress=not a.quiet)
    elif is_bag(a.sequence):     # a ROS bag: imported into the run folder once, then mapped from there
        sequence = imported_sequence(a.sequence, a.out / "sequence", progress=False if a.quiet else None)
    else:
        sequence = a.sequence
    steps = a.steps_per_keyframe
    if not a.realtime:
        steps = steps if steps is not None else cfg.mapper.steps_per_keyframe
        cfg = deterministic(cfg)
    backend = select_backend(a.arch)
    opts = RunOptions(stages=a.stages, steps_per_keyframe=steps, speed=a.speed, variant=a.variant, poses=a.poses,
                      device=str(backend.device), resume=a.resume, max_keyframes=a.max_keyframes, rerun=a.rerun,
                      mcap=a.mcap, checkpoint_every_s=a.checkpoint_every_s)
    if a.quiet:
        return OnlineRun(sequence, a.out, cfg, opts).run()
    with RunProgress() as bar:
        return OnlineRun(sequence, a.out, cfg, opts, progress=bar).run()


def _print_run(study: str, a, metrics: dict) -> None:
    from .classes import CLASS_NAMES, STRUCTURAL_CLASSES
    from .evaluation.run_metrics import HEADLINE
    from .evaluation.semantic import format_metric

    if study == "map":
        print(json.dumps({k: metrics.get(k) for k in HEADLINE}, indent=1))
        return
    timings = metrics["timings"] or {}
    for name, t in timings.items():
        print(f"{name}: ATE {format_metric(metrics.get(f'ate_{name}_m'))} m, odometry "
              f"{format_metric(t['odometry_ms_per_scan'])} ms/scan, {t['scans_predicted']} scans predicted")
    if study == "label":
        labels = json.loads((a.out / "labels.json").read_text())["traversals"]
        for name, r in labels.items():
            print(f"{name} labels ({r['keyframes']} keyframes): mIoU raw {format_metric(r['miou_raw'])}, "
                  f"corrected {format_metric(r['miou_corrected'])}; planes {r['plane_status']}")
    if study == "fuse":
        for kind in ("naive", "fused"):
            iou = metrics[f"cloud_iou_{kind}"]
            per_class = "  ".join(f"{CLASS_NAMES[c]} {format_metric(iou[CLASS_NAMES[c]])}" for c in STRUCTURAL_CLASSES)
            print(f"cloud {kind}: struct. mIoU {format_metric(metrics[f'cloud_struct_miou_{kind}'])}  ({per_class})")
    print(f"wrote {a.out}")


# ----------------------------------------------------------------------------------------------
# evaluate, render, bench, experiments, make-orchard
# ----------------------------------------------------------------------------------------------
def _evaluate(a) -> None:
    from .backend import select_backend
    from .evaluation.run_metrics import HEADLINE, evaluate_run

    metrics = evaluate_run(a.run_dir, device=str(select_backend(a.arch).device))
    print(json.dumps({k: metrics.get(k) for k in HEADLINE}, indent=1))


def _inventory(a) -> None:
    import numpy as np

    from .config import RunConfig
    from .configtree import parse_overrides, update
    from .data.formats import DatasetError
    from .evaluation.inventory import METRIC_KEYS
    from .evaluation.run_metrics import inventory_metrics
    from .evaluation.trajectory import read_tum
    from .inventory import INVENTORY_DIR, InventoryConfig, run_inventory

    info_path = a.run_dir / "run.json"
    try:
        info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    except json.JSONDecodeError as exc:
        raise DatasetError(info_path, f"not JSON ({exc})") from None
    run_cfg = info.get("config", {})   # the run's own settings, then --set inventory.KEY=VALUE
    known = {f.name for f in fields(InventoryConfig)}   # a run of an older detector: its obsolete keys go
    own = {"inventory": {k: v for k, v in run_cfg.get("inventory", {}).items() if k in known},
           "fusion": run_cfg.get("fusion", {})}
    cfg = update(update(RunConfig(), own), parse_overrides(list(a.set)))
    viewpoints = [read_tum(p)[1][:, :2, 3] for p in sorted(a.run_dir.glob("trajectory_*.tum"))]
    tables = run_inventory(a.run_dir, cfg.inventory, cfg.fusion.voxel_size_m,
                           np.concatenate(viewpoints) if viewpoints else None)
    print(f"{a.run_dir / INVENTORY_DIR}: {len(tables['trees']['tree_id'])} trees, {len(tables['posts']['post_id'])} "
          f"posts, {len(tables['fruit']['x'])} fruit")
    if "sequence" in info:
        from .data.reader import open_sequence

        scores = inventory_metrics(a.run_dir, open_sequence(info["sequence"]))[0]
        print(json.dumps({k: scores.get(k) for k in METRIC_KEYS}, indent=1))


def parse_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(w), int(h)


def _render_arguments(p: argparse.ArgumentParser) -> None:
    from .mapping import MapperConfig

    defaults = MapperConfig()
    p.add_argument("map", type=Path, help="map PLY (a run folder's map.ply)")
    p.add_argument("--sequence", type=Path, required=True, help="sequence folder (calibration, keyframe poses)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--keyframe", help="<sec>-<nsec> stamp of an inline-camera frame (ground-truth pose)")
    where.add_argument("--pose", help='"x y z qx qy qz qw" (world frame)')
    p.add_argument("--pose-frame", choices=["camera", "robot"], default="camera")
    p.add_argument("--size", type=parse_size, default=(defaults.render_width, defaults.render_height))
    p.add_argument("--far", type=float, default=defaults.far_m, help="far plane [m]")
    p.add_argument("--out", type=Path, required=True, help="colour PNG")
    p.add_argument("--labels", type=Path, help="colourized semantic labels PNG")
    p.add_argument("--depth", type=Path, help="expected depth PNG, uint16 millimetres")
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")


def _render(a) -> None:
    from .backend import select_backend
    from .mapping.render import render_sequence_pose

    print(render_sequence_pose(a.map, a.sequence, a.keyframe, a.pose, a.pose_frame, a.size, a.far, a.out,
                               a.labels, a.depth, select_backend(a.arch).device))


def _bench(a) -> None:
    import importlib

    from .bench import subcommands

    if a.name not in subcommands():
        raise ValueError(f"unknown benchmark {a.name!r}; choose from {', '.join(subcommands())}")
    module = importlib.import_module(f"arborsplat_ti.bench.{a.name.replace('-', '_')}")
    parser = argparse.ArgumentParser(prog=f"arborsplat bench {a.name}",
                                     description=(module.__doc__ or "").strip().splitlines()[0])
    module.add_arguments(parser)
    parser.add_argument("--out", type=Path, help="write the JSON report here (default: stdout)")
    args = parser.parse_args(a.options)
    text = json.dumps(module.run(args), indent=2)
    if args.out is None:
        print(text)
    else:
        from .data.formats import atomic_write_text
        atomic_write_text(args.out, text + "\n")


def _experiments_arguments(p: argparse.ArgumentParser) -> None:
    from .experiments import ABLATIONS
    from .sim.presets import PRESETS

    p.add_argument("study", choices=["ablations", "presets"])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--repeats", type=int, default=1, help="runs per row (mapper seeds 0..N-1)")
    p.add_argument("--variant-repeats", type=int, default=None,
                   help="ablations: runs per variant other than the full system (default --repeats; the "
                        "full system's repeats alone give the noise floor, as in the paper's Table IV)")
    p.add_argument("--config", type=Path, default=None, help="run config (default configs/cpu.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--steps-per-keyframe", type=int, default=None)
    p.add_argument("--variants", nargs="+", default=list(ABLATIONS), help="ablations: the variants (rows)")
    p.add_argument("--presets", nargs="+", choices=sorted(PRESETS), default=list(PRESETS),
                   help="presets: the sequences (rows)")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--val-frames", type=int, default=75)
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=300)
    p.add_argument("--data-root", type=Path, default=Path("data/experiments"))
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run each run as a Ray task: on a cluster of this machine (no ADDRESS) or an existing "
                        "one (auto, HOST:6379, ray://HOST:10001); needs pip install '.[cluster]'")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs a Ray task asks for")
    p.add_argument("--gpus-per-run", type=float, default=None,
                   help="GPUs a Ray task asks for (default: 1 where the cluster has GPUs, else 0)")


def _experiments(a) -> None:
    from .backend import select_backend
    from .config import DEFAULT_CONFIG, load_run_config
    from .experiments import run_experiments
    from .run import RunError, RunOptions
    from .study import StudyRunner

    if a.repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {a.repeats}")
    if a.variant_repeats is not None and a.variant_repeats < 1:
        raise ValueError(f"--variant-repeats must be at least 1, got {a.variant_repeats}")
    cfg = deterministic(load_run_config(a.config if a.config is not None else DEFAULT_CONFIG, list(a.set)))
    # with Ray each worker starts its own backend; the driver only plans and tabulates
    device = "cpu" if a.ray is not None else str(select_backend(a.arch).device)
    opts = RunOptions(steps_per_keyframe=a.steps_per_keyframe or cfg.mapper.steps_per_keyframe, device=device)
    runner = StudyRunner(a.ray, a.cpus_per_run, a.gpus_per_run, a.arch)
    result = run_experiments(a.out, a.study, cfg, opts, repeats=a.repeats, variant_repeats=a.variant_repeats,
                             data_root=a.data_root, frames=a.frames,
                             val_frames=a.val_frames, width=a.width, height=a.height, variants=tuple(a.variants),
                             presets=tuple(a.presets), runner=runner)
    print(result.table)
    print(result.summary.text(), file=sys.stderr)
    if result.summary.failed:
        raise RunError(f"{len(result.summary.failed)} of {result.summary.total} runs failed (listed above); "
                       f"the tables in {a.out} hold the others")


COMPARED = ("psnr_train_db", "ssim_train", "miou_tv", "struct_miou_tv", "psnr_val_db", "ssim_val", "miou_ho",
            "struct_miou_ho", "cloud_struct_miou_naive", "cloud_struct_miou_fused")


def _compare_arguments(p: argparse.ArgumentParser) -> None:
    from .evaluation.bootstrap import RESAMPLES

    p.add_argument("run_a", type=Path, help="run folder A (the reference)")
    p.add_argument("run_b", type=Path, help="run folder B, on the same sequence")
    p.add_argument("--metric", action="append", default=None, metavar="NAME",
                   help="a metric as named in metrics.json (iou_tv.trunk for a class); repeatable; default: "
                        + ", ".join(COMPARED) + " (those both runs have)")
    p.add_argument("--resamples", type=int, default=RESAMPLES)
    p.add_argument("--seed", type=int, default=0, help="seed of the resampling")


def _compare(a) -> None:
    from .evaluation.bootstrap import compare
    from .evaluation.frames import FrameRecords, frame_metric, metric_value
    from .evaluation.semantic import format_metric

    if a.resamples < 1:
        raise ValueError(f"--resamples must be at least 1, got {a.resamples}")
    runs = FrameRecords.load(a.run_a), FrameRecords.load(a.run_b)
    names = a.metric or [m for m in COMPARED if all(frame_metric(m).group in r.groups for r in runs)]
    if not names:
        raise ValueError(f"{a.run_a} and {a.run_b} have no per-frame records in common")
    intervals = [compare([runs[0]], [runs[1]], name, resamples=a.resamples, seed=a.seed) for name in names]
    print(f"A = {a.run_a}\nB = {a.run_b}\n{a.resamples} paired resamples of the frames (seed {a.seed}), "
          "95 % percentile interval of B - A")
    print(f"{'metric':<26} {'A':>8} {'B':>8} {'B - A':>8}  {'95 % interval':<20} frames")
    for name, iv in zip(names, intervals):
        note = f"  (undefined in {iv.undefined} resamples)" if iv.undefined else ""
        print(f"{name:<26} {format_metric(metric_value(runs[0], name)):>8} "
              f"{format_metric(metric_value(runs[1], name)):>8} {format_metric(iv.difference, signed=True):>8}  "
              f"{'[' + format_metric(iv.low, signed=True) + ', ' + format_metric(iv.high, signed=True) + ']':<20} "
              f"{iv.frames}{note}")


def _make_orchard_arguments(p: argparse.ArgumentParser) -> None:
    from .sim.generate import demo_path
    from .sim.layout import LEG_MIN_M
    from .sim.presets import DEMO, PRESETS

    p.add_argument("--preset", choices=sorted(PRESETS), help="species_stage")
    p.add_argument("--out", required=True, type=Path, help="sequence folder (with --demo: the folder to put it in)")
    p.add_argument("--frames", type=int, default=300, help="train camera frames (and LiDAR scans), 10 Hz")
    p.add_argument("--val-frames", type=int, default=None, help="val traversal frames (default: frames // 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--height", type=int, default=600)
    p.add_argument("--min-leg", type=float, default=LEG_MIN_M,
                   help="shortest first leg [m] (default %(default)s: 70 frames hold the whole U-turn; "
                        "8: every frame of a short sequence looks down an alley)")
    p.add_argument("--alleys", type=int, default=2,
                   help="alleys the train route drives (default 2: out and back; more: a serpentine with "
                        "turns at both row ends, for long routes)")
    p.add_argument("--overwrite", action="store_true", help="replace a simulated sequence already in --out")
    p.add_argument("--jobs", type=int, default=min(2, len(os.sched_getaffinity(0))),
                   help="worker processes (default: 2, or 1 on a single core); the output does not depend on it")
    p.add_argument("--demo", action="store_true",
                   help=f"the default demo ({DEMO.preset}, {DEMO.frames}+{DEMO.val_frames} frames, "
                        f"{DEMO.width}x{DEMO.height}) into OUT/{demo_path('.').name}")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the full summary as JSON")


def _make_orchard(a) -> None:
    from .sim.generate import demo_path, generate, summary_text
    from .sim.options import SimOptions
    from .sim.presets import DEMO

    if a.demo:
        s = generate(DEMO.preset, demo_path(a.out), frames=DEMO.frames, val_frames=DEMO.val_frames, seed=DEMO.seed,
                     width=DEMO.width, height=DEMO.height, overwrite=a.overwrite, progress=not a.no_progress,
                     jobs=a.jobs)
    else:
        if not a.preset:
            raise ValueError("--preset is required (or --demo)")
        s = generate(a.preset, a.out, frames=a.frames, val_frames=a.val_frames, seed=a.seed, width=a.width,
                     height=a.height, overwrite=a.overwrite, progress=not a.no_progress, jobs=a.jobs,
                     min_leg_m=a.min_leg, options=SimOptions(alleys=a.alleys))
    print(json.dumps(s, indent=2) if a.json else summary_text(s))


def _import_bag_arguments(p: argparse.ArgumentParser) -> None:
    from .data.bag import ROLES
    from .data.reader import TRAVERSALS

    p.add_argument("bag", type=Path, help="ROS 1 .bag file, ROS 2 bag folder, or .db3/.mcap file")
    p.add_argument("--out", type=Path, help="sequence folder to write the traversal into")
    p.add_argument("--traversal", choices=TRAVERSALS, default="train",
                   help="which pass this bag is (default %(default)s; val = the held-out pass)")
    p.add_argument("--topics", type=Path, help="YAML mapping role: topic")
    p.add_argument("--topic", action="append", default=[], metavar="ROLE=NAME",
                   help=f"topic of a role ({', '.join(ROLES)}); repeatable")
    p.add_argument("--robot-frame", default="base_link", help="tf frame of the robot (default %(default)s)")
    p.add_argument("--calibration", type=Path,
                   help="calibration.yaml of the layout: intrinsics and extrinsics instead of camera_info "
                        "and /tf_static")
    p.add_argument("--species", choices=("apple", "pear"), help="for sequence.yaml (default: unknown)")
    p.add_argument("--list", action="store_true", help="print the bag's topics, types and counts, and exit")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _import_bag(a) -> None:
    import logging

    from .data.bag import import_bag, list_topics, resolve_topics
    from .data.formats import read_yaml

    topics = {str(k): str(v) for k, v in read_yaml(a.topics).items()} if a.topics else {}
    for pair in a.topic:
        role, sep, name = pair.partition("=")
        if not sep or not name:
            raise ValueError(f"--topic expects ROLE=/topic/name, got {pair!r}")
        topics[role] = name
    resolve_topics(topics)   # unknown roles, one topic for two roles
    logging.basicConfig(format="%(levelname)s: %(message)s", level=logging.WARNING)
    if a.list:
        rows = list_topics(a.bag, topics)
        types = [r["type"] or "(several types)" for r in rows]
        w_topic, w_type = (max([len(x) for x in col] + [1]) for col in ([r["topic"] for r in rows], types))
        for r, typ in zip(rows, types):
            role = f"  <- {r['role']}" if r["role"] else ""
            print(f"{r['topic']:{w_topic}s}  {typ:{w_type}s}  {r['count']:>7d}{role}")
        return
    if a.out is None:
        raise ValueError("--out is required (or --list)")
    s = import_bag(a.bag, a.out, a.traversal, topics, a.calibration, a.robot_frame, a.species,
                   progress=False if a.no_progress else None)
    print(json.dumps(s, indent=2) if a.json else
          f"{a.bag} -> {s['out']}/{s['traversal']}: {s['scans']} scans, {s['frames']} frames, "
          f"{s['depth_images']} depth, {s['stereo_clouds']} stereo clouds, {s['poses']} poses, "
          f"{s['duration_s']:.1f} s from {s['start_stamp']}")


def _precompute_arguments(p: argparse.ArgumentParser) -> None:
    from .data.reader import TRAVERSALS
    from .segmentation.mono_depth import DEFAULT_SKY_FRACTION

    p.add_argument("sequence", type=Path, help="sequence folder (calibration.yaml, train/, val/)")
    p.add_argument("--segmenter", default="sam3", choices=("sam3", "none"), help="writes segmenter/")
    p.add_argument("--mono-depth", default="depth-anything", choices=("depth-anything", "none"),
                   help="writes depth_anything/")
    p.add_argument("--sam3-dir", type=Path, help="local facebook/sam3 folder (default $ARBORSPLAT_SAM3_DIR)")
    p.add_argument("--depth-anything-dir", type=Path,
                   help="local Depth Anything V2 folder (default $ARBORSPLAT_DEPTH_ANYTHING)")
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda")
    p.add_argument("--traversal", default="all", choices=(*TRAVERSALS, "all"))
    p.add_argument("--camera", action="append", help="camera to process (repeatable; default the inline one)")
    p.add_argument("--score-width", type=int, default=240,
                   help="width of the stored scores (the image's aspect; default 240, the paper's 240x150)")
    p.add_argument("--sky-fraction", type=float, default=DEFAULT_SKY_FRACTION,
                   help="sky = inverse depth at most this fraction of the frame's 99th percentile")
    p.add_argument("--overwrite", action="store_true", help="recompute frames whose files exist")


def _precompute(a) -> None:
    import logging

    if a.segmenter == "none" and a.mono_depth == "none":
        raise ValueError("--segmenter none and --mono-depth none: nothing to do")
    if a.score_width <= 0:
        raise ValueError(f"--score-width must be positive, got {a.score_width}")
    # transformers' own "Loading weights" bars would interleave with ours (read when it is imported).
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    from .data.reader import open_sequence
    from .perception import TIMINGS_FILE, check_device, precompute, select_frames
    from .progress import progress_bar
    from .segmentation.mono_depth import load_mono_depth
    from .segmentation.segmenter import make_segmenter

    # The reader warns about every folder a sequence lacks; the two this command writes are
    # expected to be missing, and the others do not matter here.
    logging.getLogger("arborsplat_ti.data.reader").setLevel(logging.ERROR)
    check_device(a.device)
    sequence = open_sequence(a.sequence)
    frames = select_frames(sequence, None if a.traversal == "all" else [a.traversal], a.camera)
    segmenter = None if a.segmenter == "none" else make_segmenter(
        a.segmenter, model_dir=a.sam3_dir, device=a.device, max_width=a.score_width)
    depth = None if a.mono_depth == "none" else load_mono_depth(
        a.mono_depth, model_dir=a.depth_anything_dir, device=a.device, sky_fraction=a.sky_fraction)
    with progress_bar() as bar:
        task = bar.add_task(f"{a.sequence.name}: frames", total=None, info="")
        report = precompute(sequence, frames, segmenter, depth, a.overwrite,
                            progress=lambda done, total: bar.update(task, completed=done, total=total))
    print(f"{report['frames']} frames: {report['written']} written, {report['skipped']} already there")
    for part, s in report["seconds"].items():
        if s["frames"]:
            print(f"  {part}: {s['frames']} frames, median {s['median']:.3f} s, max {s['max']:.3f} s")
    print(f"timings: {a.sequence / TIMINGS_FILE}")


# ----------------------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="arborsplat", description=__doc__.splitlines()[0])
    sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")
    helps = {"map": "map a sequence online (Fig. 1) and evaluate it",
             "track": "LiDAR odometry and keyframes of both traversals, ATE",
             "label": "label the keyframes (segmenter + height prior) and score the labels",
             "fuse": "label and fuse the keyframes into the semantic point cloud, score it"}
    for study, text in helps.items():
        _run_arguments(sub.add_parser(study, help=text, description=text), study)
    p = sub.add_parser("evaluate", help="score a finished run folder again (metrics.json, report.md)")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    p = sub.add_parser("inventory", help="the per-tree inventory of a run folder: RUN_DIR/inventory/"
                                         "{trees,fruit,posts}.csv from its semantic cloud and map, scored")
    p.add_argument("run_dir", type=Path, help="run folder holding semantic_cloud.ply (and map.ply)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. inventory.crown_reach_m=1.0")
    _render_arguments(sub.add_parser("render", help="render a pose from a saved map to PNG"))
    p = sub.add_parser("bench", help="a benchmark (JSON report): arborsplat bench NAME --help")
    p.add_argument("name")
    p.add_argument("options", nargs=argparse.REMAINDER, help="options of the benchmark")
    _experiments_arguments(sub.add_parser("experiments", help="the paper's ablation and preset tables"))
    _compare_arguments(sub.add_parser("compare", help="two runs: the difference of each metric with its 95 % "
                                                      "paired bootstrap interval over the frames"))
    _make_orchard_arguments(sub.add_parser("make-orchard", help="generate a synthetic orchard sequence"))
    _import_bag_arguments(sub.add_parser("import-bag", help="import a ROS bag as one traversal of a sequence"))
    _precompute_arguments(sub.add_parser("precompute", help="SAM 3 scores and Depth Anything depth for a sequence"))
    return top


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit code (0 done, 2 bad input, 130 interrupted)."""
    from .configtree import ConfigError
    from .data.formats import DatasetError
    from .fusion.helper import FusionHelperError
    from .run import CheckpointMismatch, LabelWorkerError, RunError, RunFolderBusy, TrackingWorkerError
    from .segmentation import ModelUnavailable

    a = parser().parse_args(argv)
    out = getattr(a, "out", None)
    try:
        if a.command in STUDIES:
            _print_run(a.command, a, _run(a))
        else:
            {"evaluate": _evaluate, "inventory": _inventory, "render": _render, "bench": _bench,
             "experiments": _experiments, "compare": _compare,
             "make-orchard": _make_orchard, "import-bag": _import_bag, "precompute": _precompute}[a.command](a)
    except KeyboardInterrupt:
        print(f"interrupted: what was done is in {out}; continue with the same command and --resume",
              file=sys.stderr)
        return 130
    except (DatasetError, ConfigError, ModelUnavailable, RunError, RunFolderBusy, LabelWorkerError,
            TrackingWorkerError, FusionHelperError, CheckpointMismatch, FileNotFoundError, FileExistsError, ValueError) as exc:
        kept = f"\nwhat was done is kept in {out}" if out is not None and Path(out).is_dir() else ""
        print(f"error: {exc}{kept}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
