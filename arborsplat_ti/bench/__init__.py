"""Benchmarks behind ``tools/bench.py <subcommand>``.

Every public module of this package is a subcommand of the same name (``_`` written ``-``,
``cuda_check`` is ``cuda-check``): it provides
``add_arguments(parser)`` (its own options) and ``run(args) -> dict`` (the JSON-ready report).
Adding a benchmark (``map``, ``pipeline``, ``generate``, ...) is writing its module here; only the
chosen subcommand's module is imported.

Shared helpers: :func:`cpu_peak_flops` (the arithmetic peak a report's "share of peak" refers to)
and :func:`timings_ms` (median of repeated runs after warm-up).
"""
from __future__ import annotations

import os
import pkgutil
import statistics
import time
from collections.abc import Callable


def subcommands() -> list[str]:
    """Subcommand names of the benchmark modules (without importing them)."""
    return sorted(m.name.replace("_", "-") for m in pkgutil.iter_modules(__path__)
                  if not m.name.startswith("_"))


def cpu_peak_flops() -> dict:
    """Estimated float32 arithmetic peak of the CPUs this process may use.

    peak = cores x clock x SIMD lanes x FMA units per core x 2 (an FMA is two flops). Cores are the
    CPUs in this process's affinity mask, the clock is /proc/cpuinfo's "cpu MHz" (the nominal clock
    under a hypervisor; turbo is not counted), the lanes follow the widest vector ISA in its flags
    (avx512f: 16, avx2: 8, else sse: 4), and 2 FMA units per core are assumed (server Xeon/EPYC
    cores have two 256/512-bit FMA ports). Returns the numbers and the basis as text.
    """
    cores = len(os.sched_getaffinity(0))
    mhz, flags = 0.0, set()
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        for line in f:
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "cpu MHz" and mhz == 0.0:
                mhz = float(value)
            elif key == "flags" and not flags:
                flags = set(value.split())
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    fma_units = 2
    peak = cores * mhz * 1e6 * lanes * fma_units * 2
    return {
        "cores": cores,
        "clock_mhz": mhz,
        "simd_f32_lanes": lanes,
        "fma_units_per_core_assumed": fma_units,
        "peak_gflops": peak / 1e9,
        "basis": f"{cores} cores x {mhz:.0f} MHz x {lanes} f32 lanes x {fma_units} FMA units x 2",
    }


def timings_ms(fn: Callable[[], None], repeats: int, warmup: int, sync: Callable[[], None]) -> dict:
    """Run ``fn`` ``warmup`` times, then ``repeats`` timed times (``sync`` before each clock read).

    Returns wall-clock median, min and every run in milliseconds, and the median CPU time of this
    process (all threads) per run: on a machine shared with other jobs the wall clock includes the
    time the threads waited for a core, the CPU time does not.
    """
    for _ in range(warmup):
        fn()
    runs, cpu = [], []
    for _ in range(repeats):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync()
        runs.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return {"median": statistics.median(runs), "min": min(runs), "cpu_median": statistics.median(cpu),
            "runs": runs}
