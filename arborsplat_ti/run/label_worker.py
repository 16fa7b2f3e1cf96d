"""The segmentation process of a run (paper Fig. 1, steps 3-4): keyframes in, semantic targets out.

The child opens the sequence itself and receives (traversal, index, stamp) only, never images;
it keeps one `SemanticLabeler` (segmenter + ground-plane tracker + height prior) per traversal
and labels keyframes in the order they are submitted, so odometry can release keyframe k+1
while keyframe k is being labelled.

Monocular depth: a keyframe without a depth_anything/ file gets it from Depth Anything, run live
here when the run has its weights (`RunConfig.mono_depth`); the map (sky) and the fusion
(overshoot gate) need it too, so it comes back with the target and the parent puts it into the
keyframe's frame, as if it had been read from its file.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from ..process import WorkerProcess
from ..segmentation.height_prior import HeightPriorConfig
from ..types import Keyframe, SemanticTarget

_POLL_S = 0.2


class LabelWorkerError(RuntimeError):
    """Labelling failed or its process was lost; the message names the keyframe's image."""


def _label_main(in_q, out_q, root: str, prior: HeightPriorConfig, segmenter_kind: str,
                prompts: dict[int, str], mono_depth: str | None) -> None:
    import torch

    from ..data.formats import DatasetError
    from ..data.reader import open_sequence
    from ..segmentation import ModelUnavailable, SemanticLabeler, load_mono_depth, make_segmenter

    torch.set_num_threads(1)
    logging.getLogger("arborsplat_ti.data.reader").setLevel(logging.ERROR)   # the parent said them once
    try:
        seq = open_sequence(root)
        segmenter = make_segmenter(segmenter_kind)
        live_depth = load_mono_depth(mono_depth) if mono_depth else None
    except (DatasetError, ModelUnavailable) as exc:   # bad input: a message, not a traceback
        out_q.put(("unavailable", str(exc)))
        return
    frames = {name: {f.stamp_ns: f for f in trav.inline_frames} for name, trav in seq.traversals.items()}
    labelers: dict[str, SemanticLabeler] = {}
    out_q.put(("ready", None))
    while (msg := in_q.get()) is not None:
        name, index, stamp_ns = msg
        frame = frames[name][stamp_ns]
        if name not in labelers:
            labelers[name] = SemanticLabeler(prior, seq.traversals[name].calibration.inline_camera, segmenter,
                                             prompts)
        t0 = time.perf_counter()
        try:
            depth = None
            if live_depth is not None and not frame.has("depth_anything"):
                depth = live_depth(frame)      # (H, W) uint16, as depth_anything/<stamp>.png holds it
                frame.supply_mono_inv_depth(depth)
            target = labelers[name](frame)
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which stops the run
            out_q.put(("failed", (name, index, f"{type(exc).__name__}: {exc}")))
            continue
        finally:
            frame.release()
        out_q.put(("target", (name, index, target, depth, time.perf_counter() - t0)))


class LabelWorker:
    """Parent side: `submit(keyframe)` never blocks, `get(keyframe)` waits for that keyframe's
    `SemanticTarget`; `seconds[traversal]` holds segmentation + prior time per keyframe."""

    def __init__(self, root: Path, prior: HeightPriorConfig, segmenter_kind: str, prompts: dict[int, str],
                 mono_depth: str | None = None):
        """mono_depth: the live monocular depth model for frames without depth_anything/ (a
        `load_mono_depth` kind), or None."""
        self._proc = WorkerProcess("arborsplat-segmentation", _label_main,
                                   (str(root), prior, segmenter_kind, prompts, mono_depth))
        self._done: dict[tuple[str, int], tuple] = {}
        self._images: dict[tuple[str, int], Path | None] = {}   # submitted, not yet taken: their images
        self._ready = False
        self.seconds: dict[str, list[float]] = {}

    def submit(self, kf: Keyframe) -> None:
        self._images[(kf.traversal, int(kf.index))] = kf.frame.paths.get("rgb")
        self._proc.send((kf.traversal, int(kf.index), int(kf.stamp_ns)))

    def wait_ready(self) -> None:
        """Wait until the segmenter (and the live depth model) is loaded in the child."""
        while not self._ready:
            self._receive()

    def get(self, kf: Keyframe) -> SemanticTarget:
        """The keyframe's target; a live monocular depth goes into `kf.frame` (mono_inv_depth)."""
        key = (kf.traversal, int(kf.index))
        while key not in self._done:
            self._receive()
        target, depth = self._done.pop(key)
        self._images.pop(key)
        if depth is not None:
            kf.frame.supply_mono_inv_depth(depth)
        return target

    def _receive(self) -> None:
        """One message from the child, if one comes within _POLL_S."""
        message = self._proc.expect(_POLL_S, LabelWorkerError, "segmentation process")
        if message is None:
            return
        kind, payload = message
        if kind == "ready":
            self._ready = True
        elif kind == "unavailable":
            raise LabelWorkerError(payload)
        elif kind == "error":
            raise LabelWorkerError(f"segmentation failed at start-up: {payload}")
        elif kind == "failed":
            name, index, why = payload
            raise LabelWorkerError(f"segmentation failed at {name} keyframe {index} "
                                   f"({self._images.get((name, index))}): {why}")
        else:
            name, index, target, depth, seconds = payload
            self._done[(name, index)] = (target, depth)
            self.seconds.setdefault(name, []).append(seconds)

    def close(self) -> None:
        self._proc.stop()
