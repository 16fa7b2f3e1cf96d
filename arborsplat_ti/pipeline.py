"""The online system of the paper's Fig. 1 on one sequence (tools/map.py).

Processes:
- main: LiDAR odometry on the scan stream and keyframe selection (`stream_keyframes`), the
  mapper (Taichi/torch), the run's bookkeeping;
- segmentation (spawn child, `SegmentationWorker`): segmenter + ground-plane tracker + height
  prior, one `SemanticLabeler` per traversal, called on the keyframes in order; it opens the
  sequence itself and receives (traversal, index, stamp) only, never images;
- fusion helper (spawn child, `FusionHelper`): every keyframe of both traversals with its
  posterior, at the estimated pose.

Flow: odometry releases keyframe k+1 while keyframe k is being labelled; keyframe k is optimised
once its labels arrive, either `steps_per_keyframe` steps (the deterministic schedule: the work
does not depend on the machine's speed; `map_command` also runs Taichi and KISS-ICP on one CPU
thread each, TI_CPU_MAX_NUM_THREADS=1 and odometry.max_num_threads=1 unless set, since their
multi-threaded float sums depend on the thread schedule) or until keyframe k+1 is due in a replay
of the keyframe stamps at `speed` x real time ("until next", `release_schedule`). The training
traversal builds the map; the validation traversal is then tracked, labelled and fused, never
optimised (its keyframes are rendered from the final map by the evaluation,
`arborsplat_ti.evaluation.run_metrics`).

Poses: "odometry" (default) or "ground-truth". The odometry's own frame is the robot at its first
scan pose; each traversal's track is placed in the world with the ground-truth (GNSS/INS) pose at
that first scan, as a robot starts from its GNSS fix, so both traversals and the map share one
frame. From then on only odometry is used; ATE aligns each traversal anyway.

Interruption: after every training keyframe (online: at most every `checkpoint_every_s`, 60 s by
default, and after the last one) the mapper, the training-view scores and the run state go to
RUN_DIR/checkpoint.pt (atomically); `resume=True` replays odometry and segmentation
over the keyframes already mapped (both deterministic; the fusion helper is fed them again) and
continues. In the deterministic mode the same command gives the same bytes (the ground plane's
RANSAC is our seeded one: Open3D's was the source of run-to-run differences), so a resumed run
ends with the uninterrupted run's map. On Ctrl-C or an error the map so far is written too
(map.ply) and the error names its file. Every output is written atomically.
"""
from __future__ import annotations

import itertools
import json
import logging
import math
import multiprocessing as mp
import os
import queue
import statistics
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from .config import RunConfig
from .configtree import to_dict
from .data.formats import DatasetError, atomic_write_text
from .data.reader import Sequence, Traversal, open_sequence
from .evaluation.perceptual import Lpips, load_lpips
from .evaluation.trajectory import write_tum
from .fusion.helper import FusionHelper, FusionHelperError
from .fusion.records import FusionInput
from .io.recording import Recorder, make_recorder
from .keyframes import KeyframeSelector, stream_keyframes
from .mapping.config import apply_variant
from .mapping.losses import ssim
from .mapping.map_io import load_checkpoint, save_checkpoint, save_map
from .mapping.mapper import KeyframeResult, Mapper
from .mapping.run import MappingScore, lidar_world, release_schedule
from .mapping.sh import eval_colors
from .mapping.views import prepare_view
from .odometry import LidarOdometry
from .segmentation import select_keyframes
from .types import Keyframe, SemanticTarget

log = logging.getLogger(__name__)

_POLL_S = 0.2


class PipelineError(RuntimeError):
    """The run stopped; the message says where (file, traversal, keyframe)."""


# ----------------------------------------------------------------------------------------------
# Segmentation process
# ----------------------------------------------------------------------------------------------
def _segmentation_main(root: str, hp_cfg, segmenter_kind: str, prompts: dict[int, str], in_q, out_q) -> None:
    try:
        torch.set_num_threads(1)
        from .segmentation import SemanticLabeler, make_segmenter
        seq = open_sequence(root)
        segmenter = make_segmenter(segmenter_kind)
        frames = {name: {f.stamp_ns: f for f in trav.inline_frames} for name, trav in seq.traversals.items()}
        labelers = {}
        while True:
            msg = in_q.get()
            if msg is None:
                break
            name, index, stamp_ns = msg
            frame = frames[name][stamp_ns]
            if name not in labelers:
                labelers[name] = SemanticLabeler(hp_cfg, seq.traversals[name].calibration.inline_camera, segmenter,
                                                 prompts)
            t0 = time.perf_counter()
            try:
                target = labelers[name](frame)
            except Exception as exc:  # noqa: BLE001 - reported to the parent, which stops the run
                out_q.put(("error", name, index, f"{type(exc).__name__}: {exc}"))
                continue
            finally:
                frame.release()
            out_q.put(("target", name, index, (target, time.perf_counter() - t0)))
    except BaseException:
        out_q.put(("error", None, -1, traceback.format_exc()))


class SegmentationWorker:
    """Parent side of the segmentation process: `submit(keyframe)` never blocks, `get(keyframe)`
    waits for that keyframe's SemanticTarget (keyframes are labelled in submission order)."""

    def __init__(self, root: Path, hp_cfg, segmenter_kind: str, prompts: dict[int, str]):
        ctx = mp.get_context("spawn")
        self._in, self._out = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_segmentation_main, name="arborsplat-segmentation",
                                 args=(str(root), hp_cfg, segmenter_kind, prompts, self._in, self._out),
                                 daemon=True)
        self._proc.start()
        self._done: dict[tuple[str, int], SemanticTarget] = {}
        self.seconds: dict[str, list[float]] = {}    # per traversal: segmentation + prior per keyframe

    def submit(self, kf: Keyframe) -> None:
        self._in.put((kf.traversal, int(kf.index), int(kf.stamp_ns)))

    def get(self, kf: Keyframe) -> SemanticTarget:
        key = (kf.traversal, int(kf.index))
        while key not in self._done:
            try:
                kind, name, index, payload = self._out.get(timeout=_POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise PipelineError(f"segmentation process died (exit code {self._proc.exitcode})") from None
                continue
            if kind == "error":
                where = f"{name} keyframe {index} ({kf.frame.paths.get('rgb')})" if name else "start-up"
                raise PipelineError(f"segmentation failed at {where}: {payload}")
            self._done[(name, index)] = payload[0]
            self.seconds.setdefault(name, []).append(payload[1])
        return self._done.pop(key)

    def close(self) -> None:
        if self._proc.is_alive():
            self._in.put(None)
            self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()


# ----------------------------------------------------------------------------------------------
# Keyframes of a traversal
# ----------------------------------------------------------------------------------------------
@dataclass
class Tracked:
    """Stamps and robot poses of a traversal's keyframes so far (estimate; ground truth or None)."""

    stamps_ns: list[int]
    poses: list[np.ndarray]
    gt: list[np.ndarray | None]


def keyframe_stream(trav: Traversal, cfg: RunConfig, poses: str,
                    odometry_out: list | None = None) -> Iterator[Keyframe]:
    """Keyframes of one traversal, online. "odometry": KISS-ICP on the scans, the track placed in
    the world by the ground-truth pose at its first scan pose (see the module docstring);
    "ground-truth": the selector on the ground-truth poses. `odometry_out` receives the
    LidarOdometry (its track gives the LiDAR sweep poses)."""
    if poses == "ground-truth":
        for k, frame in enumerate(select_keyframes(trav, cfg.keyframe_translation_m, cfg.keyframe_rotation_deg)):
            T = trav.gt_pose_at(frame.stamp_ns)
            yield Keyframe(k, trav.name, frame, T, T)
        return
    if poses != "odometry":
        raise ValueError(f"poses must be 'odometry' or 'ground-truth', got {poses!r}")
    odo = LidarOdometry(cfg.odometry, trav.calibration.T_robot_lidar)
    if odometry_out is not None:
        odometry_out.append(odo)
    anchor = None
    selector = KeyframeSelector(cfg.keyframe_translation_m, cfg.keyframe_rotation_deg)
    for kf in stream_keyframes(trav, odo, selector):
        if anchor is None:
            t0 = int(np.clip(odo.track[0].stamp_ns, trav.pose_stamps_ns[0], trav.pose_stamps_ns[-1]))
            anchor = trav.gt_pose_at(t0)
        yield replace(kf, T_world_robot=anchor @ kf.T_world_robot)


def _pose_at_fn(trav: Traversal, odo: LidarOdometry | None, anchor_of: Callable[[], np.ndarray]):
    """Robot poses at LiDAR point stamps for deskewing the keyframe's sweep (odometry or ground truth)."""
    if odo is None:
        return trav.gt_pose_at
    def pose_at(stamps):
        s = np.clip(np.asarray(stamps, np.int64), odo.stamps_ns[0], odo.stamps_ns[-1])
        return anchor_of() @ odo.poses_at(s)
    return pose_at


# ----------------------------------------------------------------------------------------------
# The mapper with the training-view scores the evaluation needs
# ----------------------------------------------------------------------------------------------
class ScoredMapper(Mapper):
    """`Mapper` that also keeps, for the keyframe just optimised, the SSIM (and LPIPS, when its
    weights are here) of its render against the photometric target and the render itself (right
    after the last step, before refinement, like the mapper's PSNR and labels)."""

    last_ssim: float = float("nan")
    last_lpips: float | None = None
    last_render: np.ndarray | None = None
    lpips: Lpips | None = None

    @torch.no_grad()
    def evaluate(self, view):
        psnr, labels = super().evaluate(view)
        if self.store.n_active:
            color = self.render(view)[0].color.clamp(0, 1)
        else:
            color = torch.zeros_like(view.image)
        self.last_ssim = float(ssim(color, view.image, self.window))
        self.last_lpips = self.lpips(color, view.image) if self.lpips is not None else None
        self.last_render = (color.cpu().numpy() * 255).astype(np.uint8)
        return psnr, labels


def _gaussian_colors(mapper: Mapper) -> tuple[np.ndarray, np.ndarray]:
    a = mapper.store.active
    center = a["means"].mean(0) if len(a["means"]) else torch.zeros(3)
    rgb = eval_colors(a["sh_dc"], a["sh_rest"], a["means"], center).clamp(0, 1)
    return a["means"].detach().cpu().numpy(), (rgb.detach().cpu().numpy() * 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------
# Online, a checkpoint (the whole map with its Adam moments, 256-340 B per Gaussian: 68 MB and
# 0.3 s for the demo's 263k Gaussians, tens of GB at the paper's tens of millions) would take the
# time it costs from the next keyframe's optimisation, so it is written at most this often; the
# deterministic mode writes one after every keyframe (its resume is exact at any keyframe).
ONLINE_CHECKPOINT_S = 60.0


@dataclass
class RunOptions:
    steps_per_keyframe: int | None = None   # fixed schedule; None: "until next" at `speed`
    speed: float = 1.0
    variant: str = "full"
    poses: str = "odometry"
    device: str = "cpu"
    resume: bool = False
    max_keyframes: int | None = None        # map only the first N training keyframes
    rerun: Path | None = None
    mcap: Path | None = None
    checkpoint_every_s: float | None = None  # least wall time between checkpoints [s]; 0: after
                                            # every training keyframe; None: 0 with the fixed
                                            # schedule, ONLINE_CHECKPOINT_S with "until next"

    @property
    def checkpoint_interval_s(self) -> float:
        if self.checkpoint_every_s is not None:
            return float(self.checkpoint_every_s)
        return 0.0 if self.steps_per_keyframe is not None else ONLINE_CHECKPOINT_S


@dataclass
class Progress:
    """What the progress display shows after each keyframe."""

    traversal: str
    keyframe: int                 # 1-based within the traversal
    result: KeyframeResult | None  # None for validation keyframes and replayed (resumed) ones
    seconds: float                # wall time of the keyframe in the main process
    fusion_pending: int


def _run_state(cfg: RunConfig, opts: RunOptions) -> str:
    return json.dumps({"config": to_dict(cfg), "variant": opts.variant, "poses": opts.poses,
                       "steps_per_keyframe": opts.steps_per_keyframe, "max_keyframes": opts.max_keyframes},
                      sort_keys=True)


def run_pipeline(sequence, out_dir, cfg: RunConfig | None = None, opts: RunOptions | None = None,
                 progress: Callable[[Progress], None] | None = None) -> dict:
    """Map, track and fuse a sequence online and write the run folder; then evaluate it
    (`evaluate_run`) and return the metrics (also metrics.json)."""
    from .evaluation.run_metrics import evaluate_run

    t_run = time.perf_counter()
    cfg = cfg or RunConfig()
    opts = opts or RunOptions()
    mcfg = apply_variant(cfg.mapper, opts.variant)
    if opts.steps_per_keyframe is not None:
        mcfg = replace(mcfg, steps_per_keyframe=int(opts.steps_per_keyframe)).validate()
    cfg = replace(cfg, mapper=mcfg)
    seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
    species = cfg.species or seq.species
    if species is None:
        raise PipelineError(f"{seq.root}/sequence.yaml names no species: set species= in the config")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state_json = _run_state(cfg, opts)

    ckpt_path = out / "checkpoint.pt"
    start, wall_before, ckpt = 0, 0.0, None
    if opts.resume and ckpt_path.is_file():
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["run"] != state_json:
            raise PipelineError(f"{ckpt_path}: written with another configuration or options; remove it "
                                "or run with the same ones")
        start, wall_before = int(ckpt["keyframes_done"]), float(ckpt["wall_s"])
        log.info("resuming %s after %d training keyframes", out, start)

    hp_cfg = cfg.height_prior_config(species)
    mapper = ScoredMapper(mcfg, opts.device)
    mapper.lpips, lpips_status = load_lpips(opts.device)
    log.info("LPIPS: %s", lpips_status)
    score = MappingScore()
    torch.manual_seed(mcfg.seed)
    extra: list[dict] = []       # per training keyframe: ssim, main-process seconds
    if ckpt is not None:
        mapper.load_state_dict(ckpt["mapper"])
        score.load_state_dict(ckpt["score"])
        torch.set_rng_state(ckpt["torch_rng"])
        extra = json.loads(ckpt["extra"])
    tracks = {name: Tracked([], [], []) for name in seq.traversals}
    timings: dict[str, dict] = {}
    peak = max([r["n_active_peak"] for r in score.records], default=0)
    done = start
    interrupted: BaseException | None = None

    def write_tracks() -> None:
        for name, tr in tracks.items():
            if tr.stamps_ns:
                write_tum(out / f"trajectory_{name}.tum", np.array(tr.stamps_ns), np.array(tr.poses))
                gt = [(s, g) for s, g in zip(tr.stamps_ns, tr.gt) if g is not None]
                write_tum(out / f"gt_{name}.tum", np.array([s for s, _ in gt], np.int64),
                          np.array([g for _, g in gt]).reshape(-1, 4, 4))

    written = {"at": -math.inf, "done": start}    # the last checkpoint: when, after how many keyframes

    def checkpoint(final: bool = False) -> None:
        """After a training keyframe: write the checkpoint once the interval has passed; `final`:
        unless the last one already holds every keyframe done."""
        if final:
            due = written["done"] != done
        else:
            due = time.perf_counter() - written["at"] >= opts.checkpoint_interval_s
        if not due:
            return
        written.update(at=time.perf_counter(), done=done)
        save_checkpoint(ckpt_path, {
            "run": state_json, "mapper": mapper.state_dict(), "score": score.state_dict(),
            "torch_rng": torch.get_rng_state(), "extra": json.dumps(extra), "keyframes_done": done,
            "wall_s": wall_before + time.perf_counter() - t_run})

    seg: SegmentationWorker | None = None
    helper: FusionHelper | None = None
    recorder: Recorder = make_recorder(opts.rerun, opts.mcap)
    try:
        if mcfg.semantics:     # Ours-NS runs no segmentation, so there is nothing to fuse either
            seg = SegmentationWorker(seq.root, hp_cfg, cfg.segmenter, cfg.prompt_table())
            helper = FusionHelper(cfg.fusion, publish_path=out / "semantic_cloud.ply", threads=cfg.fusion_threads)
        for name, trav in seq.traversals.items():
            train = name == "train"
            odos: list = []
            stream = keyframe_stream(trav, cfg, opts.poses, odos)
            if train and opts.max_keyframes is not None:
                stream = itertools.takewhile(lambda kf: kf.index < opts.max_keyframes, stream)
            anchor = {}
            pending: deque[Keyframe] = deque()

            def pull() -> None:
                kf = next(stream, None)
                if kf is None:
                    return
                if "T" not in anchor:
                    anchor["T"] = kf.T_world_robot @ np.linalg.inv(
                        odos[0].poses_at(kf.stamp_ns)) if odos else np.eye(4)
                if seg is not None:
                    seg.submit(kf)
                pending.append(kf)

            pose_at = _pose_at_fn(trav, odos[0] if odos else None, lambda: anchor["T"])
            T_robot_cam = trav.calibration.inline_camera.T_robot_cam
            t_sched = time.perf_counter()
            main_s: list[float] = []
            pull()
            if train and not pending:
                raise PipelineError(f"{trav.root}: no keyframe in the training traversal (too short, or no "
                                    "camera frame within the LiDAR track)")
            while pending:
                t_kf = time.perf_counter()
                kf = pending.popleft()
                pull()                          # odometry runs ahead while kf is labelled
                tr = tracks[name]
                tr.stamps_ns.append(kf.stamp_ns)
                tr.poses.append(kf.T_world_robot)
                tr.gt.append(kf.T_world_robot_gt)
                target = seg.get(kf) if seg is not None else None
                if helper is not None:
                    helper.put(FusionInput.from_keyframe(kf, target))
                    helper.poll()
                result = None
                replayed = train and kf.index < start
                if train and not replayed:
                    T_world_cam = kf.T_world_robot @ T_robot_cam
                    lidar = lidar_world(trav, kf.stamp_ns, pose_at) if mcfg.lidar_points else None
                    view = prepare_view(kf.frame, T_world_cam, target, mcfg, mapper.device, lidar)
                    known = [kf.stamp_ns] + [p.stamp_ns for p in pending]
                    stopper = None
                    if opts.steps_per_keyframe is None:
                        stopper = release_schedule(tr.stamps_ns[:-1] + known, opts.speed)(kf.index, t_sched)
                    result = mapper.process_keyframe(view, stopper)
                    score.add(result, view.gt_labels, view.labels_np)
                    peak = max(peak, result.n_active_peak)
                    extra.append({"ssim": round(mapper.last_ssim, 6),
                                  "lpips": None if mapper.last_lpips is None else round(mapper.last_lpips, 6),
                                  "main_s": round(time.perf_counter() - t_kf, 4)})
                    recorder.log_keyframe(kf.stamp_ns, name, kf.index, T_world_cam, kf.camera.K, kf.frame.rgb,
                                          mapper.last_render, view.labels_np, result.labels)
                    means, colors = _gaussian_colors(mapper)
                    recorder.log_gaussians(kf.stamp_ns, means, colors)
                    recorder.log_scalars(kf.stamp_ns, {"psnr_db": result.psnr_db, "ssim": mapper.last_ssim,
                                                       "steps": result.steps, "n_active": result.n_active,
                                                       "n_dormant": result.n_dormant})
                    done = kf.index + 1
                    checkpoint()
                elif not train:
                    recorder.log_keyframe(kf.stamp_ns, name, kf.index, kf.T_world_cam, kf.camera.K, kf.frame.rgb,
                                          None, None if target is None else target.labels, None)
                if not replayed:
                    scan_i = max(int(np.searchsorted([s for s, _ in trav.scan_files], kf.stamp_ns, "right")) - 1, 0)
                    scan = trav.load_scan(*trav.scan_files[scan_i])
                    recorder.log_scan(kf.stamp_ns, kf.T_world_robot @ trav.calibration.T_robot_lidar, scan.points)
                    recorder.log_trajectory(kf.stamp_ns, name, np.array([p[:3, 3] for p in tr.poses]))
                kf.frame.release()
                main_s.append(time.perf_counter() - t_kf)
                if progress is not None:
                    progress(Progress(name, kf.index + 1, result, time.perf_counter() - t_kf,
                                      helper.pending if helper is not None else 0))
            if train:
                checkpoint(final=True)
                save_map(out / "map.ply", mapper.store)   # the map as trained: validation never changes it
            scans = odos[0].track if odos else []
            timings[name] = {
                "sensor_s": round((trav.scan_files[-1][0] - trav.scan_files[0][0]) / 1e9, 3),
                "wall_s": round(time.perf_counter() - t_sched, 3),
                "odometry_ms_per_scan": round(1e3 * float(np.mean([p.seconds for p in scans])), 3) if scans else None,
                "segmentation_ms_per_keyframe_median": (round(1e3 * statistics.median(seg.seconds[name]), 3)
                                                        if seg is not None and seg.seconds.get(name) else None),
                "keyframe_s_median": round(statistics.median(main_s), 4) if main_s else None,
                "replayed_keyframes": start if train else 0,
            }
            timings[name]["realtime_factor"] = round(timings[name]["sensor_s"] / timings[name]["wall_s"], 4)
        fusion = helper.close() if helper is not None else None
        helper = None
    except BaseException as exc:
        interrupted = exc
        raise
    finally:
        if seg is not None:
            seg.close()
        if helper is not None:
            helper.terminate()
        if interrupted is not None:     # keep what was done: the map so far and the tracks
            save_map(out / "map.ply", mapper.store)
            write_tracks()
            recorder.close()
    write_tracks()
    if fusion is not None:
        fusion.naive.to_ply(out / "semantic_cloud_naive.ply")
        recorder.log_cloud(tracks["train"].stamps_ns[-1], fusion.fused.xyz, fusion.fused.labels)
    steps = [r["steps"] for r in score.records]
    run_info = {
        "sequence": str(seq.root), "species": species, "variant": opts.variant, "poses": opts.poses,
        "schedule": "fixed" if opts.steps_per_keyframe is not None else "until-next",
        "speed": opts.speed, "device": str(mapper.device),
        "n_keyframes_train": len(tracks["train"].stamps_ns),
        "n_keyframes_val": len(tracks["val"].stamps_ns) if "val" in tracks else 0,
        "n_gaussians": len(mapper.store), "max_active_gaussians": peak,
        "steps_per_keyframe_median": float(statistics.median(steps)) if steps else 0.0,
        "wall_s": round(wall_before + time.perf_counter() - t_run, 3),
        "fusion_ms_per_keyframe_median": (round(1e3 * float(np.median(fusion.keyframe_seconds())), 3)
                                          if fusion is not None and fusion.keyframes else None),
        "timings": timings,
        "config": to_dict(cfg),
        "train_views": {"records": score.records, "extra": extra,
                        "confusion": score.confusion.counts.tolist(),
                        "target_confusion": score.target_confusion.counts.tolist()},
    }
    atomic_write_text(out / "run.json", json.dumps(run_info, indent=1) + "\n")
    try:
        metrics = evaluate_run(out, device=opts.device, sequence=seq)
        recorder.log_scalars(tracks["train"].stamps_ns[-1], {
            k: float(metrics[k]) for k in ("psnr_train_db", "ssim_train", "psnr_val_db", "miou_tv", "miou_ho",
                                           "cloud_struct_miou_fused", "n_gaussians")
            if metrics.get(k) is not None})
    finally:
        recorder.close()
    return metrics


# ----------------------------------------------------------------------------------------------
# Command line (tools/map.py)
# ----------------------------------------------------------------------------------------------
class RichProgress:
    """Live progress of a run with rich: keyframes per traversal, steps, Gaussians, timings."""

    def __init__(self):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress as Bar, TextColumn, TimeElapsedColumn
        self.bar = Bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, p: Progress) -> None:
        if p.traversal not in self.tasks:
            self.tasks[p.traversal] = self.bar.add_task(f"{p.traversal} keyframes", total=None, info="")
        r = p.result
        if r is not None:
            info = (f"{r.steps} steps  PSNR {r.psnr_db:.2f} dB  active {r.n_active}  dormant {r.n_dormant}  "
                    f"+{r.seeded} seeded  +{r.refine.selected} densified  -{r.refine.pruned} pruned  "
                    f"{p.seconds:.1f} s/kf  fusion queue {p.fusion_pending}")
        else:
            info = f"tracked + labelled + fused  {p.seconds:.2f} s/kf  fusion queue {p.fusion_pending}"
        self.bar.update(self.tasks[p.traversal], completed=p.keyframe, info=info)


DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cpu.yaml"
DEMO_ROOT = Path(__file__).resolve().parents[1] / "data"


def map_command(sequence: Path | None, out: Path, config: Path | None = None, overrides: list[str] = (),
                arch: str = "auto", steps_per_keyframe: int | None = None, realtime: bool = False,
                speed: float = 1.0, rerun: Path | None = None, mcap: Path | None = None, variant: str = "full",
                poses: str = "odometry", resume: bool = False, max_keyframes: int | None = None,
                show_progress: bool = True, checkpoint_every_s: float | None = None) -> int:
    """tools/map.py: resolve the sequence (the cached demo when None), the config (configs/cpu.yaml
    by default) and the backend, run the pipeline with a progress display, print the headline
    metrics. Returns the exit code: 0 done, 2 bad input (message names the file), 130 interrupted."""
    from .backend import select_backend
    from .config import load_run_config
    from .configtree import ConfigError
    from .evaluation.run_metrics import HEADLINE
    from .sim.generate import ensure_demo

    try:
        cfg = load_run_config(config if config is not None else DEFAULT_CONFIG, list(overrides))
        if sequence is None:
            sequence = ensure_demo(DEMO_ROOT, progress=show_progress)
        if realtime and steps_per_keyframe is not None:
            raise ConfigError("--realtime and --steps-per-keyframe exclude each other")
        if not realtime and steps_per_keyframe is None:
            steps_per_keyframe = cfg.mapper.steps_per_keyframe
        if not realtime:   # deterministic: multi-threaded float sums (Taichi's atomics, KISS-ICP's TBB
            # reductions) depend on the thread schedule, so both run on one thread unless set
            os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", "1")
            if cfg.odometry.max_num_threads == 0:
                cfg = replace(cfg, odometry=replace(cfg.odometry, max_num_threads=1))
        backend = select_backend(arch)
        opts = RunOptions(steps_per_keyframe=None if realtime else steps_per_keyframe, speed=speed,
                          variant=variant, poses=poses, device=str(backend.device), resume=resume,
                          max_keyframes=max_keyframes, rerun=rerun, mcap=mcap,
                          checkpoint_every_s=checkpoint_every_s)
        if show_progress:
            with RichProgress() as bar:
                metrics = run_pipeline(sequence, out, cfg, opts, progress=bar)
        else:
            metrics = run_pipeline(sequence, out, cfg, opts)
    except KeyboardInterrupt:
        print(f"interrupted: what was done is in {out} (checkpoint.pt, map.ply); "
              "continue with the same command and --resume", file=sys.stderr)
        return 130
    except (DatasetError, PipelineError, FusionHelperError, ConfigError) as exc:
        print(f"error: {exc}\nwhat was done is kept in {out}", file=sys.stderr)
        return 2
    print(json.dumps({k: metrics.get(k) for k in HEADLINE}, indent=1))
    return 0
