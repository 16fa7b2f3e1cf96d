"""Keyframe selection over LiDAR odometry or ground-truth poses (Fig. 1, steps 1-2).

`stream_keyframes` is the online path the pipeline uses: it walks a traversal's scans and camera
frames in time order, registers every scan, and releases each camera frame once the odometry
track reaches its stamp (so its pose is interpolated between two scan poses, never
extrapolated); the selector then decides whether the frame is a keyframe. Camera frames before
the first scan pose (the end of the first sweep) or after the last one get no pose and are
skipped (logged with their count).

`select_keyframes` is the same selector on the ground-truth poses (studies without odometry
error).
"""
from __future__ import annotations

import logging
import math
from collections import deque
from typing import Callable, Iterator

import numpy as np

from .data.reader import CameraFrame, LidarScan, Traversal
from .geometry import rotation_angle
from .odometry import LidarOdometry, ScanPose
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


def select_keyframes(traversal: Traversal, selector: KeyframeSelector) -> list[CameraFrame]:
    """Inline-camera frames the selector picks on the ground-truth poses (frames outside the
    recorded pose span are skipped)."""
    frames = [frame for frame in traversal.inline_frames if traversal.gt_covers(frame.stamp_ns)]
    poses = traversal.gt_pose_at(np.array([f.stamp_ns for f in frames], np.int64)) if frames else []
    return [frame for frame, T in zip(frames, poses) if selector.offer(T)]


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
                yield Keyframe(index, traversal.name, frame, T, traversal.gt_pose_at(frame.stamp_ns) if traversal.gt_covers(frame.stamp_ns) else None)
                index += 1
    if early:
        log.info("%s: %d camera frames before the first scan pose: no pose, skipped", traversal.name, early)
    if pending:
        log.info("%s: %d camera frames after the last scan pose: no pose, skipped", traversal.name, len(pending))
