"""Shared pytest setup."""
import os
import socket
from pathlib import Path

import pytest

# torch's OpenMP workers spin after each parallel op by default, stealing the CPU from Taichi's
# threads on small machines (tests ran 2.5x slower on 2 busy cores); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture()
def no_network(monkeypatch):
    """Any attempt to open a connection (a download) fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


TINY = {"preset": "apple_dormancy", "frames": 40, "val_frames": 12, "width": 64, "height": 40}


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    """A short sequence at 64x40 (TINY) for the tests that need a whole run but not its figures
    (tests/test_pipeline.py, the study runs of tests/test_experiments.py)."""
    from arborsplat_ti.sim.generate import generate

    out = tmp_path_factory.mktemp("tiny") / "apple"
    generate(TINY["preset"], out, frames=TINY["frames"], val_frames=TINY["val_frames"], width=TINY["width"],
             height=TINY["height"], progress=False, jobs=1)
    return out
