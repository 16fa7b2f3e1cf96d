"""Metrics of a finished run folder (paper Sec. IV-B): metrics.json and report.md (tools/evaluate.py).

Everything is computed from the run folder's files (and the sequence it names), so a run can be
re-scored without mapping again:
- ATE train/val: trajectory_NAME.tum against gt_NAME.tum at the same stamps (SE(3) Umeyama, per
  traversal);
- training views (TV), taken right after each keyframe's last step while mapping (run.json
  `train_views`): PSNR and SSIM against the photometric target (sky black) at the render size,
  mean over keyframes; IoU from the confusion matrix pooled over keyframes at the label size;
- held-out frames (HO): the validation keyframes rendered from map.ply at their estimated poses
  (never optimised): PSNR/SSIM at the render size, labels = argmax of the rendered semantic
  channels with accumulated opacity < sky_alpha -> sky, one confusion matrix pooled over the
  traversal against the ground-truth labels (nearest-resampled to the label size), ignore excluded;
- the training keyframes rendered from map.ply the same way (`miou_tv_final`): what the final map
  kept of what each keyframe taught it (TV is taken right after the keyframe's own steps);
- the semantic cloud, naive and fused: voxel centres projected into the keyframes of both
  traversals at their estimated camera poses (the map's frame), covered pixels scored against the
  ground-truth labels (`evaluation.cloud_scoring`), structural mIoU.
- the multi-view vote ceiling of the training views (`evaluation.multiview`, runs with ground
  truth): the keyframes' supervision labels and their majority vote over the keyframes that see
  each pixel (ground-truth depth and poses) against the ground-truth labels, pooled; and the
  held-out ceiling: the training keyframes' vote on the held-out keyframes' pixels (no label
  where no training keyframe sees the surface), with the share they see;
- LPIPS (AlexNet, `evaluation.perceptual`) beside PSNR/SSIM when its weights are on this machine;
  `lpips_status` says why it is missing otherwise.
- the inventory (RUN/inventory/*.csv) against the sequence's ground_truth/*.csv over the trees,
  posts and fruit the keyframes saw (`evaluation.inventory`); null without either.

Also written: frames.npz, what every evaluated frame contributed to the pooled figures above
(`evaluation.frames`: per training view, held-out view and cloud reference frame its confusion
matrix, PSNR and SSIM or covered pixels), labels.json (the keyframes' labels, segmenter raw and after the height prior,
against ground truth per traversal, `evaluation.labels`) when the run labelled, and
cloud_metrics.json (the cloud scores per traversal, with one pixel per voxel centre, "_point",
and the fusion's own figures) when it fused. A run folder holds only what its stages made
(run.json `stages`); metrics of a stage that did not run are null.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..classes import CLASS_NAMES
from ..data.formats import atomic_write_text
from ..data.inventory_files import GROUND_TRUTH_DIR, Table, read_inventory
from ..data.reader import Sequence, open_sequence
from ..configtree import update
from ..fusion.records import SemanticCloudPoints
from ..mapping.config import MapperConfig
from ..mapping.losses import gaussian_window, ssim
from ..mapping.map_io import load_map
from ..mapping.mapper import psnr_db
from ..mapping.render import render_pose
from ..imaging import photometric_target, resize_labels
from ..inventory import read_run_inventory
from .cloud_scoring import CloudScore, ReferenceView, score_clouds
from .frames import FrameGroup, FrameRecords, frame_group
from .inventory import METRIC_KEYS as INVENTORY_KEYS
from .inventory import score_inventory, seen_objects
from .labels import PROTOCOL as LABEL_PROTOCOL
from .multiview import held_out_vote_views, score_held_out_vote, score_vote, training_vote_views
from .perceptual import load_lpips
from .report import SampleView, write_report
from .semantic import ConfusionMatrix
from .trajectory import absolute_trajectory_error, read_tum

RUN_KEYS = ("sequence", "species", "variant", "poses", "schedule", "speed", "n_keyframes_train", "n_keyframes_val",
            "n_gaussians", "max_active_gaussians", "steps_per_keyframe_median", "wall_s",
            "fusion_ms_per_keyframe_median", "timings")

# The keys every metrics.json holds (issue 7, item 4); more follow them.
HEADLINE = ("ate_train_m", "ate_val_m", "psnr_train_db", "psnr_val_db", "ssim_train", "ssim_val", "miou_tv",
            "miou_ho", "struct_miou_tv", "struct_miou_ho", "tree_miou_tv", "tree_miou_ho", "iou_tv", "iou_ho",
            "cloud_struct_miou_naive", "cloud_struct_miou_fused", *INVENTORY_KEYS, "n_keyframes_train", "n_keyframes_val",
            "n_gaussians", "max_active_gaussians", "steps_per_keyframe_median", "wall_s")


def _render(store, frame, T_world_cam, mcfg: MapperConfig, width: int, height: int):
    cam = frame.camera.scaled(width, height)
    return render_pose(store, T_world_cam, cam.K, width, height, near=mcfg.near_m, far=mcfg.far_m,
                       alpha_max=mcfg.alpha_max, eps2d=mcfg.eps2d, semantics=mcfg.learns_semantics,
                       opacity_eps=mcfg.opacity_eps, sky_alpha=mcfg.sky_alpha)


def _mean(values: list[float | None]) -> float | None:
    """Mean of the values, None if any is missing (a metric not computed for every frame)."""
    return round(float(np.mean(values)), 5) if values and None not in values else None


def _pick(n: int, k: int) -> set[int]:
    return set(np.linspace(0, n - 1, k).round().astype(int).tolist()) if n and k else set()


def _poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(K,) stamps and (K, 4, 4) poses of a TUM file; empty when the run wrote none."""
    return read_tum(path) if path.is_file() else (np.zeros(0, np.int64), np.zeros((0, 4, 4)))


def _keyframe_poses(run: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(K,) stamps and (K, 4, 4) estimated robot poses of a traversal's keyframes (empty if none)."""
    return _poses(run / f"trajectory_{name}.tum")


def evaluate_run(run_dir, device: str = "cpu", sequence: Sequence | None = None) -> dict:
    """Score the run folder, write metrics.json and report.md (and labels.json, cloud_metrics.json
    when the run labelled and fused); returns the metrics."""
    run = Path(run_dir)
    info_path = run / "run.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not a finished run folder (run.json is missing)")
    info = json.loads(info_path.read_text())
    seq = sequence or open_sequence(info["sequence"])
    metrics: dict = {k: info.get(k) for k in RUN_KEYS}
    trajectories = _trajectory_metrics(run, seq, metrics)
    groups: dict[str, FrameGroup] = {}
    _training_view_metrics(info.get("train_views"), metrics, groups)
    mcfg = update(MapperConfig(), info["config"]["mapper"], "mapper.")    # the run's mapper config, as run
    ho_seen = _multiview_metrics(run, seq, mcfg, metrics)
    views = _map_metrics(run, seq, mcfg, int(info["config"].get("sample_views", 3)), device, metrics, groups,
                         ho_seen)
    cloud = _cloud_metrics(run, seq, info, metrics, groups)
    inventory_scores, inventory = inventory_metrics(run, seq)
    metrics.update(inventory_scores)
    metrics["classes"] = list(CLASS_NAMES)
    metrics["protocol"] = __doc__.split("\n\n")[1].strip()
    FrameRecords(info["sequence"], groups).save(run)
    atomic_write_text(run / "metrics.json", json.dumps(metrics, indent=1) + "\n")
    if info.get("labels"):
        atomic_write_text(run / "labels.json", json.dumps(
            {"sequence": info["sequence"], "species": info["species"], "protocol": LABEL_PROTOCOL,
             "traversals": info["labels"]}, indent=1) + "\n")
    write_report(run, metrics, {k: v for k, v in trajectories.items() if len(v[0])},
                 None if cloud is None else cloud.xyz, None if cloud is None else cloud.labels, views, inventory)
    return metrics


def _ground_truth_views(run: Path, seq: Sequence) -> Iterator[tuple]:
    """(K, width, height, T_world_cam, depth_gt) of every keyframe with ground-truth depth, at its
    ground-truth pose (what the cameras saw, whatever the estimate)."""
    for name, trav in seq.traversals.items():
        by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
        stamps, poses = _poses(run / f"gt_{name}.tum")
        for stamp, T_wr in zip(stamps, poses):
            frame = by_stamp.get(int(stamp))
            depth = None if frame is None else frame.depth_gt_m
            if depth is not None:
                cam = frame.camera
                yield cam.K, cam.width, cam.height, T_wr @ cam.T_robot_cam, depth
                frame.release()


def inventory_metrics(run: Path, seq: Sequence) -> tuple[dict, dict[str, Table] | None]:
    """The inventory's scores (INVENTORY_KEYS and `inventory_counts`; null without the run's
    inventory or the sequence's ground_truth/) and the run's inventory tables (None without)."""
    pred = read_run_inventory(run)
    truth_dir = Path(seq.root) / GROUND_TRUTH_DIR
    if pred is None or not truth_dir.is_dir():
        return {k: None for k in (*INVENTORY_KEYS, "inventory_counts")}, pred
    truth = read_inventory(truth_dir)
    return score_inventory(pred, truth, seen_objects(truth, _ground_truth_views(run, seq))), pred


def _trajectory_metrics(run: Path, seq: Sequence, metrics: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """ATE per traversal: trajectory_NAME.tum against gt_NAME.tum at the stamps both hold."""
    trajectories = {}
    for name in seq.traversals:
        s_est, T_est = _keyframe_poses(run, name)
        s_gt, T_gt = _poses(run / f"gt_{name}.tum")
        _, i, j = np.intersect1d(s_est, s_gt, return_indices=True)
        est, gt = T_est[i], T_gt[j]
        trajectories[name] = (est, gt)
        metrics[f"ate_{name}_m"] = round(absolute_trajectory_error(est, gt).rmse, 5) if len(est) >= 3 else None
    metrics.setdefault("ate_val_m", None)
    return trajectories


def _training_view_metrics(tv: dict | None, metrics: dict, groups: dict[str, FrameGroup]) -> None:
    """Training views, scored while mapping (run.json `train_views`); their records go to groups["tv"]
    (when the run kept each keyframe's confusion matrix, as every run since frames.npz does)."""
    cm_tv, tgt = ConfusionMatrix(), ConfusionMatrix()
    if tv is not None:
        cm_tv.counts = np.array(tv["confusion"], dtype=cm_tv.counts.dtype)
        tgt.counts = np.array(tv["target_confusion"], dtype=tgt.counts.dtype)
    records, extra = (tv["records"], tv["extra"]) if tv is not None else ([], [])
    if records and all("confusion" in e for e in extra):
        groups["tv"] = frame_group([f"train/{r['stamp_ns']}" for r in records], [e["confusion"] for e in extra],
                                   psnr_db=[r["psnr_db"] for r in records], ssim=[e["ssim"] for e in extra])
    s = cm_tv.summary()
    metrics.update({
        "psnr_train_db": round(float(np.mean([r["psnr_db"] for r in records])), 4) if records else None,
        "ssim_train": round(float(np.mean([e["ssim"] for e in extra])), 5) if extra else None,
        "lpips_train": _mean([e.get("lpips") for e in extra]),
        "miou_tv": s["miou"], "struct_miou_tv": s["miou_structural"], "tree_miou_tv": s["miou_tree"],
        "iou_tv": s["iou"],
        "target_miou_tv": tgt.summary()["miou"],
    })


def _multiview_metrics(run: Path, seq: Sequence, mcfg: MapperConfig, metrics: dict) -> dict[int, np.ndarray]:
    """miou_tv_supervision and miou_tv_multiview_vote (per class: iou_tv_*), and the held-out
    ceiling: miou_ho_multiview_vote (the training keyframes' vote on the held-out pixels, unseen
    ones wrong), ho_multiview_coverage (the share of held-out pixels a training keyframe sees) and
    miou_ho_seen_vote (the vote on those pixels alone); null without ground truth or labels.
    Returns the seen pixels of each held-out keyframe by stamp ((h, w) bool; {} without)."""
    size = (mcfg.label_width, mcfg.label_height)
    views = training_vote_views(run, seq.train, size)
    score = score_vote(views) if views else None
    held_out = [v for name, trav in seq.traversals.items() if name != "train"
                for v in held_out_vote_views(run, trav, name, size)]
    ho = score_held_out_vote(views, held_out) if views and held_out else None
    for key, cm in (("tv_supervision", None if score is None else score.supervision),
                    ("tv_multiview_vote", None if score is None else score.vote),
                    ("ho_multiview_vote", None if ho is None else ho.vote),
                    ("ho_seen_vote", None if ho is None else ho.seen_vote)):
        s = cm.summary() if cm is not None else {"miou": None, "iou": None}
        metrics[f"miou_{key}"], metrics[f"iou_{key}"] = s["miou"], s["iou"]
    metrics["multiview_vote_views_per_pixel"] = None if score is None else round(score.mean_views, 3)
    metrics["ho_multiview_coverage"] = None if ho is None else round(ho.coverage, 4)
    return {} if ho is None else ho.seen_masks


def _map_metrics(run: Path, seq: Sequence, mcfg: MapperConfig, sample_views: int, device: str, metrics: dict,
                 groups: dict[str, FrameGroup], ho_seen: dict[int, np.ndarray]) -> list[SampleView]:
    """Held-out frames rendered from map.ply (the validation keyframes at their estimated poses,
    never optimised; their records go to groups["ho"]) and the report's `sample_views` training
    views; returns the sample views. ho_seen: the held-out pixels a training keyframe sees, by
    stamp, where the map is also scored alone (miou_ho_seen)."""
    lpips, metrics["lpips_status"] = load_lpips(device)
    cm_ho, cm_ho_seen, cm_tv_final = ConfusionMatrix(), ConfusionMatrix(), ConfusionMatrix()
    psnr_val, ssim_val, lpips_val, views = [], [], [], []
    ho_frames, ho_confusions, final_frames, final_confusions = [], [], [], []
    store = load_map(run / "map.ply", device=device, voxel_size_m=mcfg.voxel_size_m) \
        if (run / "map.ply").is_file() else None
    window = gaussian_window(mcfg.ssim_window, mcfg.ssim_sigma)
    rw, rh, lw, lh = mcfg.render_width, mcfg.render_height, mcfg.label_width, mcfg.label_height
    for name, trav in seq.traversals.items():
        est_stamps, est_poses = _keyframe_poses(run, name) if store is not None else ([], [])
        by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
        held_out = name != "train"
        picks = _pick(len(est_stamps), sample_views)
        for k, (stamp, T_wr) in enumerate(zip(est_stamps, est_poses)):
            frame = by_stamp[int(stamp)]
            T_wc = T_wr @ frame.camera.T_robot_cam
            gt = frame.labels_gt
            gt_small = None if gt is None else resize_labels(gt, lw, lh)
            colour_needed = held_out or k in picks      # other training keyframes: the labels alone
            out = _render(store, frame, T_wc, mcfg, rw, rh) if colour_needed else None
            sem = out if out is not None and (lw, lh) == (rw, rh) else _render(store, frame, T_wc, mcfg, lw, lh)
            if not held_out and gt_small is not None and sem.labels is not None:
                final_frames.append(f"{name}/{int(stamp)}")
                final_confusions.append(ConfusionMatrix().update(gt_small, sem.labels).counts)
                cm_tv_final.counts += final_confusions[-1]
            if not colour_needed:
                frame.release()
                continue
            mono = frame.mono_inv_depth
            target = torch.from_numpy(photometric_target(frame.rgb, None if mono is None else mono <= 0, rw, rh))
            color = torch.from_numpy(out.color).clamp(0, 1)
            if held_out:
                psnr_val.append(psnr_db(color, target))
                ssim_val.append(float(ssim(color, target, window)))
                lpips_val.append(lpips(color, target) if lpips is not None else None)
                frame_cm = ConfusionMatrix()
                if gt_small is not None and sem.labels is not None:
                    frame_cm.update(gt_small, sem.labels)
                    cm_ho.counts += frame_cm.counts
                    seen = ho_seen.get(int(stamp))
                    if seen is not None:
                        cm_ho_seen.update(gt_small[seen], sem.labels[seen])
                ho_frames.append(f"{name}/{int(stamp)}")
                ho_confusions.append(frame_cm.counts)
            if k in picks:
                views.append(SampleView(f"{name} {k} ({'held-out' if held_out else 'training'}; labels: GT)",
                                        (target.numpy() * 255).astype(np.uint8),
                                        (color.numpy() * 255).astype(np.uint8), gt_small, sem.labels))
            frame.release()
    if ho_frames:
        groups["ho"] = frame_group(ho_frames, ho_confusions, psnr_db=psnr_val, ssim=ssim_val)
    if final_frames:
        groups["tv_final"] = frame_group(final_frames, final_confusions)
    s = cm_ho.summary()
    metrics.update({
        "psnr_val_db": round(float(np.mean(psnr_val)), 4) if psnr_val else None,
        "ssim_val": round(float(np.mean(ssim_val)), 5) if ssim_val else None,
        "lpips_val": _mean(lpips_val),
        "miou_ho": s["miou"], "struct_miou_ho": s["miou_structural"], "tree_miou_ho": s["miou_tree"],
        "iou_ho": s["iou"],
    })
    seen = cm_ho_seen.summary() if ho_seen else {"miou": None, "iou": None}
    metrics["miou_ho_seen"], metrics["iou_ho_seen"] = seen["miou"], seen["iou"]
    final = cm_tv_final.summary() if final_frames else {"miou": None, "iou": None}
    metrics["miou_tv_final"], metrics["iou_tv_final"] = final["miou"], final["iou"]
    return views


def _reference_views(run: Path, trav) -> Iterator[ReferenceView]:
    """The traversal's keyframes with ground-truth labels, at their estimated camera poses."""
    by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
    for stamp, T_wr in zip(*_keyframe_poses(run, trav.name)):
        frame = by_stamp[int(stamp)]
        labels = frame.labels_gt
        frame.release()
        if labels is not None:
            cam = frame.camera
            yield ReferenceView(f"{trav.name}/{stamp}", cam.K, cam.width, cam.height, T_wr @ cam.T_robot_cam, labels)


def _cloud_metrics(run: Path, seq: Sequence, info: dict, metrics: dict,
                   groups: dict[str, FrameGroup]) -> SemanticCloudPoints | None:
    """The semantic clouds, naive and fused, at the keyframes of both traversals; the details go to
    cloud_metrics.json, each reference frame's share to groups["cloud_<name>"]. Returns the fused
    cloud (None when the run did not fuse)."""
    paths = {"naive": run / "semantic_cloud_naive.ply", "fused": run / "semantic_cloud.ply"}
    if not all(p.is_file() for p in paths.values()):
        metrics["cloud_struct_miou_naive"] = metrics["cloud_struct_miou_fused"] = None
        return None
    clouds = {k: SemanticCloudPoints.from_ply(p) for k, p in paths.items()}
    radius = float(info["config"].get("cloud_score_radius_m", 0.05))
    # each cloud twice: with the footprint of `radius` (the headline numbers) and with one pixel
    # per voxel centre ("_point": the sparse coverage the paper reports, 4.5-5.8 %)
    arrays = {k + s: (c.xyz, c.labels) for k, c in clouds.items() for s in ("", "_point")}
    radii = {k: (0.0 if k.endswith("_point") else radius) for k in arrays}
    per_trav = {name: score_clouds(arrays, _reference_views(run, trav), radii) for name, trav in seq.traversals.items()}
    total: dict[str, CloudScore] = {}
    for scores in per_trav.values():
        for k, sc in scores.items():
            total[k] = sc if k not in total else total[k].merged(sc)
    for k, sc in total.items():
        groups[f"cloud_{k}"] = frame_group([v.name for v in sc.per_view], [v.counts for v in sc.per_view],
                                           covered_pixels=[v.covered_pixels for v in sc.per_view],
                                           total_pixels=[v.total_pixels for v in sc.per_view])
    for k in clouds:
        summ = total[k].confusion.summary()
        metrics[f"cloud_struct_miou_{k}"] = summ["miou_structural"]
        metrics[f"cloud_iou_{k}"] = summ["iou"]
        metrics[f"cloud_coverage_{k}"] = round(total[k].coverage, 6)
    detail = {"sequence": info["sequence"], "reference": "keyframes of both traversals with ground-truth labels, "
              "at the run's camera poses", "score_radius_m": radius,
              **{f"cloud_struct_miou_{k}": total[k].structural_miou for k in arrays},
              **{f"coverage_{k}": round(total[k].coverage, 6) for k in arrays},
              "per_traversal": {name: {k: sc.summary() for k, sc in s.items()} for name, s in per_trav.items()},
              "all_keyframes": {k: sc.summary() for k, sc in total.items()},
              "fusion": info.get("fusion")}
    atomic_write_text(run / "cloud_metrics.json", json.dumps(detail, indent=1) + "\n")
    return clouds["fused"]
