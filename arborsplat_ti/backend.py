"""The one place that chooses where kernels and tensors run: ``--arch auto|cpu|cuda``.

`auto` picks CUDA when torch sees a GPU, else the CPU. Taichi and torch always use the same
device, because kernels take torch tensors as zero-copy `ti.types.ndarray` arguments.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from kernels.runtime import init_taichi

ARCHES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class Backend:
    arch: str              # "cpu" or "cuda"
    device: torch.device   # torch device of every tensor the kernels see

    def __str__(self) -> str:
        return f"{self.arch} ({self.device})"


def select_backend(arch: str = "auto", device_memory_GB: float = 1.0) -> Backend:
    """Initialise Taichi and return the matching torch device; raises if CUDA is asked for but absent."""
    if arch not in ARCHES:
        raise ValueError(f"--arch must be one of {ARCHES}, got {arch!r}")
    if arch == "auto":
        arch = "cuda" if torch.cuda.is_available() else "cpu"
    if arch == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--arch cuda was asked for, but torch sees no CUDA device")
    used = init_taichi(arch, device_memory_GB=device_memory_GB)
    if used != arch:
        raise RuntimeError(f"Taichi already runs on {used!r}; one backend per process")
    return Backend(arch, torch.device("cuda" if arch == "cuda" else "cpu"))
