"""End to end: tools/map.py (the online pipeline) on a tiny generated sequence, deterministic mode."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from arborsplat_ti.backend import select_backend
from arborsplat_ti.cli import main
from arborsplat_ti.data.formats import stamp_name
from arborsplat_ti.data.inventory_files import read_inventory
from arborsplat_ti.evaluation.frames import FrameRecords, metric_value
from arborsplat_ti.evaluation.run_metrics import HEADLINE, evaluate_run
from arborsplat_ti.evaluation.trajectory import read_tum
from arborsplat_ti.fusion.records import SemanticCloudPoints
from arborsplat_ti.mapping.map_io import load_checkpoint, read_map_ply
from arborsplat_ti.run import ONLINE_CHECKPOINT_S, RunOptions
from arborsplat_ti.sim.generate import generate

REPO = Path(__file__).resolve().parents[1]

STEPS = 2
SMALL = ["mapper.render_width=80", "mapper.render_height=50", "mapper.label_width=80",
         "mapper.label_height=50", "mapper.budget=500"]


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    select_backend("cpu")
    out = tmp_path_factory.mktemp("seq") / "pear"
    generate("pear_harvesting", out, frames=110, val_frames=40, width=160, height=100, progress=False)
    return out


def map_cli(*args: str | Path, wait: bool = True):
    """tools/map.py in a fresh process (its own Taichi: one CPU thread in the deterministic mode)."""
    cmd = [sys.executable, str(REPO / "tools" / "map.py"), *map(str, args), "--arch", "cpu",
           "--config", str(REPO / "configs" / "pear.yaml"), *[a for s in SMALL for a in ("--set", s)]]
    env = {**os.environ, "TI_CPU_MAX_NUM_THREADS": "1"}
    if not wait:   # Ctrl-C reaches it as at a terminal: a pytest-xdist worker ignores SIGINT, and
        # a child inheriting that never raises KeyboardInterrupt
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def full_run(sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "full"
    res = map_cli(sequence, "--out", out, "--steps-per-keyframe", STEPS, "--rerun", out / "run.rrd",
                  "--mcap", out / "run.mcap")
    assert res.returncode == 0, res.stderr[-3000:]
    return out, json.loads((out / "metrics.json").read_text())


def test_metrics_present_and_sane(full_run):
    out, m = full_run
    for key in HEADLINE:
        assert key in m, key
    assert m["n_keyframes_train"] >= 8 and m["n_keyframes_val"] >= 2
    assert 0 <= m["ate_train_m"] < 0.5 and 0 <= m["ate_val_m"] < 1.0
    assert 8 < m["psnr_train_db"] < 40 and 5 < m["psnr_val_db"] < 40
    assert 0 < m["ssim_train"] <= 1 and 0 < m["ssim_val"] <= 1
    computed = not m["lpips_status"].startswith("not computed")    # LPIPS only with its weights here
    assert (m["lpips_train"] is not None) == computed and (m["lpips_val"] is not None) == computed
    for key in ("miou_tv", "miou_ho", "struct_miou_tv", "struct_miou_ho", "cloud_struct_miou_naive",
                "cloud_struct_miou_fused"):
        assert 0.1 < m[key] <= 1.0, (key, m[key])
    assert m["iou_tv"]["ground"] > 0.5 and set(m["iou_ho"]) == {"sky", "ground", "canopy", "trunk", "trellis",
                                                                   "fruit"}
    assert m["steps_per_keyframe_median"] == STEPS
    # the multi-view ceiling (issue 15) starts from the supervision the map was trained on
    assert m["miou_tv_supervision"] == m["target_miou_tv"] and m["multiview_vote_views_per_pixel"] > 1
    assert 0.1 < m["miou_tv_multiview_vote"] <= 1.0
    # and the held-out one: the training keyframes see part of the held-out views, not all of them
    assert 0.2 < m["ho_multiview_coverage"] < 1.0
    assert 0.1 < m["miou_ho_seen_vote"] <= 1.0 and m["miou_ho_multiview_vote"] <= m["miou_ho_seen_vote"]
    assert 0.1 < m["miou_ho_seen"] <= 1.0
    # every training keyframe rendered again from map.ply: what the final map kept of it
    assert 0.1 < m["miou_tv_final"] <= 1.0 and set(m["iou_tv_final"]) == set(m["iou_tv"])
    assert 0 < m["max_active_gaussians"] <= m["n_gaussians"]


def test_files_readable(full_run):
    out, m = full_run
    rows, _ = read_map_ply(out / "map.ply")
    assert len(rows) == m["n_gaussians"]
    assert len(SemanticCloudPoints.from_ply(out / "semantic_cloud.ply")) > 100
    for name, n in (("train", m["n_keyframes_train"]), ("val", m["n_keyframes_val"])):
        stamps, poses = read_tum(out / f"trajectory_{name}.tum")
        gt_stamps, _ = read_tum(out / f"gt_{name}.tum")
        assert len(stamps) == n and np.array_equal(stamps, gt_stamps) and poses.shape == (n, 4, 4)
    report = (out / "report.md").read_text()
    for png in ("trajectories.png", "views.png", "iou.png", "inventory.png"):
        assert png in report and (out / png).stat().st_size > 1000
    inventory = read_inventory(out / "inventory")      # written by the run, scored against ground_truth/
    assert m["inventory_counts"]["trees"] == len(inventory["trees"]["tree_id"])
    rerun_bin = Path(sys.executable).with_name("rerun")
    res = subprocess.run([str(rerun_bin), "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    from mcap.reader import make_reader
    with open(out / "run.mcap", "rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert len(topics) >= 4


def test_evaluate_recomputes(full_run):
    out, m = full_run
    again = evaluate_run(out)
    for key in ("ate_train_m", "ate_val_m", "psnr_val_db", "miou_tv", "miou_ho", "cloud_struct_miou_fused"):
        assert again[key] == pytest.approx(m[key], abs=1e-6), key


def test_frame_records_reproduce_the_pooled_metrics(full_run, capsys):
    out, m = full_run
    rec = FrameRecords.load(out)
    assert set(rec.groups) == {"tv", "ho", "tv_final", "cloud_naive", "cloud_fused", "cloud_naive_point", "cloud_fused_point"}
    assert len(rec.groups["tv"]) == m["n_keyframes_train"] and len(rec.groups["ho"]) == m["n_keyframes_val"]
    assert len(rec.groups["cloud_fused"]) == m["n_keyframes_train"] + m["n_keyframes_val"]
    six, four = 5.01e-7, 5.01e-5           # metrics.json rounds to 6 (IoU) and 4 (PSNR) decimals
    for key in ("miou_tv", "struct_miou_tv", "tree_miou_tv", "miou_ho", "struct_miou_ho", "tree_miou_ho",
                "miou_tv_final", "cloud_struct_miou_naive", "cloud_struct_miou_fused", "cloud_coverage_fused"):
        assert metric_value(rec, key) == pytest.approx(m[key], abs=six), key
    for cls, iou in m["iou_ho"].items():
        if iou is not None:
            assert metric_value(rec, f"iou_ho.{cls}") == pytest.approx(iou, abs=six), cls
    for key in ("psnr_train_db", "psnr_val_db", "ssim_train", "ssim_val"):
        assert metric_value(rec, key) == pytest.approx(m[key], abs=four), key
    # a run against itself: every difference and interval is 0
    assert main(["compare", str(out), str(out), "--resamples", "200"]) == 0
    lines = capsys.readouterr().out.splitlines()
    (miou,) = [ln for ln in lines if ln.startswith("miou_ho ")]
    assert miou.split()[3:] == ["+0.000", "[+0.000,", "+0.000]", str(m["n_keyframes_val"])]


def test_resume_after_ctrl_c_matches_uninterrupted_run(sequence, full_run, tmp_path):
    out = tmp_path / "resumed"
    proc = map_cli(sequence, "--out", out, "--steps-per-keyframe", STEPS, "--quiet", wait=False)
    # Ctrl-C once 3 keyframes are mapped: the run writes a keyframe's labels before mapping it and
    # checkpoints after each keyframe in the deterministic mode, so a fifth label file means the
    # checkpoint holds at least 4. Counting files is cheap enough to poll often on a loaded machine.
    labels = out / "labels" / "train"
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 600:
        if labels.is_dir() and sum(1 for _ in labels.glob("*.png")) >= 5:
            proc.send_signal(signal.SIGINT)
            break
        time.sleep(0.02)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    assert "--resume" in err and (out / "map.ply").is_file()     # the map so far is kept
    done = load_checkpoint(out / "checkpoint.pt")["keyframes_done"]
    assert 3 <= done < full_run[1]["n_keyframes_train"]
    res = map_cli(sequence, "--out", out, "--steps-per-keyframe", STEPS, "--quiet", "--resume")
    assert res.returncode == 0, res.stderr[-3000:]
    # The deterministic mode repeats itself bit for bit (one Taichi and one KISS-ICP thread, the
    # seeded numpy RANSAC of the ground plane), so the resumed map is the uninterrupted one.
    a, _ = read_map_ply(full_run[0] / "map.ply")
    b, _ = read_map_ply(out / "map.ply")
    for name in a.fields:
        assert torch.equal(a.fields[name], b.fields[name]), name
    m = json.loads((out / "metrics.json").read_text())
    for key in ("n_keyframes_train", "n_keyframes_val", "ate_train_m", "ate_val_m", "psnr_train_db", "miou_tv",
                "miou_ho", "cloud_struct_miou_fused", "n_gaussians"):
        assert m[key] == full_run[1][key], key


def test_realtime_replay_optimises_each_keyframe_until_the_next_is_due(sequence, full_run, tmp_path):
    # --realtime: each training keyframe is optimised until the next one is due in a replay of the
    # keyframe stamps at `speed` x real time, so the traversal takes at least its replayed span,
    # and every keyframe gets at least one step however slow the machine is.
    speed = 2.0
    out = tmp_path / "realtime"
    res = map_cli(sequence, "--out", out, "--realtime", "--speed", speed, "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["schedule"] == "until-next" and m["speed"] == speed
    stamps, _ = read_tum(out / "trajectory_train.tum")
    assert m["timings"]["train"]["wall_s"] >= (stamps[-1] - stamps[0]) / 1e9 / speed
    steps = [r["steps"] for r in json.loads((out / "run.json").read_text())["train_views"]["records"]]
    assert len(steps) == m["n_keyframes_train"] == full_run[1]["n_keyframes_train"] and min(steps) >= 1
    assert m["steps_per_keyframe_median"] == float(np.median(steps))
    train = m["timings"]["train"]       # lateness: counted in the replay, not in the fixed schedule
    assert 0 <= train["keyframes_late"] <= len(steps) and train["late_s_max"] >= 0.0
    assert full_run[1]["timings"]["train"]["keyframes_late"] is None
    # online, checkpoints come at most every ONLINE_CHECKPOINT_S, and one after the last keyframe
    assert RunOptions().checkpoint_interval_s == ONLINE_CHECKPOINT_S > 0
    assert RunOptions(steps_per_keyframe=STEPS).checkpoint_interval_s == 0.0
    assert load_checkpoint(out / "checkpoint.pt")["keyframes_done"] == len(steps)


def test_empty_sequence_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    res = map_cli(tmp_path / "empty", "--out", tmp_path / "run", "--steps-per-keyframe", 1, "--quiet")
    assert res.returncode == 2 and "calibration.yaml" in res.stderr, res.stderr[-3000:]


def test_sequence_without_lidar(sequence, tmp_path):
    seq = tmp_path / "nolidar"
    shutil.copytree(sequence, seq)
    shutil.rmtree(seq / "train" / "ouster" / "points")
    res = map_cli(seq, "--out", tmp_path / "run", "--steps-per-keyframe", 1, "--quiet")
    assert res.returncode == 2 and "ouster/points" in res.stderr, res.stderr[-3000:]


def test_corrupt_image_mid_sequence(sequence, full_run, tmp_path):
    seq = tmp_path / "corrupt"
    shutil.copytree(sequence, seq)
    stamps, _ = read_tum(full_run[0] / "trajectory_train.tum")
    k = 3
    (bad,) = (seq / "train" / "zed_multi").glob(f"*/rgb/{stamp_name(int(stamps[k]))}.*")
    bad.write_bytes(b"not a jpeg")
    out = tmp_path / "run"
    res = map_cli(seq, "--out", out, "--steps-per-keyframe", 1, "--quiet")
    assert res.returncode == 2 and bad.name in res.stderr, res.stderr[-3000:]
    assert load_checkpoint(out / "checkpoint.pt")["keyframes_done"] == k   # what was done is kept
    assert (out / "map.ply").is_file() and (out / "trajectory_train.tum").is_file()


def test_a_field_style_recording_without_poses_scores_or_known_species_maps(tiny, tmp_path):
    # no ground truth, no segmenter scores, a species without built-in bands: it maps, ATE is null
    seq = tmp_path / "field"
    shutil.copytree(tiny, seq)
    for trav in ("train", "val"):
        shutil.rmtree(seq / trav / "fixposition")
        shutil.rmtree(seq / trav / "zed_multi" / "cam_2" / "segmenter")
    info = (seq / "sequence.yaml").read_text().replace("species: apple", "species: cherry")
    (seq / "sequence.yaml").write_text(info)
    out = tmp_path / "run"
    res = map_cli(seq, "--out", out, "--steps-per-keyframe", 1, "--segmenter", "none", "--set", "species=cherry",
                  "--rerun", out / "run.rrd", "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stderr.count("no fixposition/odometry/poses/ folder") == 2      # once per traversal
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_train_m"] is None and m["ate_val_m"] is None and m["psnr_train_db"] > 5
    assert m["variant"] == "ns" and m["miou_tv"] is None and m["n_keyframes_train"] >= 2
    for name in ("map.ply", "report.md", "run.rrd", "trajectory_train.tum"):
        assert (out / name).stat().st_size > 0, name



def test_validation_cameras_outside_the_lidar_track_are_reported_once(tiny, tmp_path):
    # the training pass without keyframes is an error (test_corrupt_image's neighbours); the
    # validation pass without any is one warning, and its metrics are null
    from arborsplat_ti.data.formats import parse_stamp
    seq = tmp_path / "late_val"
    shutil.copytree(tiny, seq)
    for path in (seq / "val" / "zed_multi").glob("*/*/*"):
        later = stamp_name(parse_stamp(path.stem) + 1000 * 10**9)     # 1000 s after the LiDAR
        path.rename(path.with_name(later + path.suffix))
    out = tmp_path / "run"
    res = map_cli(seq, "--out", out, "--steps-per-keyframe", 1, "--quiet")
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stderr.count("no keyframe in the val traversal") == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_keyframes_val"] == 0 and m["miou_ho"] is None and m["psnr_val_db"] is None
    assert m["ate_val_m"] is None and m["n_keyframes_train"] >= 2


def test_small_things_a_missing_val_said_once_and_no_map_without_keyframes(tiny, tmp_path):
    no_val = tmp_path / "no_val"
    shutil.copytree(tiny, no_val, ignore=shutil.ignore_patterns("val"))
    res = subprocess.run([sys.executable, str(REPO / "tools" / "label.py"), str(no_val), "--out",
                          str(tmp_path / "labels"), "--quiet"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stderr.count("no val/ traversal") == 1          # not again from the segmentation process
    # a training pass whose cameras all lie after its LiDAR: an error, and no map.ply of nothing
    late = tmp_path / "late_train"
    shutil.copytree(no_val, late)
    from arborsplat_ti.data.formats import parse_stamp
    for path in (late / "train" / "zed_multi").glob("*/*/*"):
        path.rename(path.with_name(stamp_name(parse_stamp(path.stem) + 1000 * 10**9) + path.suffix))
    out = tmp_path / "run"
    res = map_cli(late, "--out", out, "--steps-per-keyframe", 1, "--quiet")
    assert res.returncode == 2 and "no keyframe in the training traversal" in res.stderr, res.stderr[-3000:]
    assert "Traceback" not in res.stderr and not (out / "map.ply").exists()
