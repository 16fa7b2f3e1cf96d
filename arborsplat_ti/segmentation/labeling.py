"""Label a traversal's keyframes offline and score them (tools/label.py).

Keyframes are chosen on the ground-truth poses with the pipeline's `KeyframeSelector`
(1.0 m / 15 deg): the semantic target of a keyframe needs no pose, only its own image, stereo
points, monocular depth and the planes of earlier keyframes, so odometry is not run here.

Output folder:
  <stamp>.png    corrected labels at the label resolution (uint8 class ids, 255 = ignore)
  labels.json    per-class IoU and mIoU of the raw and the corrected labels against ground truth
                 (one confusion matrix pooled over all keyframes, ground truth resampled to the
                 label grid by nearest sampling), plane statuses, per-keyframe diagnostics
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from ..classes import CLASS_NAMES, PROMPTS
from ..data.calibration import CameraCalibration
from ..data.formats import atomic_write_text, stamp_name, write_labels
from ..data.reader import CameraFrame, Sequence, Traversal, open_sequence
from ..evaluation.semantic import ConfusionMatrix, resize_labels
from ..types import SemanticTarget
from .ground_plane import GroundPlaneTracker, camera_up
from .height_prior import HeightPriorConfig, apply_height_prior, for_species
from .segmenter import PrecomputedSegmenter, Segmenter

PLANE_STATUSES = ("fitted", "refitted", "fallback", "none")


class SemanticLabeler:
    """Segmenter + ground-plane tracker + height prior for one camera's keyframes (Fig. 1, steps 3-4).

    Call it on each keyframe's frame in keyframe order (the tracker's running median depends on
    the order); it returns the keyframe's `SemanticTarget` at the label resolution."""

    def __init__(self, cfg: HeightPriorConfig, camera: CameraCalibration,
                 segmenter: Segmenter | None = None, prompts: Mapping[int, str] = PROMPTS):
        self.cfg = cfg
        self.segmenter = segmenter or PrecomputedSegmenter()
        self.prompts = dict(prompts)
        self.tracker = GroundPlaneTracker(cfg.plane, up_cam=camera_up(camera))

    def __call__(self, frame: CameraFrame) -> SemanticTarget:
        return apply_height_prior(self.segmenter.scores(frame, self.prompts), frame, self.tracker, self.cfg)


def select_keyframes(traversal: Traversal, translation_m: float = 1.0,
                     rotation_deg: float = 15.0) -> list[CameraFrame]:
    """Inline-camera frames chosen by the keyframe selector on ground-truth poses (frames outside
    the recorded pose span are skipped)."""
    from ..keyframes import KeyframeSelector  # the pipeline's selector; pulls in odometry deps

    selector = KeyframeSelector(translation_m, rotation_deg)
    lo, hi = traversal.pose_stamps_ns[0], traversal.pose_stamps_ns[-1]
    chosen = []
    for frame in traversal.inline_frames:
        if lo <= frame.stamp_ns <= hi and selector.offer(traversal.gt_pose_at(frame.stamp_ns)):
            chosen.append(frame)
    return chosen


def label_sequence(sequence: Sequence | os.PathLike | str, out_dir: os.PathLike | str,
                   cfg: HeightPriorConfig | None = None, segmenter: Segmenter | None = None,
                   traversal: str = "train", translation_m: float = 1.0, rotation_deg: float = 15.0,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Corrected labels of one traversal's keyframes -> out_dir; returns the labels.json report.

    cfg defaults to the sequence's species bands (sequence.yaml `species`); segmenter defaults
    to the precomputed scores. `progress(done, total)` is called after each keyframe."""
    seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
    if cfg is None:
        if seq.species is None:
            raise ValueError(f"{seq.root}/sequence.yaml names no species: pass a HeightPriorConfig "
                             "(tools/label.py: --species pear|apple)")
        cfg = for_species(seq.species)
    if traversal not in seq.traversals:
        raise ValueError(f"{seq.root} has no traversal {traversal!r}; it has {sorted(seq.traversals)}")
    trav = seq.traversals[traversal]
    labeler = SemanticLabeler(cfg, trav.calibration.inline_camera, segmenter)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    keyframes = select_keyframes(trav, translation_m, rotation_deg)
    if not keyframes:
        raise ValueError(f"{trav.root}: no keyframe could be selected (no inline frame within the poses)")
    cm_raw, cm_corrected = ConfusionMatrix(), ConfusionMatrix()
    statuses = {s: 0 for s in PLANE_STATUSES}
    frames, without_gt = [], 0
    for k, frame in enumerate(keyframes):
        target = labeler(frame)
        name = stamp_name(frame.stamp_ns)
        write_labels(out / f"{name}.png", target.labels)
        statuses[target.plane.status] += 1
        gt = frame.labels_gt
        if gt is not None:
            gt = resize_labels(gt, cfg.label_width, cfg.label_height)
            cm_raw.update(gt, target.raw_labels)
            cm_corrected.update(gt, target.labels)
        else:
            without_gt += 1
        frames.append({
            "stamp": name,
            "plane_status": target.plane.status,
            "camera_height_m": _num(target.plane.camera_height_m),
            "tilt_deg": _num(target.plane.tilt_deg),
            **target.extras,
        })
        if progress is not None:
            progress(k + 1, len(keyframes))

    raw, corrected = cm_raw.summary(), cm_corrected.summary()
    report = {
        "sequence": str(seq.root),
        "traversal": traversal,
        "species": cfg.species,
        "label_size": [cfg.label_width, cfg.label_height],
        "height_prior": cfg.enabled,
        "bands": {"canopy_min_m": cfg.canopy_min_m, "trunk_max_m": cfg.trunk_max_m,
                  "trellis_min_height_m": cfg.trellis_min_height_m},
        "keyframes": len(keyframes),
        "keyframes_without_gt": without_gt,
        "protocol": "one confusion matrix pooled over all keyframes at the label resolution; "
                    "ground-truth ignore excluded; predicted ignore counts as wrong; mIoU over "
                    "classes present in ground truth or prediction",
        "miou_raw": raw["miou"],
        "miou_corrected": corrected["miou"],
        "iou_raw": raw["iou"],
        "iou_corrected": corrected["iou"],
        "miou_structural_raw": raw["miou_structural"],
        "miou_structural_corrected": corrected["miou_structural"],
        "miou_tree_raw": raw["miou_tree"],
        "miou_tree_corrected": corrected["miou_tree"],
        "accuracy_raw": raw["accuracy"],
        "accuracy_corrected": corrected["accuracy"],
        "evaluated_pixels": raw["pixels"],
        "confusion_raw": cm_raw.counts.tolist(),
        "confusion_corrected": cm_corrected.counts.tolist(),
        "confusion_axes": {"rows": list(CLASS_NAMES), "cols": list(CLASS_NAMES) + ["ignore"]},
        "plane_status": statuses,
        "frames": frames,
    }
    atomic_write_text(out / "labels.json", json.dumps(report, indent=1) + "\n")
    return report


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 4)
