"""The odometry process of a run (paper Fig. 1, steps 1-2): scans in, posed keyframes out.

LiDAR odometry registers every scan of a 10 Hz LiDAR, 40-70 ms a scan on the 2-core development
machine: in the main process that was about half of each keyframe's time, spent before the
mapper got the keyframe. Here a `KeyframeSource` runs in its own process
(`arborsplat_ti.process`), which opens the sequence itself and, for each traversal the parent
asks for, sends every keyframe's index, stamp and poses (never images: the parent has the same
frames), each keyframe's LiDAR sweep deskewed into the world when the run wants it (the fusion's
range gate, the map's LiDAR points) and, at the traversal's end, its `TrackResult`.

The values are the ones of odometry in the main process running one keyframe ahead: a keyframe's
sweep is deskewed with the track as it stood when the next keyframe was posed (or the traversal
ended), and the odometry is deterministic on one thread.

Flow: the child runs at most `lookahead` keyframes ahead of those the parent has taken, so the
sweeps in the queue stay bounded when the mapper is slower than the sensor (the deterministic
schedule).
"""
from __future__ import annotations

import itertools
import logging
from collections import deque
from pathlib import Path
from typing import Iterator

import numpy as np

from ..data.reader import Traversal
from ..odometry import OdometryConfig
from ..process import WorkerProcess
from ..types import Keyframe
from .keyframe_source import KeyframeSource, TrackResult

LOOKAHEAD = 3
"""Keyframes the odometry may pose beyond those the run has taken."""

_POLL_S = 0.2


class TrackingWorkerError(RuntimeError):
    """The odometry process failed or was lost; the message says how."""


def _tracking_main(in_q, out_q, root: str, poses: str, odometry: OdometryConfig, translation_m: float,
                   rotation_deg: float, lookahead: int) -> None:
    from ..data.formats import DatasetError
    from ..data.reader import open_sequence

    logging.getLogger("arborsplat_ti.data.reader").setLevel(logging.ERROR)   # the parent said them once
    seq = open_sequence(root)
    out_q.put(("ready", None))
    while (msg := in_q.get()) is not None:
        kind, payload = msg
        if kind != "traversal":        # a credit the last traversal did not need
            continue
        name, max_keyframes, lidar = payload
        credits = lookahead

        def send(message) -> bool:
            """Send when the parent has room for it; False when it closed the worker instead."""
            nonlocal credits
            while credits == 0:
                granted = in_q.get()
                if granted is None:
                    return False
                credits += granted[1]
            credits -= 1
            out_q.put(message)
            return True

        try:
            source = KeyframeSource(seq.traversals[name], poses, odometry, translation_m, rotation_deg)
            stream = iter(source)
            if max_keyframes is not None:
                stream = itertools.takewhile(lambda kf: kf.index < max_keyframes, stream)
            last = None
            for kf in stream:
                # the last keyframe's sweep, with the track as it stands now that this one is posed
                sweep = source.lidar_world(last.stamp_ns) if last is not None and lidar else None
                if not send(("keyframe", (kf.index, kf.stamp_ns, kf.T_world_robot, kf.T_world_robot_gt))):
                    return
                if sweep is not None:
                    out_q.put(("lidar", (last.index, sweep)))
                last = kf
            if last is not None and lidar:
                out_q.put(("lidar", (last.index, source.lidar_world(last.stamp_ns))))
            out_q.put(("end", source.result()))
        except (DatasetError, ValueError) as exc:    # bad input: the parent raises it as it is
            out_q.put(("failed", exc))


class TrackingWorker:
    """Parent side: `keyframes(traversal)` yields the traversal's keyframes as the child poses
    them, `lidar_world(kf)` a keyframe's deskewed sweep, `result()` the traversal's track."""

    def __init__(self, root: Path, poses: str, odometry: OdometryConfig, translation_m: float,
                 rotation_deg: float, lookahead: int = LOOKAHEAD):
        self._proc = WorkerProcess("arborsplat-odometry", _tracking_main,
                                   (str(root), poses, odometry, translation_m, rotation_deg, lookahead))
        self._posed: deque[tuple] = deque()
        self._sweeps: dict[int, np.ndarray] = {}
        self._result: TrackResult | None = None
        self._ready = False

    def wait_ready(self) -> None:
        """Wait until the child has opened the sequence."""
        while not self._ready:
            self._receive()

    def keyframes(self, trav: Traversal, max_keyframes: int | None = None, lidar: bool = False) -> Iterator[Keyframe]:
        """The traversal's keyframes (at most `max_keyframes`), each with its frame of `trav`;
        lidar: whether `lidar_world` will be asked for their sweeps."""
        frames = {f.stamp_ns: f for f in trav.inline_frames}
        self._posed.clear()
        self._sweeps.clear()
        self._result = None
        self._proc.send(("traversal", (trav.name, max_keyframes, lidar)))
        while True:
            while not self._posed and self._result is None:
                self._receive()
            if not self._posed:
                return
            index, stamp_ns, T_world_robot, T_world_robot_gt = self._posed.popleft()
            self._proc.send(("credit", 1))
            yield Keyframe(index, trav.name, frames[stamp_ns], T_world_robot, T_world_robot_gt)

    def lidar_world(self, kf: Keyframe) -> np.ndarray:
        """(L, 3) the keyframe's sweep in the world, each point deskewed with the robot pose at its
        firing time (`KeyframeSource.lidar_world`)."""
        while kf.index not in self._sweeps:
            self._receive()
        return self._sweeps.pop(kf.index)

    def result(self) -> TrackResult:
        """The traversal's track, once the child has run through it."""
        while self._result is None:
            self._receive()
        return self._result

    def _receive(self) -> None:
        message = self._proc.expect(_POLL_S, TrackingWorkerError, "odometry process")
        if message is None:
            return
        kind, payload = message
        if kind == "ready":
            self._ready = True
        elif kind == "keyframe":
            self._posed.append(payload)
        elif kind == "lidar":
            self._sweeps[payload[0]] = payload[1]
        elif kind == "end":
            self._result = payload
        elif kind == "failed":
            raise payload
        else:   # "error": the child's traceback
            raise TrackingWorkerError(f"odometry process failed: {payload}")

    def close(self) -> None:
        self._proc.stop()
