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
- the semantic cloud, naive and fused: voxel centres projected into the keyframes of both
  traversals at their estimated camera poses (the map's frame), covered pixels scored against the
  ground-truth labels (`fusion.scoring`), structural mIoU.
- LPIPS (AlexNet, `evaluation.perceptual`) beside PSNR/SSIM when its weights are on this machine;
  `lpips_status` says why it is missing otherwise.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..classes import CLASS_NAMES
from ..data.formats import atomic_write_text
from ..data.reader import Sequence, open_sequence
from ..fusion.records import SemanticCloudPoints
from ..fusion.scoring import ReferenceView, score_clouds
from ..configtree import update
from ..mapping.config import MapperConfig
from ..mapping.losses import gaussian_window, ssim
from ..mapping.map_io import load_map
from ..mapping.mapper import psnr_db
from ..mapping.render import render_pose
from ..mapping.views import photometric_target
from .perceptual import load_lpips
from .report import SampleView, write_report
from .semantic import ConfusionMatrix, resize_labels
from .trajectory import absolute_trajectory_error, read_tum

# The keys every metrics.json holds (issue 7, item 4); more follow them.
HEADLINE = ("ate_train_m", "ate_val_m", "psnr_train_db", "psnr_val_db", "ssim_train", "ssim_val", "miou_tv",
            "miou_ho", "struct_miou_tv", "struct_miou_ho", "tree_miou_tv", "tree_miou_ho", "iou_tv", "iou_ho",
            "cloud_struct_miou_naive", "cloud_struct_miou_fused", "n_keyframes_train", "n_keyframes_val",
            "n_gaussians", "max_active_gaussians", "steps_per_keyframe_median", "wall_s")


def _trajectory(run: Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, estimate, ground truth) at the stamps both files hold."""
    est_path, gt_path = run / f"trajectory_{name}.tum", run / f"gt_{name}.tum"
    if not est_path.is_file():
        return np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
    s_est, T_est = read_tum(est_path)
    s_gt, T_gt = read_tum(gt_path) if gt_path.is_file() else (np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    common, i, j = np.intersect1d(s_est, s_gt, return_indices=True)
    return common, T_est[i], T_gt[j]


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


def evaluate_run(run_dir, device: str = "cpu", sequence: Sequence | None = None) -> dict:
    """Score the run folder, write metrics.json and report.md; returns the metrics."""
    run = Path(run_dir)
    info_path = run / "run.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not a finished run folder (run.json is missing)")
    info = json.loads(info_path.read_text())
    seq = sequence or open_sequence(info["sequence"])
    cfg = info["config"]
    mcfg = update(MapperConfig(), cfg["mapper"], "mapper.")   # the run's mapper config, as run
    metrics: dict = {k: info[k] for k in ("sequence", "species", "variant", "poses", "schedule", "speed",
                                          "n_keyframes_train", "n_keyframes_val", "n_gaussians",
                                          "max_active_gaussians", "steps_per_keyframe_median", "wall_s",
                                          "fusion_ms_per_keyframe_median", "timings")}

    # -- trajectories
    trajectories = {}
    for name in seq.traversals:
        stamps, est, gt = _trajectory(run, name)
        trajectories[name] = (est, gt)
        metrics[f"ate_{name}_m"] = round(absolute_trajectory_error(est, gt).rmse, 5) if len(est) >= 3 else None
    metrics.setdefault("ate_val_m", None)

    # -- training views (scored while mapping)
    tv = info["train_views"]
    cm_tv = ConfusionMatrix()
    cm_tv.counts = np.array(tv["confusion"], dtype=cm_tv.counts.dtype)
    s = cm_tv.summary()
    metrics.update({
        "psnr_train_db": round(float(np.mean([r["psnr_db"] for r in tv["records"]])), 4) if tv["records"] else None,
        "ssim_train": round(float(np.mean([e["ssim"] for e in tv["extra"]])), 5) if tv["extra"] else None,
        "lpips_train": _mean([e.get("lpips") for e in tv["extra"]]),
        "miou_tv": s["miou"], "struct_miou_tv": s["miou_structural"], "tree_miou_tv": s["miou_tree"],
        "iou_tv": s["iou"],
    })
    tgt = ConfusionMatrix()
    tgt.counts = np.array(tv["target_confusion"], dtype=tgt.counts.dtype)
    metrics["target_miou_tv"] = tgt.summary()["miou"]

    # -- held-out frames from the final map, and the sample views
    store = load_map(run / "map.ply", device=device, voxel_size_m=mcfg.voxel_size_m)
    window = gaussian_window(mcfg.ssim_window, mcfg.ssim_sigma)
    rw, rh, lw, lh = mcfg.render_width, mcfg.render_height, mcfg.label_width, mcfg.label_height
    lpips, metrics["lpips_status"] = load_lpips(device)
    cm_ho, psnr_val, ssim_val, lpips_val, views = ConfusionMatrix(), [], [], [], []
    for name, trav in seq.traversals.items():
        est_stamps, est_poses = (read_tum(run / f"trajectory_{name}.tum")
                                 if (run / f"trajectory_{name}.tum").is_file() else ([], []))
        by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
        picks = _pick(len(est_stamps), int(cfg.get("sample_views", 3)))
        for k, (stamp, T_wr) in enumerate(zip(est_stamps, est_poses)):
            held_out = name != "train"
            if not held_out and k not in picks:
                continue
            frame = by_stamp[int(stamp)]
            T_wc = T_wr @ frame.camera.T_robot_cam
            out = _render(store, frame, T_wc, mcfg, rw, rh)
            sem = out if (lw, lh) == (rw, rh) else _render(store, frame, T_wc, mcfg, lw, lh)
            mono = frame.mono_inv_depth
            target = torch.from_numpy(photometric_target(frame.rgb, None if mono is None else mono <= 0, rw, rh))
            color = torch.from_numpy(out.color).clamp(0, 1)
            gt = frame.labels_gt
            gt_small = None if gt is None else resize_labels(gt, lw, lh)
            if held_out:
                psnr_val.append(psnr_db(color, target))
                ssim_val.append(float(ssim(color, target, window)))
                lpips_val.append(lpips(color, target) if lpips is not None else None)
                if gt_small is not None and sem.labels is not None:
                    cm_ho.update(gt_small, sem.labels)
            if k in picks:
                views.append(SampleView(f"{name} {k} ({'held-out' if held_out else 'training'}; labels: GT)",
                                        (target.numpy() * 255).astype(np.uint8),
                                        (color.numpy() * 255).astype(np.uint8), gt_small, sem.labels))
            for part in ("rgb", "mono_inv_depth", "labels_gt"):
                frame.__dict__.pop(part, None)
    s = cm_ho.summary()
    metrics.update({
        "psnr_val_db": round(float(np.mean(psnr_val)), 4) if psnr_val else None,
        "ssim_val": round(float(np.mean(ssim_val)), 5) if ssim_val else None,
        "lpips_val": _mean(lpips_val),
        "miou_ho": s["miou"], "struct_miou_ho": s["miou_structural"], "tree_miou_ho": s["miou_tree"],
        "iou_ho": s["iou"],
    })

    # -- the semantic cloud, naive vs fused
    cloud_xyz = cloud_labels = None
    paths = {"naive": run / "semantic_cloud_naive.ply", "fused": run / "semantic_cloud.ply"}
    if all(p.is_file() for p in paths.values()):
        clouds = {k: SemanticCloudPoints.from_ply(p) for k, p in paths.items()}
        cloud_xyz, cloud_labels = clouds["fused"].xyz, clouds["fused"].labels

        def refs():
            for name, trav in seq.traversals.items():
                p = run / f"trajectory_{name}.tum"
                if not p.is_file():
                    continue
                by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
                for stamp, T_wr in zip(*read_tum(p)):
                    frame = by_stamp[int(stamp)]
                    labels = frame.labels_gt
                    frame.__dict__.pop("labels_gt", None)
                    if labels is not None:
                        cam = frame.camera
                        yield ReferenceView(f"{name}/{stamp}", cam.K, cam.width, cam.height,
                                            T_wr @ cam.T_robot_cam, labels)
        scores = score_clouds({k: (c.xyz, c.labels) for k, c in clouds.items()}, refs(),
                              float(cfg.get("cloud_score_radius_m", 0.05)))
        for k, sc in scores.items():
            summ = sc.confusion.summary()
            metrics[f"cloud_struct_miou_{k}"] = summ["miou_structural"]
            metrics[f"cloud_iou_{k}"] = summ["iou"]
            metrics[f"cloud_coverage_{k}"] = round(sc.coverage, 6)
    else:
        metrics["cloud_struct_miou_naive"] = metrics["cloud_struct_miou_fused"] = None

    metrics["classes"] = list(CLASS_NAMES)
    metrics["protocol"] = __doc__.split("\n\n", 1)[1].strip()
    atomic_write_text(run / "metrics.json", json.dumps(metrics, indent=1) + "\n")
    write_report(run, metrics, {k: v for k, v in trajectories.items() if len(v[0])}, cloud_xyz, cloud_labels, views)
    return metrics
