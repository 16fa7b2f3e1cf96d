"""The "until next" schedule: the training keyframes replayed at `speed` x real time.

    clock = ReplayClock(speed=1.0)
    clock.posed(kf.stamp_ns)                 # each keyframe as odometry poses it, in order
    t_kf = clock.wait_for(k)                 # begin keyframe k no earlier than its release
    mapper.process_keyframe(view, clock.stopper(k))
    clock.finished()                         # keyframe k's bookkeeping is done

Keyframe k is released (its camera frame and scan have arrived) `(stamp_k - stamp_first) / speed`
seconds after the clock starts, which is when the first keyframe it replays is begun (on a resumed
run: the first one not mapped before). A keyframe is not begun before its release: a robot cannot
map a frame it has not recorded. Its steps stop when one more step would end after keyframe k+1's
release less the time the keyframe before took from its last step to its end (evaluation,
refinement, the fusion record, the journal), so that keyframe k+1 is begun when it is released;
the last keyframe known gets the median interval. At least one step is always taken (the mapper's
rule), so a machine too slow for `speed` begins keyframes late.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np


def release_times(stamps_ns: list[int], speed: float) -> np.ndarray:
    """(K,) [s] when the replay releases each keyframe after the traversal's first:
    (stamp_k - stamp_0) / speed."""
    return (np.asarray(stamps_ns, np.int64) - stamps_ns[0]) / 1e9 / speed


class ReplayClock:
    """The replay of one traversal's keyframes (see the module docstring)."""

    def __init__(self, speed: float, now: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep):
        """`now`, `sleep`: the clock's source (seconds) and how it waits (a test passes a fake)."""
        self.speed = speed
        self._now, self._sleep = now, sleep
        self.stamps_ns: list[int] = []     # keyframes posed so far, in order
        self.t_zero: float | None = None   # when stamp_0 would have been released [s on `now`]
        self.after_steps_s = 0.0           # the last keyframe's time from its last step to its end [s]
        self.step_s = 0.0                  # the last step's duration [s]
        self._t_stopped: float | None = None

    def posed(self, stamp_ns: int) -> None:
        self.stamps_ns.append(int(stamp_ns))

    def release(self, k: int) -> float:
        """When keyframe k is released [s on `now`]; the clock starts at the first call."""
        rel = release_times(self.stamps_ns[:k + 1], self.speed)
        if self.t_zero is None:
            self.t_zero = self._now() - float(rel[k])
        return self.t_zero + float(rel[k])

    def wait_for(self, k: int) -> float:
        """Wait until keyframe k is released; returns when it is begun [s on `now`] (its lateness:
        that less `release(k)`)."""
        released = self.release(k)
        t = self._now()
        if t < released:
            self._sleep(released - t)
            t = max(self._now(), released)
        return t

    def deadline(self, k: int) -> float:
        """When keyframe k's steps must have ended [s on `now`]: keyframe k+1's release (the
        median interval after k's when k+1 is not posed yet) less `after_steps_s`."""
        rel = release_times(self.stamps_ns, self.speed)
        if k + 1 < len(rel):
            nxt = float(rel[k + 1])
        else:
            nxt = float(rel[k]) + (float(np.median(np.diff(rel))) if len(rel) > 1 else 1.0 / self.speed)
        return self.release(0) + nxt - self.after_steps_s

    def stopper(self, k: int) -> Callable[[], bool]:
        """The mapper's `should_stop` for keyframe k, called after each step: True when one more
        step (as long as the last one; the first as long as the previous keyframe's last) would end
        after `deadline(k)`."""
        deadline = self.deadline(k)
        last: float | None = None        # when the previous step ended

        def should_stop() -> bool:
            nonlocal last
            t = self._now()
            if last is not None:
                self.step_s = t - last
            last = t
            if t + self.step_s > deadline:
                self._t_stopped = t
                return True
            return False
        return should_stop

    def finished(self) -> None:
        """The keyframe whose steps stopped last is done: its time after the steps is the next
        keyframe's reserve."""
        if self._t_stopped is not None:
            self.after_steps_s = self._now() - self._t_stopped
            self._t_stopped = None
