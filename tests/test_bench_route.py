"""The long-route benchmark's measurements: process-tree memory from /proc and time per tenth."""
import os
import subprocess
import sys
import time

import pytest

from arborsplat_ti.bench.route import _tenths, _tree_rss_kb


def test_tree_memory_counts_the_children():
    # a child holding 200 MB: the tree's summed RSS includes it, the parent's own peak does not
    child = subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(200 * 2**20); "
                              "b[::4096] = b'x' * len(b[::4096]); time.sleep(30)"])
    try:
        for _ in range(100):
            hwm, tree = _tree_rss_kb(os.getpid())
            if tree - hwm > 190 * 1024:
                break
            time.sleep(0.1)
        assert 0 < hwm and tree - hwm > 190 * 1024
    finally:
        child.kill()
        child.wait()


def test_tenths_of_a_route():
    seconds = [1.0] * 10 + [2.0] * 80 + [3.0] * 10     # 100 keyframes: 1 s, then 2 s, last tenth 3 s
    t = _tenths(seconds)
    assert t["keyframe_s_median"] == {"first_tenth": 1.0, "middle_tenth": 2.0, "last_tenth": 3.0}
    assert t["last_over_first"] == pytest.approx(3.0)
    assert _tenths([5.0, 7.0])["keyframe_s_median"] == {"first_tenth": 5.0, "middle_tenth": 7.0, "last_tenth": 7.0}
