"""The long-route benchmark's measurements: process-tree memory from /proc and time per tenth."""
import os
import signal
import subprocess
import sys
import time

import pytest

from arborsplat_ti.bench.route import _keyframe_times, _tenths, _tree_rss_kb


def test_tree_memory_counts_the_children():
    # a small parent whose child holds 200 MB: the tree's summed RSS includes the child, the
    # parent's own peak (VmHWM) does not
    hold = "import time; b = bytearray(200 * 2**20); b[::4096] = b'x' * len(b[::4096]); time.sleep(60)"
    parent = subprocess.Popen([sys.executable, "-c", f"import subprocess, sys; subprocess.run([sys.executable, '-c', {hold!r}])"],
                              start_new_session=True)
    try:
        for _ in range(300):
            hwm, tree = _tree_rss_kb(parent.pid)
            if tree > 200 * 1024:
                break
            time.sleep(0.2)
        assert 0 < hwm < 100 * 1024 and tree > 200 * 1024
    finally:
        os.killpg(parent.pid, signal.SIGKILL)         # the parent and the child
        parent.wait()


def test_tenths_of_a_route():
    # 100 keyframes (after the first, which compiles): 1 s, then 2 s, the last tenth 3 s, while the
    # pairs grow with the time, so the time per pair stays 100 ns
    seconds = [1.0] * 10 + [2.0] * 80 + [3.0] * 10
    records = [{"seconds": {"activate": 0.1 * s, "optimize": 0.8 * s}, "n_active_peak": int(1e4 * s),
                "pairs": int(8e6 * s)} for s in [9.0] + seconds]
    t = _keyframe_times({"records": records, "extra": [{"main_s": s} for s in [9.0] + seconds]})
    assert t["keyframe_s_median"] == {"first_tenth": 1.0, "middle_tenth": 2.0, "last_tenth": 3.0}
    assert t["last_over_first"] == pytest.approx(3.0)
    assert t["activate_s_median"] == pytest.approx({"first_tenth": 0.1, "middle_tenth": 0.2, "last_tenth": 0.3})
    assert t["n_active_median"] == {"first_tenth": 1e4, "middle_tenth": 2e4, "last_tenth": 3e4}
    assert t["mpairs_median"] == {"first_tenth": 8.0, "middle_tenth": 16.0, "last_tenth": 24.0}
    assert t["optimize_ns_per_pair_median"] == pytest.approx({"first_tenth": 100.0, "middle_tenth": 100.0,
                                                             "last_tenth": 100.0})
    assert _tenths([5.0, 7.0]) == {"first_tenth": 5.0, "middle_tenth": 7.0, "last_tenth": 7.0}


def test_a_benchmark_prints_only_its_json():
    # the Taichi banner would go to stdout on import; a benchmark's stdout is its JSON
    res = subprocess.run([sys.executable, "-m", "arborsplat_ti.cli", "bench", "raster", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "[Taichi]" not in res.stdout + res.stderr
    # ... nor does Taichi's start-up line ("Starting on arch=x64")
    start = "import arborsplat_ti.cli; from kernels.runtime import init_taichi; init_taichi('cpu'); print('{}')"
    res = subprocess.run([sys.executable, "-c", start], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout == "{}\n" and "[Taichi]" not in res.stderr
