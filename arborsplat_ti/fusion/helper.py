"""The label-transfer helper process (paper Sec. III-D, Fig. 1): keyframes in, semantic cloud out.

    helper = FusionHelper(cfg, publish_path=run_dir / "semantic_cloud.ply")
    for each keyframe:   helper.put(FusionInput.from_keyframe(kf, target))   # never blocks
    helper.poll()        # statuses of the keyframes fused so far (non-blocking)
    result = helper.close()   # all keyframes fused; result.fused / result.naive clouds

Process: a spawned child (`arborsplat_ti.process.WorkerProcess`: it exits with its parent;
Taichi and torch are initialised inside it, on the CPU, with `threads` threads: the mapper keeps
the rest of the machine), running a `SemanticCloud`.

Input: an unbounded `multiprocessing.Queue`; `put` validates the record and calls
`put_nowait`, which only appends to the queue's buffer (a feeder thread pickles and sends it),
so the producer never waits for the helper and no keyframe is ever dropped. A helper that falls
behind shows as a growing `pending` count (keyframes put but not yet fused) and costs memory,
not keyframes.

Publication: the child range-gates, votes and height-gates the fused cloud, drops its sky voxels
(`SemanticCloud.fused_cloud`) and, when `publish_path` is set, writes it as PLY atomically
(temporary file + rename: readers never see a half file). That costs time in proportion to the
cloud, so on a long route it would come to dominate each keyframe and the helper would fall
behind: a publication that took p seconds is followed by the next only after p (1 - s) / s
seconds (s = `FusionConfig.publish_share`), and once more after the last keyframe. After each
keyframe a small `FusionStatus` (counts, timings, the last publication's class counts) goes back
on an output queue.

Shutdown: `close()` sends an end marker behind the last keyframe, waits for the child to fuse
everything, receives the final naive and fused clouds and checks that every keyframe put was
fused. If the child dies (exception, killed), the next `put`/`poll`/`close` raises
`FusionHelperError` with its exit code and, when it raised, its traceback.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..classes import CLASS_NAMES
from ..data.formats import DatasetError
from ..process import WorkerProcess
from .cloud import KeyframeFusionStats, PublishedStats, SemanticCloud
from .config import FusionConfig
from .height_gate import HeightGateStats
from .records import FusionInput, SemanticCloudPoints

_END = None
_POLL_S = 0.2


class FusionHelperError(RuntimeError):
    """The fusion helper process failed or was lost; the message says how."""


@dataclass
class FusionStatus:
    """Sent after each fused keyframe."""

    keyframes: int                  # fused so far
    voxels: int                     # fused cloud, as last published
    naive_voxels: int
    class_counts: dict[int, int]    # last published fused cloud, after the height gate
    height_gate: HeightGateStats
    published: PublishedStats       # voxels the range gate and the sky rule removed
    last: KeyframeFusionStats       # the keyframe just fused (its update time in .seconds)
    publish_seconds: float          # vote + height gate (+ PLY write) after it; 0 when not published
    grid_bytes: int                 # memory of both sparse grids


@dataclass
class FusionResult:
    fused: SemanticCloudPoints
    naive: SemanticCloudPoints
    height_gate: HeightGateStats
    published: PublishedStats
    history: list[KeyframeFusionStats]
    publish_seconds: list[float]
    grid_bytes: int
    statuses: list[FusionStatus] = field(default_factory=list)  # filled by the parent

    @property
    def keyframes(self) -> int:
        return len(self.history)

    def keyframe_seconds(self) -> list[float]:
        """Per-keyframe fusion time: update + publication."""
        return [h.seconds + p for h, p in zip(self.history, self.publish_seconds)]

    def summary(self) -> dict:
        """What the fusion did (run.json `fusion`): timings, gates, how much eq. 5 had to vote with."""
        times_ms = 1e3 * np.array(self.keyframe_seconds())
        update_ms = 1e3 * np.array([h.seconds for h in self.history])
        # observations = keyframes that see a voxel; a voxel seen by one keyframe keeps
        # argmax_c pi_c^-beta p(c) of its single (pooled) posterior
        observations = self.fused.observations
        return {
            "keyframes_fused": self.keyframes, "voxels_fused": len(self.fused), "voxels_naive": len(self.naive),
            "fused_observations_per_voxel": {
                "mean": round(float(observations.mean()), 3) if len(observations) else None,
                "single_share": round(float((observations == 1).mean()), 4) if len(observations) else None,
            },
            "class_counts_fused": {CLASS_NAMES[k]: v for k, v in self.fused.class_counts().items()},
            "class_counts_naive": {CLASS_NAMES[k]: v for k, v in self.naive.class_counts().items()},
            "overshoot_discarded": sum(h.overshoot_discarded for h in self.history),
            "trunk_observations": sum(h.trunk_observations for h in self.history),
            "mono_fit_keyframes": sum(h.mono_fit for h in self.history),
            "height_gate": {"cells_with_ground": self.height_gate.cells_with_ground,
                            "cells_gated": self.height_gate.cells_gated,
                            "relabelled": self.height_gate.relabelled},
            "published": self.published.to_dict(),
            "fusion_ms_per_keyframe": {
                "median": round(float(np.median(times_ms)), 3) if len(times_ms) else None,
                "max": round(float(times_ms.max()), 3) if len(times_ms) else None,
                "update_median": round(float(np.median(update_ms)), 3) if len(update_ms) else None,
            },
            "grid_bytes": self.grid_bytes,
            "per_keyframe": [h.to_dict() for h in self.history],
        }


def _helper_main(in_q, out_q, cfg: FusionConfig, publish_path: str | None, threads: int) -> None:
    try:
        _fuse(in_q, out_q, cfg, publish_path, threads)
    except DatasetError as exc:          # e.g. the disk is full: a message naming the file, no traceback
        out_q.put(("error", str(exc)))
        out_q.close()
        out_q.join_thread()
        sys.exit(1)


def _fuse(in_q, out_q, cfg: FusionConfig, publish_path: str | None, threads: int) -> None:
    os.environ["TI_CPU_MAX_NUM_THREADS"] = str(threads)
    import torch

    from kernels.runtime import ensure_taichi_for

    torch.set_num_threads(threads)
    ensure_taichi_for(torch.device("cpu"))
    cloud = SemanticCloud(cfg, "cpu")
    publish_times: list[float] = []
    next_publication = 0.0              # perf_counter time [s] from which the next one is due
    while True:
        rec = in_q.get()
        if rec is _END:
            break
        stats = cloud.update(rec.validate())
        seconds = 0.0
        if time.perf_counter() >= next_publication:
            (fused, gate, published), seconds = _publish(cloud, publish_path)
            next_publication = time.perf_counter() + seconds * (1.0 - cfg.publish_share) / cfg.publish_share
        publish_times.append(seconds)
        out_q.put(("status", FusionStatus(cloud.keyframes, len(fused), cloud.naive.n, fused.class_counts(),
                                          gate, published, stats, seconds, cloud.nbytes)))
    (fused, gate, published), _ = _publish(cloud, publish_path)
    out_q.put(("result", FusionResult(fused, cloud.naive_cloud(), gate, published, cloud.history, publish_times,
                                      cloud.nbytes)))


def _publish(cloud: SemanticCloud, publish_path: str | None) -> tuple[tuple, float]:
    """The fused cloud (written to publish_path when set) with its gate stats, and the seconds taken."""
    t0 = time.perf_counter()
    out = cloud.fused_cloud()
    if publish_path is not None:
        out[0].to_ply(publish_path)
    return out, time.perf_counter() - t0


class FusionHelper:
    """Parent-side handle of the fusion helper process (see the module docstring)."""

    def __init__(self, cfg: FusionConfig | None = None, publish_path: os.PathLike | str | None = None,
                 threads: int = 1):
        self.cfg = cfg or FusionConfig()
        self.publish_path = None if publish_path is None else str(Path(publish_path))
        self._proc = WorkerProcess("arborsplat-fusion", _helper_main, (self.cfg, self.publish_path, int(threads)))
        self._sent = 0
        self._statuses: list[FusionStatus] = []
        self._new: list[FusionStatus] = []
        self._error: str | None = None
        self._result: FusionResult | None = None
        self._closing = False
        self._dead = False

    # -- state ------------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def sent(self) -> int:
        return self._sent

    @property
    def fused(self) -> int:
        """Keyframes the helper reported fused (as of the last poll)."""
        return len(self._statuses)

    @property
    def pending(self) -> int:
        """Keyframes put but not yet reported fused (as of the last poll)."""
        return self._sent - self.fused

    # -- producer side ------------------------------------------------------------------------
    def put(self, rec: FusionInput) -> None:
        """Queue one keyframe (validated here); never blocks. Raises FusionHelperError if the
        helper has died or was closed."""
        if self._dead:
            self._raise_dead()
        if self._closing:
            raise FusionHelperError("fusion helper is closed: no more keyframes can be sent")
        self._drain()
        self._check_alive()
        self._proc.send(rec.validate())
        self._sent += 1

    def poll(self) -> list[FusionStatus]:
        """Statuses received since the last poll (non-blocking); raises if the helper died."""
        self._drain()
        self._check_alive()
        new, self._new = self._new, []
        return new

    def close(self, timeout_s: float | None = None) -> FusionResult:
        """Fuse every queued keyframe, stop the helper, return the final clouds.

        Raises FusionHelperError if the helper dies, does not finish within `timeout_s`, or
        fused fewer keyframes than were put."""
        if self._result is not None:
            return self._result
        if not self._closing:
            self._drain()
            self._check_alive()
            self._proc.send(_END)
            self._closing = True
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._result is None:
            if deadline is not None and time.monotonic() > deadline:
                raise FusionHelperError(f"fusion helper did not finish within {timeout_s} s "
                                        f"({self.fused} of {self._sent} keyframes fused)")
            message = self._proc.receive(_POLL_S)
            if message is not None:
                self._handle(*message)
            elif not self._proc.alive:
                self._drain()  # anything it sent before exiting is in the pipe by now
                if self._result is None:
                    self._raise_dead()
            if self._error is not None:
                self._raise_dead()
        self._proc.join(30)
        self._proc.close()
        result = self._result
        if result.keyframes != self._sent:
            raise FusionHelperError(f"fusion helper fused {result.keyframes} of {self._sent} keyframes")
        result.statuses = list(self._statuses)
        return result

    def terminate(self) -> None:
        """Stop the helper without fusing what is queued (error paths only)."""
        self._closing = True
        self._proc.terminate()

    # -- internals --------------------------------------------------------------------------
    def _handle(self, kind: str, payload) -> None:
        if kind == "status":
            self._statuses.append(payload)
            self._new.append(payload)
        elif kind == "result":
            self._result = payload
        elif kind == "error":
            self._error = payload
        else:
            raise FusionHelperError(f"unexpected message {kind!r} from the fusion helper")

    def _drain(self) -> None:
        while (message := self._proc.receive()) is not None:
            self._handle(*message)

    def _check_alive(self) -> None:
        if self._error is not None or not self._proc.alive:
            self._raise_dead()

    def _raise_dead(self) -> None:
        self._dead = True
        self._closing = True
        self._proc.abandon_input()
        self._proc.join(5)
        code = self._proc.exitcode
        msg = (f"fusion helper (pid {self._proc.pid}) died with exit code {code} after fusing "
               f"{self.fused} of {self._sent} keyframes")
        if self._error is not None:     # a traceback on its own lines, a message on this one
            msg += f"; its error:\n{self._error}" if "\n" in self._error.strip() else f": {self._error}"
        raise FusionHelperError(msg)
