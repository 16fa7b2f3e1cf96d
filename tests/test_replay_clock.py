"""The "until next" replay (run/replay_clock.py) on a simulated clock: when keyframes are begun and
when their steps stop."""
import pytest

from arborsplat_ti.run.replay_clock import ReplayClock, release_times


class FakeTime:
    """A clock that moves only when the code under test sleeps or a test spends time."""

    def __init__(self):
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.t += s


def _clock(speed=1.0, stamps_s=(0.0, 1.0, 2.0, 3.0)):
    ft = FakeTime()
    clock = ReplayClock(speed, now=ft.now, sleep=ft.sleep)
    for s in stamps_s:
        clock.posed(int(s * 1e9))
    return clock, ft


def _map(clock, ft, k, step_s, after_s):
    """Keyframe k as the mapper runs it: steps of step_s until the stopper says stop (at least
    one), then after_s of bookkeeping. Returns the steps taken."""
    stop, steps = clock.stopper(k), 0
    while True:
        ft.t += step_s
        steps += 1
        if stop():
            break
    ft.t += after_s
    clock.finished()
    return steps


def test_release_times_scale_with_speed():
    assert release_times([5_000_000_000, 6_000_000_000, 7_500_000_000], 0.5).tolist() == [0.0, 2.0, 5.0]


def test_a_keyframe_is_begun_at_its_release_not_before():
    clock, ft = _clock()
    assert clock.wait_for(0) == 100.0                   # the clock starts with the first keyframe
    ft.t += 0.3                                         # done early
    assert clock.wait_for(1) == pytest.approx(101.0)    # waits for its release
    assert ft.t == pytest.approx(101.0)
    ft.t += 1.7                                         # too slow: begun late, no wait
    assert clock.wait_for(2) == pytest.approx(102.7) and clock.release(2) == pytest.approx(102.0)


def test_steps_leave_the_previous_keyframes_bookkeeping_time_before_the_next_release():
    clock, ft = _clock()
    clock.wait_for(0)
    # no reserve known yet: 0.1 s steps fill the second, the last one predicted to end by 101.0
    assert _map(clock, ft, 0, 0.1, 0.25) == 10
    assert clock.after_steps_s == pytest.approx(0.25) and ft.t == pytest.approx(101.25)
    assert clock.wait_for(1) == pytest.approx(101.25)   # late by the bookkeeping
    # now 0.25 s are kept back: steps end by 101.75, bookkeeping to 102.0, keyframe 2 on time
    assert _map(clock, ft, 1, 0.1, 0.25) == 5
    assert ft.t == pytest.approx(102.0)
    assert clock.wait_for(2) - clock.release(2) == pytest.approx(0.0)


def test_at_least_one_step_however_late():
    clock, ft = _clock()
    clock.wait_for(0)
    ft.t += 5.0                                         # keyframe 0's deadline long gone
    assert _map(clock, ft, 0, 0.1, 0.0) == 1


def test_the_last_keyframe_known_gets_the_median_interval():
    clock, ft = _clock(speed=2.0, stamps_s=(0.0, 1.0, 3.0, 4.0))   # released at 0, 0.5, 1.5, 2.0 s
    clock.wait_for(0)
    assert clock.deadline(2) == pytest.approx(102.0)
    assert clock.deadline(3) == pytest.approx(102.5)    # 2.0 + median(0.5, 1.0, 0.5)


def test_a_resumed_replay_starts_at_the_first_keyframe_it_maps():
    clock, ft = _clock()                                # keyframes 0-1 mapped before the resume
    assert clock.wait_for(2) == 100.0 and clock.release(3) == pytest.approx(101.0)
