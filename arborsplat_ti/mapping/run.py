"""Map a sequence's training traversal: keyframes -> semantic targets -> mapper -> map + metrics.

`run_mapping` maps from ground-truth poses without the rest of the pipeline (tests, benchmarks:
tools/bench.py map); tools/map.py runs the whole pipeline (arborsplat_ti/pipeline.py), which reuses
these pieces (`Mapper`, `MappingScore`, `lidar_world`, `release_schedule`). Keyframes are selected on the ground-truth poses with the pipeline's
selector (1.0 m / 15 deg). Targets come from the precomputed segmenter scores and the height
prior (raw labels for the "no height prior" variant; none for Ours-NS).

Training-view metrics (paper Sec. IV-B) are taken right after each keyframe's last step: PSNR of
the colour render against the photometric target (sky black) at the render resolution, averaged
over keyframes; IoU from one confusion matrix pooled over all keyframes at the label resolution
against the ground-truth labels (nearest-resampled), ignore pixels excluded; rendered labels are
the argmax of the semantic channels, sky where the accumulated opacity is below 0.1.

Run folder: map.ply (every Gaussian), metrics.json, checkpoint.pt (after every
`checkpoint_every` keyframes; `resume=True` continues from it and, with the fixed schedule, gives
the same map as an uninterrupted run: the targets are reproducible, the ground plane's RANSAC
being seeded).
"""
from __future__ import annotations

import json
import logging
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..classes import PROMPTS
from ..configtree import to_dict
from ..data.formats import atomic_write_text
from ..data.reader import CameraFrame, Sequence, Traversal, open_sequence
from ..evaluation.semantic import ConfusionMatrix
from ..segmentation import GroundPlaneTracker, PrecomputedSegmenter, apply_height_prior, camera_up, for_species
from ..segmentation.labeling import select_keyframes
from ..types import SemanticTarget
from .config import MapperConfig
from .map_io import load_checkpoint, save_checkpoint, save_map
from .mapper import KeyframeResult, Mapper
from .refinement import DensifyStats
from .views import prepare_view

log = logging.getLogger(__name__)


class TargetMaker:
    """Semantic targets of consecutive keyframes of one traversal (the tracker keeps the running
    ground plane, so call it once per keyframe, in order)."""

    def __init__(self, sequence: Sequence, cfg: MapperConfig, species: str | None = None):
        species = species or sequence.species
        if species is None:
            raise ValueError(f"{sequence.root}/sequence.yaml names no species (needed for the height bands)")
        self.hp = for_species(species, enabled=cfg.height_prior, label_width=cfg.label_width,
                              label_height=cfg.label_height)
        self.tracker = GroundPlaneTracker(self.hp.plane, camera_up(sequence.calibration.inline_camera))
        self.segmenter = PrecomputedSegmenter()

    def __call__(self, frame: CameraFrame) -> SemanticTarget:
        return apply_height_prior(self.segmenter.scores(frame, PROMPTS), frame, self.tracker, self.hp)


@dataclass
class MappingScore:
    """Training-view scores accumulated over keyframes."""

    confusion: ConfusionMatrix = field(default_factory=ConfusionMatrix)
    target_confusion: ConfusionMatrix = field(default_factory=ConfusionMatrix)  # supervision vs GT
    agreement: ConfusionMatrix = field(default_factory=ConfusionMatrix)  # map vs its supervision
    records: list[dict] = field(default_factory=list)

    def add(self, result: KeyframeResult, gt: np.ndarray | None, target_labels: np.ndarray | None) -> None:
        if gt is not None and result.labels is not None:
            self.confusion.update(gt, result.labels)
        if gt is not None and target_labels is not None:
            self.target_confusion.update(gt, target_labels)
        if target_labels is not None and result.labels is not None:
            self.agreement.update(target_labels, result.labels)
        self.records.append({
            "stamp_ns": result.stamp_ns, "steps": result.steps, "psnr_db": round(result.psnr_db, 4),
            "seeded": result.seeded, "kept": result.swap.kept, "deactivated": result.swap.deactivated,
            "reactivated": result.swap.reactivated, "densified": result.refine.selected,
            "split": result.refine.split, "pruned": result.refine.pruned,
            "densified_per_class": result.refine.selected_per_class,
            "n_active_peak": result.n_active_peak, "n_active": result.n_active, "n_dormant": result.n_dormant,
            "loss_first": result.loss_first, "loss_last": result.loss_last, "weights": result.weights,
            "seconds": {k: round(v, 4) for k, v in result.seconds.items()},
        })

    def state_dict(self) -> dict:
        return {"confusion": torch.from_numpy(self.confusion.counts),
                "target_confusion": torch.from_numpy(self.target_confusion.counts),
                "agreement": torch.from_numpy(self.agreement.counts), "records": json.dumps(self.records)}

    def load_state_dict(self, state: dict) -> None:
        self.confusion.counts = state["confusion"].numpy().copy()
        self.target_confusion.counts = state["target_confusion"].numpy().copy()
        self.agreement.counts = state["agreement"].numpy().copy()
        self.records = json.loads(state["records"])


def lidar_world(traversal: Traversal, stamp_ns: int,
                pose_at: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(L, 3) world points of the LiDAR sweep that started last before `stamp_ns` (the first one if
    none did), each point deskewed with the robot pose at its own firing time `pose_at(stamps)`."""
    stamps = np.array([s for s, _ in traversal.scan_files], np.int64)
    i = max(int(np.searchsorted(stamps, stamp_ns, side="right")) - 1, 0)
    scan = traversal.load_scan(*traversal.scan_files[i])
    if len(scan.points) == 0:
        return np.zeros((0, 3))
    t_ns = scan.stamp_ns + np.round(scan.t.astype(np.float64) * 1e9).astype(np.int64)
    lo, hi = traversal.pose_stamps_ns[0], traversal.pose_stamps_ns[-1]
    times, inverse = np.unique(np.clip(t_ns, lo, hi), return_inverse=True)
    T = pose_at(times) @ traversal.calibration.T_robot_lidar             # (U, 4, 4) T_world_lidar
    p = scan.points.astype(np.float64)
    Ti = T[inverse.reshape(-1)]
    return np.einsum("nij,nj->ni", Ti[:, :3, :3], p) + Ti[:, :3, 3]


def release_schedule(stamps_ns: list[int], speed: float) -> Callable[[int, float], Callable[[], bool]]:
    """The "until next" schedule in replay: keyframe k+1 is released (stamp_{k+1} - stamp_0) / speed
    seconds after the run starts; the last keyframe gets the median keyframe interval. Returns
    `stopper(k, t_start)` -> the `should_stop` callable for keyframe k."""
    rel = (np.asarray(stamps_ns, np.int64) - stamps_ns[0]) / 1e9 / speed
    gap = float(np.median(np.diff(rel))) if len(rel) > 1 else 1.0 / speed
    nxt = np.append(rel[1:], rel[-1] + gap)

    def stopper(k: int, t_start: float) -> Callable[[], bool]:
        deadline = t_start + float(nxt[k])
        return lambda: time.perf_counter() >= deadline
    return stopper


def run_mapping(sequence, out_dir, cfg: MapperConfig | None = None, *, poses: str = "ground-truth",
                variant: str = "full", schedule: str = "fixed", replay_speed: float = 1.0,
                max_keyframes: int | None = None, device: str = "cpu", resume: bool = False,
                checkpoint_every: int = 1,
                progress: Callable[[int, int, KeyframeResult], None] | None = None) -> dict:
    """Map the training traversal and write the run folder; returns the metrics (also metrics.json).

    out_dir None: nothing is written (benchmarks).

    schedule "fixed": cfg.steps_per_keyframe steps per keyframe (deterministic); "until-next":
    optimize each keyframe until the next one is released by a replay of the keyframe stamps at
    `replay_speed` x real time (the online behaviour; step counts depend on the machine)."""
    t_run = time.perf_counter()
    cfg = (cfg or MapperConfig()).validate()
    if poses != "ground-truth":
        raise ValueError(f"poses {poses!r}: only 'ground-truth' is mapped here (odometry poses come with "
                         "the end-to-end pipeline)")
    if schedule not in ("fixed", "until-next"):
        raise ValueError(f"schedule must be 'fixed' or 'until-next', got {schedule!r}")
    seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
    save = out_dir is not None
    out = Path(out_dir) if save else None
    if save:
        out.mkdir(parents=True, exist_ok=True)
    trav = seq.train
    frames = select_keyframes(trav)
    if max_keyframes is not None:
        frames = frames[:max_keyframes]
    if not frames:
        raise ValueError(f"{trav.root}: no keyframe within the ground-truth poses")
    T_robot_cam = trav.calibration.inline_camera.T_robot_cam
    targets = TargetMaker(seq, cfg) if cfg.semantics else None
    mapper = Mapper(cfg, device)
    score = MappingScore()
    torch.manual_seed(cfg.seed)

    ckpt_path = out / "checkpoint.pt" if save else None
    start, wall_before = 0, 0.0
    if resume and save and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        if state["config"] != json.dumps(to_dict(cfg), sort_keys=True) or state["variant"] != variant:
            raise ValueError(f"{ckpt_path}: the checkpoint was written with another configuration; "
                             "remove it or run with the same options")
        mapper.load_state_dict(state["mapper"])
        score.load_state_dict(state["score"])
        torch.set_rng_state(state["torch_rng"])
        start, wall_before = int(state["keyframes_done"]), float(state["wall_s"])
        if targets is not None:   # replay the ground-plane tracker over the keyframes already mapped
            for frame in frames[:start]:
                targets(frame)
        log.info("resuming %s after %d keyframes", out, start)

    stopper = release_schedule([f.stamp_ns for f in frames], replay_speed) if schedule == "until-next" else None
    t_sched = time.perf_counter()
    peak = max([r["n_active_peak"] for r in score.records], default=0)
    for k in range(start, len(frames)):
        frame = frames[k]
        T_world_cam = trav.gt_pose_at(frame.stamp_ns) @ T_robot_cam
        target = targets(frame) if targets is not None else None
        lidar = lidar_world(trav, frame.stamp_ns, trav.gt_pose_at) if cfg.lidar_points else None
        view = prepare_view(frame, T_world_cam, target, cfg, mapper.device, lidar)
        result = mapper.process_keyframe(view, None if stopper is None else stopper(k, t_sched))
        score.add(result, view.gt_labels, view.labels_np)
        peak = max(peak, result.n_active_peak)
        frame.release()
        if progress is not None:
            progress(k + 1, len(frames), result)
        if save and checkpoint_every > 0 and ((k + 1) % checkpoint_every == 0 or k + 1 == len(frames)):
            save_checkpoint(ckpt_path, {
                "config": json.dumps(to_dict(cfg), sort_keys=True), "variant": variant,
                "mapper": mapper.state_dict(), "score": score.state_dict(), "torch_rng": torch.get_rng_state(),
                "keyframes_done": k + 1, "wall_s": wall_before + time.perf_counter() - t_run,
            })

    n_total = len(mapper.store)
    if save:
        save_map(out / "map.ply", mapper.store)
    metrics = summarize(score, mapper, cfg, variant, n_total, peak,
                        wall_before + time.perf_counter() - t_run, str(seq.root), schedule)
    if save:
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1) + "\n")
    return metrics


def summarize(score: MappingScore, mapper: Mapper, cfg: MapperConfig, variant: str, n_total: int,
              peak: int, wall_s: float, sequence: str, schedule: str) -> dict:
    recs = score.records
    steps = [r["steps"] for r in recs]
    opt_s = sum(r["seconds"]["optimize"] for r in recs)
    kf_s = [sum(r["seconds"].values()) for r in recs]
    sem = score.confusion.summary()
    tgt = score.target_confusion.summary()
    agree = score.agreement.summary()
    bytes_pg = mapper.store.bytes_per_gaussian(DensifyStats.BYTES_PER_GAUSSIAN)
    return {
        "sequence": sequence, "variant": variant, "poses": "ground-truth", "schedule": schedule,
        "n_keyframes": len(recs),
        "psnr_train_db": round(float(np.mean([r["psnr_db"] for r in recs])), 4),
        "miou_tv": sem["miou"], "struct_miou_tv": sem["miou_structural"], "tree_miou_tv": sem["miou_tree"],
        "iou_tv": sem["iou"], "accuracy_tv": sem["accuracy"],
        "target_miou": tgt["miou"], "target_iou": tgt["iou"],              # supervision vs ground truth
        "miou_tv_vs_target": agree["miou"], "iou_tv_vs_target": agree["iou"],  # map vs its supervision
        "n_gaussians": n_total, "n_active_final": mapper.store.n_active, "n_dormant_final": mapper.store.n_dormant,
        "max_active_gaussians": peak,
        "steps_per_keyframe_median": float(statistics.median(steps)) if steps else 0.0,
        "steps_total": int(sum(steps)),
        "steps_per_s": round(sum(steps) / opt_s, 4) if opt_s > 0 else None,
        "keyframe_s_median": round(float(statistics.median(kf_s)), 4) if kf_s else None,
        "wall_s": round(wall_s, 3),
        "bytes_per_gaussian": bytes_pg,
        "render_size": [cfg.render_width, cfg.render_height], "label_size": [cfg.label_width, cfg.label_height],
        "protocol": "training views right after their last step; PSNR at the render size against the "
                    "photometric target (sky black), mean over keyframes; IoU from one confusion matrix "
                    "pooled over keyframes at the label size against ground-truth labels (nearest), "
                    "ignore excluded, opacity < sky_alpha -> sky",
        "config": to_dict(cfg),
        "keyframes": recs,
    }
