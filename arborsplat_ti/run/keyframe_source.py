"""Keyframes of one traversal with their poses (paper Fig. 1, steps 1-2).

Poses "odometry" (the default): LiDAR odometry registers every scan and the keyframe selector
releases camera frames as the track reaches them (`keyframes.stream_keyframes`). The odometry's
own frame is the robot at its first scan pose; the track is placed in the world with the
ground-truth (GNSS/INS) pose at that first scan, as a robot starts from its GNSS fix, so both
traversals and the map share one frame. From then on only odometry is used; ATE aligns each
traversal anyway.

Poses "ground-truth": the selector on the ground-truth poses (mapping or fusion studies without
odometry error).

`lidar_world(stamp)` gives a keyframe's LiDAR sweep in the world, each point deskewed with the
robot pose at its own firing time, from the same poses the keyframes carry; `result()` what the
traversal's odometry did (every scan's pose, timings, events), once it has run.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from ..data.formats import DatasetError
from ..data.reader import POSES_DIR, Traversal
from ..keyframes import KeyframeSelector, select_keyframes, stream_keyframes
from ..odometry import LidarOdometry, OdometryConfig, ScanPose
from ..types import Keyframe

POSES = ("odometry", "ground-truth")


@dataclass
class TrackResult:
    """Every scan the odometry registered, in the world, and how it went (empty with ground-truth
    poses)."""

    scan_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (S,) pose instants
    scan_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))      # (S, 4, 4) T_world_robot
    summary: dict | None = None         # `LidarOdometry.summary()` (counts, ms per scan); None with ground-truth poses
    events: list[tuple[int, str]] = field(default_factory=list)   # (scan stamp, what) of scans not registered


class KeyframeSource:
    """`for kf in source` yields the traversal's keyframes online (each as soon as it is posed)."""

    def __init__(self, traversal: Traversal, poses: str, odometry: OdometryConfig,
                 translation_m: float, rotation_deg: float):
        if poses not in POSES:
            raise ValueError(f"poses must be one of {POSES}, got {poses!r}")
        if poses == "ground-truth" and not traversal.has_ground_truth:
            raise DatasetError(traversal.root / POSES_DIR, "no ground-truth poses for --poses ground-truth; map with "
                                                           "--poses odometry")
        self.traversal = traversal
        self.selector = KeyframeSelector(translation_m, rotation_deg)
        self.odometry = (LidarOdometry(odometry, traversal.calibration.T_robot_lidar)
                         if poses == "odometry" else None)
        self.T_world_odom: np.ndarray | None = None   # (4, 4) the odometry frame in the world

    @property
    def scans(self) -> list[ScanPose]:
        """Every registered scan's pose in the odometry frame (empty with ground-truth poses)."""
        return list(self.odometry.track) if self.odometry is not None else []

    def result(self) -> TrackResult:
        """The odometry's track so far in the world (the odometry frame placed by its anchor)."""
        if self.odometry is None:
            return TrackResult()
        scans = self.scans
        anchor = np.eye(4) if self.T_world_odom is None else self.T_world_odom
        return TrackResult(np.array([s.stamp_ns for s in scans], np.int64),
                           np.array([anchor @ s.T_world_robot for s in scans]).reshape(-1, 4, 4),
                           self.odometry.summary(), list(self.odometry.events))

    def __iter__(self) -> Iterator[Keyframe]:
        trav = self.traversal
        if self.odometry is None:
            for k, frame in enumerate(select_keyframes(trav, self.selector)):
                T = trav.gt_pose_at(frame.stamp_ns)
                yield Keyframe(k, trav.name, frame, T, T)
            return
        for kf in stream_keyframes(trav, self.odometry, self.selector):
            if self.T_world_odom is None:   # the GNSS fix at the first scan pose, if there is one
                self.T_world_odom = self._world_anchor(self.odometry.track[0].stamp_ns)
            kf.T_world_robot = self.T_world_odom @ kf.T_world_robot
            yield kf

    def _world_anchor(self, stamp_ns: int) -> np.ndarray:
        trav = self.traversal
        if not trav.has_ground_truth:      # no GNSS: the world is the robot at its first scan pose
            return np.eye(4)
        return trav.gt_pose_at(int(np.clip(stamp_ns, trav.pose_stamps_ns[0], trav.pose_stamps_ns[-1])))

    def robot_poses_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(U,) stamps -> (U, 4, 4) T_world_robot, clamped to the span of the poses."""
        if self.odometry is None:
            span = self.traversal.pose_stamps_ns
            return self.traversal.gt_pose_at(np.clip(np.asarray(stamps_ns, np.int64), span[0], span[-1]))
        s = np.clip(np.asarray(stamps_ns, np.int64), self.odometry.stamps_ns[0], self.odometry.stamps_ns[-1])
        return self.T_world_odom @ self.odometry.poses_at(s)

    def lidar_world(self, stamp_ns: int) -> np.ndarray:
        """(L, 3) world points of the sweep before `stamp_ns`, each deskewed with the robot pose
        at its own firing time."""
        trav = self.traversal
        scan = trav.scan_before(stamp_ns)
        if len(scan.points) == 0:
            return np.zeros((0, 3))
        t_ns = scan.stamp_ns + np.round(scan.t.astype(np.float64) * 1e9).astype(np.int64)
        times, inverse = np.unique(t_ns, return_inverse=True)
        T = self.robot_poses_at(times) @ trav.calibration.T_robot_lidar     # (U, 4, 4) T_world_lidar
        Ti = T[inverse.reshape(-1)]
        return np.einsum("nij,nj->ni", Ti[:, :3, :3], scan.points.astype(np.float64)) + Ti[:, :3, 3]
