"""Keyframe selection over LiDAR odometry, and tracking of whole traversals (Fig. 1, steps 1-2).

`stream_keyframes` is the online path the pipeline uses: it walks a traversal's scans and camera
frames in time order, registers every scan, and releases each camera frame once the odometry
track reaches its stamp (so its pose is interpolated between two scan poses, never
extrapolated); the selector then decides whether the frame is a keyframe. Camera frames before
the first scan pose (the end of the first sweep) or after the last one get no pose and are
skipped (logged with their count).

`track_sequence` runs both traversals, scores each against the ground truth (ATE, aligned per
traversal) and writes the TUM files that tools/track.py promises.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .data.reader import CameraFrame, LidarScan, Sequence, Traversal
from .evaluation.trajectory import AteResult, absolute_trajectory_error, path_length, write_tum
from .geometry import rotation_angle
from .odometry import LidarOdometry, OdometryConfig, ScanPose
from .types import Keyframe

log = logging.getLogger(__name__)


class KeyframeSelector:
    """First frame, then every frame whose pose moved >= translation_m or turned >= rotation_deg
    since the last keyframe."""

    def __init__(self, translation_m: float = 1.0, rotation_deg: float = 15.0):
        if not translation_m > 0 or not rotation_deg > 0:
            raise ValueError(f"keyframe thresholds must be positive, got {translation_m} m, {rotation_deg} deg")
        self.translation_m = float(translation_m)
        self.rotation_rad = math.radians(rotation_deg)
        self.last: np.ndarray | None = None  # (4, 4) pose of the last keyframe

    def offer(self, T_world_robot: np.ndarray) -> bool:
        """True (and remember the pose) if a frame at this robot pose is a keyframe."""
        if self.last is not None:
            moved = np.linalg.norm(T_world_robot[:3, 3] - self.last[:3, 3])
            turned = rotation_angle(self.last[:3, :3].T @ T_world_robot[:3, :3])
            if moved < self.translation_m and turned < self.rotation_rad:
                return False
        self.last = np.array(T_world_robot, dtype=np.float64)
        return True


def _gt_at(traversal: Traversal, stamp_ns: int) -> np.ndarray | None:
    stamps = traversal.pose_stamps_ns
    if stamps[0] <= stamp_ns <= stamps[-1]:
        return traversal.gt_pose_at(stamp_ns)
    return None


def stream_keyframes(traversal: Traversal, odometry: LidarOdometry, selector: KeyframeSelector,
                     on_scan: Callable[[ScanPose | None], None] | None = None) -> Iterator[Keyframe]:
    """Register the traversal's scans in time order and yield keyframes of its inline camera online.

    `odometry` keeps the per-scan track (read it afterwards); `on_scan` is called after each scan."""
    pending: deque[CameraFrame] = deque()
    early = 0
    index = 0
    for event in traversal.events():
        if isinstance(event, LidarScan):
            pose = odometry.register_scan(event)
            if on_scan is not None:
                on_scan(pose)
        else:
            pending.append(event)
        # Release every waiting frame the track now reaches.
        while pending and odometry.latest_stamp_ns is not None:
            frame = pending[0]
            if frame.stamp_ns > odometry.latest_stamp_ns:
                break
            pending.popleft()
            if not odometry.covers(frame.stamp_ns):
                early += 1
                continue
            T = odometry.poses_at(frame.stamp_ns)
            if selector.offer(T):
                yield Keyframe(index, traversal.name, frame, T, _gt_at(traversal, frame.stamp_ns))
                index += 1
    if early:
        log.info("%s: %d camera frames before the first scan pose: no pose, skipped", traversal.name, early)
    if pending:
        log.info("%s: %d camera frames after the last scan pose: no pose, skipped", traversal.name, len(pending))


@dataclass
class TraversalTrack:
    """Odometry and keyframes of one traversal, scored against its ground truth."""

    name: str
    keyframes: list[Keyframe]
    scans: list[ScanPose]            # every scan's pose ("registered" or "predicted")
    frame_stamps_ns: np.ndarray      # (F,) inline-camera frames within the track
    frame_poses: np.ndarray          # (F, 4, 4) their interpolated robot poses
    ate: AteResult | None            # over keyframes with ground truth; None if there are none
    gt_path_length_m: float          # ground-truth path over the track's time span

    @property
    def keyframe_stamps_ns(self) -> np.ndarray:
        return np.array([k.stamp_ns for k in self.keyframes], dtype=np.int64)

    @property
    def keyframe_poses(self) -> np.ndarray:
        return np.array([k.T_world_robot for k in self.keyframes]).reshape(-1, 4, 4)

    @property
    def ms_per_scan(self) -> float:
        return 1e3 * float(np.mean([s.seconds for s in self.scans])) if self.scans else float("nan")

    @property
    def n_predicted(self) -> int:
        return sum(s.status == "predicted" for s in self.scans)


def track_traversal(traversal: Traversal, config: OdometryConfig | None = None,
                    translation_m: float = 1.0, rotation_deg: float = 15.0,
                    progress: Callable[[int, int], None] | None = None) -> TraversalTrack:
    """Odometry over a whole traversal; `progress(done_scans, total_scans)` after each scan."""
    odometry = LidarOdometry(config or OdometryConfig(), traversal.calibration.T_robot_lidar)
    total = len(traversal.scan_files)
    done = 0

    def on_scan(_pose):
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    keyframes = list(stream_keyframes(traversal, odometry, KeyframeSelector(translation_m, rotation_deg), on_scan))
    if not odometry.track:
        raise ValueError(f"{traversal.name}: no scan could be registered")
    frame_stamps = np.array([f.stamp_ns for f in traversal.inline_frames if odometry.covers(f.stamp_ns)],
                            dtype=np.int64)
    frame_poses = odometry.poses_at(frame_stamps) if len(frame_stamps) else np.zeros((0, 4, 4))
    scored = [k for k in keyframes if k.T_world_robot_gt is not None]
    ate = (absolute_trajectory_error(np.array([k.T_world_robot for k in scored]),
                                     np.array([k.T_world_robot_gt for k in scored])) if scored else None)
    t0, t1 = odometry.track[0].stamp_ns, odometry.track[-1].stamp_ns
    in_span = (traversal.pose_stamps_ns >= t0) & (traversal.pose_stamps_ns <= t1)
    return TraversalTrack(traversal.name, keyframes, list(odometry.track), frame_stamps, frame_poses, ate,
                          path_length(traversal.T_world_robot[in_span]) if in_span.any() else 0.0)


def track_sequence(sequence: Sequence, config: OdometryConfig | None = None, out_dir=None,
                   translation_m: float = 1.0, rotation_deg: float = 15.0,
                   progress: Callable[[str, int, int], None] | None = None) -> dict[str, TraversalTrack]:
    """Track every traversal of a sequence; with `out_dir`, write per traversal NAME:

    keyframes_NAME.tum (estimated keyframe robot poses), gt_NAME.tum (ground truth at the same
    stamps, keyframes with ground truth only) and odometry_NAME.tum (every scan's pose)."""
    results = {}
    for name, traversal in sequence.traversals.items():
        report = None if progress is None else (lambda done, total, _n=name: progress(_n, done, total))
        track = track_traversal(traversal, config, translation_m, rotation_deg, report)
        results[name] = track
        if out_dir is not None:
            out = Path(out_dir)
            write_tum(out / f"keyframes_{name}.tum", track.keyframe_stamps_ns, track.keyframe_poses)
            scored = [k for k in track.keyframes if k.T_world_robot_gt is not None]
            write_tum(out / f"gt_{name}.tum", np.array([k.stamp_ns for k in scored], dtype=np.int64),
                      np.array([k.T_world_robot_gt for k in scored]).reshape(-1, 4, 4))
            write_tum(out / f"odometry_{name}.tum", np.array([s.stamp_ns for s in track.scans], dtype=np.int64),
                      np.array([s.T_world_robot for s in track.scans]))
    return results
