"""What a run keeps of each keyframe besides the map: poses, labels, timings, recording, progress.

- tracks: the keyframes' estimated (and ground-truth) robot poses -> trajectory_NAME.tum and
  gt_NAME.tum, and every scan's odometry pose -> odometry_NAME.tum;
- labels: each keyframe's corrected labels -> labels/NAME/<stamp>.png (class ids at the label
  resolution, 255 = ignore) and their scores against ground truth (`evaluation.labels`);
- timings per traversal (run.json `timings`);
- the rerun / MCAP recording (`io.recording`) and the progress callback.
"""
from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..data.formats import stamp_name, write_labels
from ..data.reader import Traversal
from ..evaluation.labels import LabelScore
from ..evaluation.trajectory import write_tum
from ..io.recording import Recorder
from ..mapping.mapper import KeyframeResult, Mapper
from ..mapping.sh import eval_colors
from ..mapping.views import KeyframeView
from ..types import Keyframe, SemanticTarget
from .keyframe_source import TrackResult


LATE_S = 0.05
"""A keyframe begun more than this after its release is late [s] (the bookkeeping between two
keyframes takes a few milliseconds)."""


@dataclass
class MappedKeyframe:
    """A training keyframe as the mapper left it."""

    result: KeyframeResult
    view: KeyframeView
    ssim: float


@dataclass
class Progress:
    """What the progress display shows after each keyframe."""

    traversal: str
    keyframe: int                 # 1-based within the traversal
    result: KeyframeResult | None  # None for keyframes that were not mapped (validation, replayed)
    seconds: float                # wall time of the keyframe in the main process
    fusion_pending: int


@dataclass
class Track:
    """Stamps and robot poses of a traversal's keyframes so far (estimate; ground truth or None)."""

    stamps_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    gt: list[np.ndarray | None] = field(default_factory=list)
    scan_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (S,) every scan
    scan_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))     # (S, 4, 4) T_world_robot


def _gaussian_colors(mapper: Mapper) -> tuple[np.ndarray, np.ndarray]:
    a = mapper.store.active
    center = a["means"].mean(0) if len(a["means"]) else torch.zeros(3)
    rgb = eval_colors(a["sh_dc"], a["sh_rest"], a["means"], center).clamp(0, 1)
    return a["means"].detach().cpu().numpy(), (rgb.detach().cpu().numpy() * 255).astype(np.uint8)


class RunJournal:
    def __init__(self, out: Path, recorder: Recorder, progress: Callable[[Progress], None] | None):
        self.out = out
        self.recorder = recorder
        self.progress = progress
        self.tracks: dict[str, Track] = {}
        self.label_scores: dict[str, LabelScore] = {}
        self.timings: dict[str, dict] = {}
        self._keyframe_s: list[float] = []
        self._late_s: list[float] = []     # "until next": each mapped keyframe's start after its release [s]
        self._t_traversal = 0.0

    def start_traversal(self, name: str) -> None:
        self.tracks[name] = Track()
        self._keyframe_s = []
        self._late_s = []
        self._t_traversal = time.perf_counter()

    def pose(self, kf: Keyframe) -> None:
        track = self.tracks[kf.traversal]
        track.stamps_ns.append(kf.stamp_ns)
        track.poses.append(kf.T_world_robot)
        track.gt.append(kf.T_world_robot_gt)

    def labels(self, kf: Keyframe, target: SemanticTarget) -> None:
        write_labels(self.out / "labels" / kf.traversal / f"{stamp_name(kf.stamp_ns)}.png", target.labels)
        self.label_scores.setdefault(kf.traversal, LabelScore()).add(kf.frame, target)

    def keyframe(self, kf: Keyframe, target: SemanticTarget | None, mapped: MappedKeyframe | None,
                 mapper: Mapper | None, trav: Traversal, t_kf: float, fusion_pending: int) -> None:
        """Record a keyframe that was processed this run (not replayed), then report progress."""
        if self.recorder.enabled:      # nothing to convert or look up for a run without a recording
            self._record(kf, target, mapped, mapper, trav)
        self.report(kf, None if mapped is None else mapped.result, t_kf, fusion_pending)

    def _record(self, kf: Keyframe, target: SemanticTarget | None, mapped: MappedKeyframe | None,
                mapper: Mapper | None, trav: Traversal) -> None:
        rec = self.recorder
        if mapped is not None:
            r, v = mapped.result, mapped.view
            render = (r.render.cpu().numpy() * 255).astype(np.uint8)
            rec.log_keyframe(kf.stamp_ns, kf.traversal, kf.index, kf.T_world_cam, kf.camera.K, kf.frame.rgb,
                             render, v.labels_np, r.labels)
            rec.log_gaussians(kf.stamp_ns, *_gaussian_colors(mapper))
            rec.log_scalars(kf.stamp_ns, {"psnr_db": r.psnr_db, "ssim": mapped.ssim, "steps": r.steps,
                                          "n_active": r.n_active, "n_dormant": r.n_dormant})
        else:
            rec.log_keyframe(kf.stamp_ns, kf.traversal, kf.index, kf.T_world_cam, kf.camera.K, kf.frame.rgb,
                             None, None if target is None else target.labels, None)
        scan = trav.scan_before(kf.stamp_ns)
        rec.log_scan(kf.stamp_ns, kf.T_world_robot @ trav.calibration.T_robot_lidar, scan.points)
        rec.log_trajectory(kf.stamp_ns, kf.traversal, np.array([p[:3, 3] for p in self.tracks[kf.traversal].poses]))

    def late(self, seconds: float) -> None:
        """A mapped keyframe began `seconds` after the replay released it."""
        self._late_s.append(float(seconds))

    def report(self, kf: Keyframe, result: KeyframeResult | None, t_kf: float, fusion_pending: int) -> None:
        seconds = time.perf_counter() - t_kf
        self._keyframe_s.append(seconds)
        if self.progress is not None:
            self.progress(Progress(kf.traversal, kf.index + 1, result, seconds, fusion_pending))

    def end_traversal(self, trav: Traversal, odometry: TrackResult, label_seconds: list[float] | None,
                      replayed: int) -> None:
        track = self.tracks[trav.name]
        track.scan_stamps_ns = odometry.scan_stamps_ns
        track.scan_poses = odometry.scan_poses
        summary = odometry.summary or {}
        wall = time.perf_counter() - self._t_traversal
        timing = {
            "sensor_s": round((trav.scan_files[-1][0] - trav.scan_files[0][0]) / 1e9, 3),
            "wall_s": round(wall, 3),
            "odometry_ms_per_scan": (round(summary["ms_per_scan"], 3)
                                     if summary.get("ms_per_scan") is not None else None),
            "segmentation_ms_per_keyframe_median": (round(1e3 * statistics.median(label_seconds), 3)
                                                    if label_seconds else None),
            "keyframe_s_median": round(statistics.median(self._keyframe_s), 4) if self._keyframe_s else None,
            "replayed_keyframes": replayed,
            # "until next": keyframes whose processing began over LATE_S after the replay released
            # them, and the latest start
            "keyframes_late": sum(s > LATE_S for s in self._late_s) if self._late_s else None,
            "late_s_max": round(max(self._late_s), 3) if self._late_s else None,
            "scans_predicted": summary.get("predicted", 0),
            # settings in use, registered / predicted / degenerate / not deskewed scans
            "odometry": odometry.summary,
        }
        timing["realtime_factor"] = round(timing["sensor_s"] / timing["wall_s"], 4)
        self.timings[trav.name] = timing
        for stamp_ns, what in odometry.events:   # scans not registered (degenerate, too few points), what was done
            self.recorder.log_warning(stamp_ns, f"odometry/{trav.name}", f"scan {stamp_ns}: {what}")

    def write_tracks(self) -> None:
        for name, tr in self.tracks.items():
            if not tr.stamps_ns:
                continue
            write_tum(self.out / f"trajectory_{name}.tum", np.array(tr.stamps_ns), np.array(tr.poses))
            gt = [(s, g) for s, g in zip(tr.stamps_ns, tr.gt) if g is not None]
            write_tum(self.out / f"gt_{name}.tum", np.array([s for s, _ in gt], np.int64),
                      np.array([g for _, g in gt]).reshape(-1, 4, 4))
            if len(tr.scan_stamps_ns):
                write_tum(self.out / f"odometry_{name}.tum", tr.scan_stamps_ns, tr.scan_poses)
