"""The run's checkpoint: RUN_DIR/checkpoint.pt, written atomically after training keyframes.

It holds what cannot be recomputed cheaply (the mapper with its Adam moments, the training-view
scores, torch's RNG) and the run's identity (the sequence's path and fingerprint, the code
version, the configuration and options); odometry, segmentation and fusion are deterministic
and are replayed over the keyframes already mapped on resume. A checkpoint written with another
identity is refused, naming what differs.

Online, a checkpoint (256-340 B per Gaussian: 68 MB and 0.3 s for the demo's 263k Gaussians,
tens of GB at the paper's tens of millions) would take the time it costs from the next
keyframe's optimisation, so it is written at most every `interval_s`; the deterministic mode
writes one after every keyframe (its resume is exact at any keyframe).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable

from ..mapping.map_io import load_checkpoint, save_checkpoint


class CheckpointMismatch(RuntimeError):
    """The checkpoint was written by a run with another configuration or options."""


class Checkpointer:
    def __init__(self, path: Path, identity: dict, interval_s: float):
        self.path = Path(path)
        self.identity = json.dumps(identity, sort_keys=True)
        self.interval_s = float(interval_s)
        self._written_at = -math.inf
        self._written_done = 0               # training keyframes the last checkpoint holds

    def load(self) -> dict | None:
        """The state to resume from, or None when there is no checkpoint."""
        if not self.path.is_file():
            return None
        state = load_checkpoint(self.path)
        if state.get("run") != self.identity:
            raise CheckpointMismatch(f"{self.path}: written by another run ({self._differences(state.get('run'))}); "
                                     "remove it or run with the same sequence, code and options")
        self._written_done = int(state["keyframes_done"])
        return state

    def _differences(self, other: str | None) -> str:
        try:
            theirs = json.loads(other) if other else {}
        except json.JSONDecodeError:
            theirs = {}
        ours = json.loads(self.identity)
        differ = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
        return "its " + ", ".join(differ) + " differ" if differ else "unreadable identity"

    def after_keyframe(self, done: int, state: Callable[[], dict], final: bool = False) -> bool:
        """After `done` training keyframes: write `state()` once the interval has passed; `final`:
        unless the last checkpoint already holds every keyframe done. True when one was written."""
        due = (self._written_done != done) if final else (time.perf_counter() - self._written_at >= self.interval_s)
        if not due:
            return False
        self._written_at, self._written_done = time.perf_counter(), done
        save_checkpoint(self.path, {"run": self.identity, "keyframes_done": done, **state()})
        return True
