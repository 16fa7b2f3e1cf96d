"""Label transfer over a whole sequence with ground-truth poses (tools/fuse.py).

Until the full pipeline runs, this drives the helper process as the pipeline will: both
traversals' keyframes (the pipeline's `KeyframeSelector`, 1.0 m / 15°, on ground-truth poses),
each with its corrected labels (precomputed segmenter scores + the height prior, one ground-plane
tracker per traversal), every keyframe fused, validation keyframes included.

Scoring (paper Sec. IV-B): both clouds are projected at reference frames with ground-truth
labels and scored on the covered pixels (`scoring`):
- `keyframes`: the keyframes of both traversals (the headline numbers), also per traversal;
- `val_heldout`: validation frames that are not keyframes, at least 1 s and 0.5 m apart (the
  paper's protocol for held-out reference frames).

Outputs in out_dir: semantic_cloud.ply (fused; also published after every keyframe),
semantic_cloud_naive.ply, cloud_metrics.json.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..classes import CLASS_NAMES, PROMPTS
from ..data.formats import atomic_write_text
from ..data.reader import CameraFrame, Sequence, Traversal, open_sequence
from ..segmentation import (
    GroundPlaneTracker, HeightPriorConfig, PrecomputedSegmenter, Segmenter, apply_height_prior, camera_up,
    for_species, select_keyframes,
)
from ..types import Keyframe
from .config import FusionConfig
from .helper import FusionHelper, FusionResult
from .records import FusionInput
from .scoring import CloudScore, ReferenceView, score_clouds


def heldout_frames(traversal: Traversal, exclude_ns: set[int], min_dt_s: float = 1.0,
                   min_dist_m: float = 0.5) -> list[CameraFrame]:
    """Labelled inline frames not in `exclude_ns`, each >= min_dt_s and >= min_dist_m from the previous pick."""
    lo, hi = traversal.pose_stamps_ns[0], traversal.pose_stamps_ns[-1]
    out, last_t, last_p = [], None, None
    for frame in traversal.inline_frames:
        if frame.stamp_ns in exclude_ns or not frame.has("labels") or not lo <= frame.stamp_ns <= hi:
            continue
        p = traversal.gt_pose_at(frame.stamp_ns)[:3, 3]
        if last_t is not None and ((frame.stamp_ns - last_t) * 1e-9 < min_dt_s or np.linalg.norm(p - last_p) < min_dist_m):
            continue
        out.append(frame)
        last_t, last_p = frame.stamp_ns, p
    return out


def _views(traversal: Traversal, frames: list[CameraFrame]) -> Iterator[ReferenceView]:
    """Reference views of `frames` at ground-truth camera poses, loading each label image on demand."""
    for frame in frames:
        cam = frame.camera
        labels = frame.labels_gt
        frame.release()
        if labels is None:
            continue
        T = traversal.gt_pose_at(frame.stamp_ns) @ cam.T_robot_cam
        yield ReferenceView(f"{traversal.name}/{frame.stamp_ns}", cam.K, cam.width, cam.height, T, labels)


def _score_block(scores: dict[str, CloudScore]) -> dict:
    return {name: s.summary() for name, s in scores.items()}


def fuse_sequence(sequence: Sequence | os.PathLike | str, out_dir: os.PathLike | str,
                  cfg: FusionConfig | None = None, prior: HeightPriorConfig | None = None,
                  segmenter: Segmenter | None = None, threads: int = 1, score_radius_m: float = 0.05,
                  translation_m: float = 1.0, rotation_deg: float = 15.0,
                  progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Fuse both traversals' keyframes through the helper process, write the clouds, score them.

    Returns the cloud_metrics.json dict. `progress(traversal, done, total)` after each keyframe."""
    seq = sequence if isinstance(sequence, Sequence) else open_sequence(sequence)
    cfg = cfg or FusionConfig()
    if prior is None:
        if seq.species is None:
            raise ValueError(f"{seq.root}/sequence.yaml names no species: pass a HeightPriorConfig")
        prior = for_species(seq.species)
    segmenter = segmenter or PrecomputedSegmenter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    keyframes: dict[str, list[CameraFrame]] = {}
    helper = FusionHelper(cfg, publish_path=out / "semantic_cloud.ply", threads=threads)
    try:
        for name, trav in seq.traversals.items():
            frames = select_keyframes(trav, translation_m, rotation_deg)
            keyframes[name] = frames
            tracker = GroundPlaneTracker(prior.plane, up_cam=camera_up(trav.calibration.inline_camera))
            for k, frame in enumerate(frames):
                T_wr = trav.gt_pose_at(frame.stamp_ns)
                kf = Keyframe(k, name, frame, T_wr, T_wr)
                target = apply_height_prior(segmenter.scores(frame, PROMPTS), frame, tracker, prior)
                helper.put(FusionInput.from_keyframe(kf, target))
                frame.release()
                helper.poll()
                if progress is not None:
                    progress(name, k + 1, len(frames))
        if helper.sent == 0:
            raise ValueError(f"{seq.root}: no keyframe could be selected in any traversal")
        result = helper.close()
    except BaseException:
        helper.terminate()
        raise
    result.naive.to_ply(out / "semantic_cloud_naive.ply")
    # close() has published the final fused cloud to semantic_cloud.ply.

    # Each cloud twice: with the footprint of `score_radius_m` (the headline numbers) and with one
    # pixel per voxel centre ("_point": the sparse coverage the paper reports, 4.5-5.8 %).
    clouds, radii = {}, {}
    for name, cloud in (("naive", result.naive), ("fused", result.fused)):
        for suffix, r in (("", score_radius_m), ("_point", 0.0)):
            clouds[name + suffix] = (cloud.xyz, cloud.labels)
            radii[name + suffix] = r
    per_trav: dict[str, dict[str, CloudScore]] = {}
    for name, trav in seq.traversals.items():
        per_trav[name] = score_clouds(clouds, _views(trav, keyframes[name]), radii)
    total = {c: None for c in clouds}
    for scores in per_trav.values():
        for c, s in scores.items():
            total[c] = s if total[c] is None else total[c].merged(s)
    heldout = None
    if seq.val is not None:
        frames = heldout_frames(seq.val, {f.stamp_ns for f in keyframes["val"]})
        if frames:
            heldout = score_clouds(clouds, _views(seq.val, frames), radii)

    metrics = _metrics(seq, cfg, result, total, per_trav, heldout, score_radius_m)
    atomic_write_text(out / "cloud_metrics.json", json.dumps(metrics, indent=1) + "\n")
    return metrics


def _metrics(seq: Sequence, cfg: FusionConfig, result: FusionResult, total: dict[str, CloudScore],
             per_trav: dict[str, dict[str, CloudScore]], heldout: dict[str, CloudScore] | None,
             score_radius_m: float) -> dict:
    times_ms = 1e3 * np.array(result.keyframe_seconds())
    update_ms = 1e3 * np.array([h.seconds for h in result.history])
    gated = sum(h.overshoot_discarded for h in result.history)
    trunk = sum(h.trunk_observations for h in result.history)
    # How much eq. 5 has to vote with: observations = keyframes that see a voxel; a voxel seen by
    # one keyframe keeps argmax_c pi_c^-beta p(c) of its single (pooled) posterior.
    observations = result.fused.observations
    return {
        "sequence": str(seq.root),
        "cloud_struct_miou_naive": total["naive"].summary()["miou_structural"],
        "cloud_struct_miou_fused": total["fused"].summary()["miou_structural"],
        "cloud_iou_naive": total["naive"].summary()["iou"],
        "cloud_iou_fused": total["fused"].summary()["iou"],
        "coverage_naive": round(total["naive"].coverage, 6),
        "coverage_fused": round(total["fused"].coverage, 6),
        "cloud_struct_miou_naive_point": total["naive_point"].summary()["miou_structural"],
        "cloud_struct_miou_fused_point": total["fused_point"].summary()["miou_structural"],
        "coverage_naive_point": round(total["naive_point"].coverage, 6),
        "coverage_fused_point": round(total["fused_point"].coverage, 6),
        "reference": "keyframes of both traversals with ground-truth labels, at ground-truth poses",
        "protocol": "voxel centres projected with a z-buffer (footprint radius f*r/z, r = "
                    f"{score_radius_m} m; '_point': one pixel per centre); covered pixels scored, one "
                    "confusion matrix pooled over all reference frames; structural mIoU over ground, "
                    "canopy, trunk, trellis present in reference or prediction",
        "reference_keyframes": {name: s["naive"].views for name, s in per_trav.items()},
        "keyframes_fused": result.keyframes,
        "per_traversal": {name: _score_block(s) for name, s in per_trav.items()},
        "val_heldout": None if heldout is None else _score_block(heldout),
        "all_keyframes": _score_block(total),
        "voxels_fused": len(result.fused),
        "voxels_naive": len(result.naive),
        "fused_observations_per_voxel": {
            "mean": round(float(observations.mean()), 3) if len(observations) else None,
            "single_share": round(float((observations == 1).mean()), 4) if len(observations) else None,
        },
        "class_counts_fused": {CLASS_NAMES[k]: v for k, v in result.fused.class_counts().items()},
        "class_counts_naive": {CLASS_NAMES[k]: v for k, v in result.naive.class_counts().items()},
        "overshoot_discarded": gated,
        "trunk_observations": trunk,
        "mono_fit_keyframes": sum(h.mono_fit for h in result.history),
        "height_gate": {"cells_with_ground": result.height_gate.cells_with_ground,
                        "cells_gated": result.height_gate.cells_gated,
                        "relabelled": result.height_gate.relabelled},
        "fusion_ms_per_keyframe": {
            "median": round(float(np.median(times_ms)), 3), "max": round(float(times_ms.max()), 3),
            "update_median": round(float(np.median(update_ms)), 3),
        },
        "grid_bytes": result.grid_bytes,
        "config": cfg.to_dict(),
        "per_keyframe": [h.to_dict() for h in result.history],
    }
