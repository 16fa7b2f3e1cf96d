"""Taichi start-up shared by every kernel module.

Taichi can be initialised once per process. `arborsplat_ti.backend` is the one place that chooses
the architecture (``--arch auto|cpu|cuda``); kernels called before it (tests, outside checks)
initialise Taichi lazily to match the device of the tensors they receive.
"""
from __future__ import annotations

import contextlib
import os

import taichi as ti

_ARCH: str | None = None


def init_taichi(arch: str, device_memory_GB: float = 1.0, debug: bool = False) -> str:
    """Initialise Taichi on ``arch`` ("cpu" or "cuda") unless it already runs; returns the arch in use.

    On CUDA the pool is kept small so that Taichi does not compete with torch's allocator: every
    large buffer is a torch tensor passed to kernels as ``ti.types.ndarray`` (zero copy).
    """
    global _ARCH
    if _ARCH is not None:
        return _ARCH
    if arch not in ("cpu", "cuda"):
        raise ValueError(f"Taichi arch must be 'cpu' or 'cuda', got {arch!r}")
    kwargs = dict(offline_cache=True, log_level=ti.WARN, debug=debug, default_fp=ti.f32)
    # ti.init prints "[Taichi] Starting on arch=..." to stdout whatever the log level: dropped, so
    # that a tool whose stdout is its result (tools/bench.py's JSON) stays parseable and a bad
    # input's error stays one line on stderr (the arch is in run.json and every benchmark's JSON)
    with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
        if arch == "cuda":
            ti.init(arch=ti.cuda, device_memory_GB=device_memory_GB, **kwargs)
        else:
            ti.init(arch=ti.cpu, **kwargs)
    _ARCH = arch
    return _ARCH


def ensure_taichi_for(device) -> str:
    """Make sure Taichi runs on the architecture matching a torch ``device``; raise if it cannot."""
    wanted = "cuda" if getattr(device, "type", str(device)).startswith("cuda") else "cpu"
    arch = init_taichi(wanted)
    if arch != wanted:
        raise RuntimeError(
            f"Taichi was initialised for {arch!r} but a kernel received tensors on {wanted!r}; "
            "choose one backend per process (arborsplat_ti.backend.select_backend)"
        )
    return arch


def current_arch() -> str | None:
    """The architecture Taichi was initialised with, or None before start-up."""
    return _ARCH
