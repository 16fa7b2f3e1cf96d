"""Ground plane and height prior: constructed cases, then the simulated orchard presets."""
from __future__ import annotations

import json

import numpy as np
import pytest

from arborsplat_ti.classes import CANOPY, GROUND, IGNORE, SKY, TRELLIS, TRUNK
from arborsplat_ti.data.calibration import CameraCalibration
from arborsplat_ti.data.formats import write_depth, write_mono_inverse_depth
from arborsplat_ti.data.reader import CameraFrame
from arborsplat_ti.segmentation import (
    GroundPlaneTracker, HeightPriorConfig, PlaneFitConfig, apply_height_prior, camera_up,
    correct_labels, for_species,
)
from arborsplat_ti.segmentation.ground_plane import ransac_plane
from arborsplat_ti.imaging import min_pool_depth, resample_scores, sky_mask

# OpenCV camera looking along the robot's x axis, level: x_cam = -y_robot, y_cam = -z_robot.
T_ROBOT_CAM = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.2], [0, 0, 0, 1]], float)


# --------------------------------------------------------------------------------------------
# Ground plane
# --------------------------------------------------------------------------------------------
def ground_points(height: float, tilt_deg: float = 0.0, n: int = 4000, seed: int = 0,
                  noise: float = 0.01) -> np.ndarray:
    """Camera-frame points of a plane `height` below the camera, tilted about the camera x axis."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3, 3, n)
    z = rng.uniform(1, 10, n)
    t = np.radians(tilt_deg)
    y = height / np.cos(t) - z * np.tan(t) + rng.normal(0, noise, n)  # normal (0, -cos t, -sin t)
    return np.stack([x, y, z], axis=1)


def wall_points(z: float, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-3, 3, n), rng.uniform(0.0, 1.0, n), np.full(n, z)], axis=1)


def test_camera_up_of_a_level_camera_is_minus_y():
    cam = CameraCalibration("cam_2", 8, 5, np.eye(3), T_ROBOT_CAM)
    np.testing.assert_allclose(camera_up(cam), [0, -1, 0], atol=1e-12)


def test_level_ground_is_fitted_and_deterministic():
    pts = ground_points(1.2)
    a = GroundPlaneTracker().update(pts)
    b = GroundPlaneTracker().update(pts)
    assert a.status == "fitted"
    assert a.camera_height_m == pytest.approx(1.2, abs=0.02)
    assert a.tilt_deg < 1.0
    assert a.normal @ np.array([0, -1, 0]) > 0.99          # normal points up
    np.testing.assert_array_equal(a.normal, b.normal)
    assert a.offset == b.offset
    assert a.height_of(np.array([[0.0, 1.2, 5.0]]))[0] == pytest.approx(0.0, abs=0.03)


def test_ransac_plane_finds_the_plane_among_outliers_and_repeats_exactly():
    pts = np.concatenate([ground_points(1.2, tilt_deg=5.0, n=3000), wall_points(6.0, 1500)])
    fits = [ransac_plane(pts, 0.05, 200, np.random.default_rng(0)) for _ in range(20)]
    n, d, inliers = fits[0]
    t = np.radians(5.0)
    assert abs(n @ np.array([0.0, -np.cos(t), -np.sin(t)])) > 0.9999        # the ground, not the wall
    assert abs(abs(d) - 1.2) < 0.01 and 2900 < len(inliers) < 3200    # + wall points within 5 cm of it
    for other in fits[1:]:                                                  # 20 calls, one answer
        np.testing.assert_array_equal(other[0], n)
        np.testing.assert_array_equal(other[2], inliers)


def test_tilted_plane_is_rejected():
    tracker = GroundPlaneTracker()
    ok = GroundPlaneTracker().update(ground_points(1.2, tilt_deg=15.0))
    assert ok.status == "fitted" and ok.tilt_deg == pytest.approx(15.0, abs=1.0)
    plane = tracker.update(ground_points(1.2, tilt_deg=40.0))
    assert plane.status == "none"
    assert np.isnan(plane.camera_height_m)
    assert any("tilt" in r for r in tracker.last_reasons)


@pytest.mark.parametrize("height", [0.4, 2.6])
def test_implausible_camera_height_is_rejected(height):
    tracker = GroundPlaneTracker()
    assert tracker.update(ground_points(height)).status == "none"
    assert any("camera height" in r for r in tracker.last_reasons)
    assert tracker.accepted == 0


def test_median_check_waits_for_enough_planes():
    tracker = GroundPlaneTracker(PlaneFitConfig(median_min_count=3))
    assert tracker.update(ground_points(1.0, seed=1)).status == "fitted"
    assert tracker.update(ground_points(1.3, seed=2)).status == "fitted"   # one earlier plane: no check


def test_deviating_height_falls_back_to_the_running_median():
    tracker = GroundPlaneTracker()
    for k, h in enumerate((1.18, 1.22, 1.20)):
        assert tracker.update(ground_points(h, seed=k)).status == "fitted"
    plane = tracker.update(ground_points(1.55, seed=9))      # plausible, but 0.35 m off the median
    assert plane.status == "fallback"
    assert plane.camera_height_m == pytest.approx(1.20, abs=0.02)
    assert any("running median" in r for r in tracker.last_reasons)
    assert tracker.accepted == 3                              # the rejected fit is not remembered
    assert tracker.update(None).status == "fallback"          # no stereo at all: the median again


def test_refit_near_the_median_recovers_the_ground():
    tracker = GroundPlaneTracker()
    for k in range(3):
        tracker.update(ground_points(1.2, seed=10 + k))
    # a larger horizontal structure 0.35 m lower wins the first RANSAC; the ground is still there
    pts = np.concatenate([ground_points(1.55, n=6000, seed=3), ground_points(1.2, n=3000, seed=4)])
    plane = tracker.update(pts)
    assert plane.status == "refitted"
    assert plane.camera_height_m == pytest.approx(1.2, abs=0.03)


def test_refit_without_median_skips_a_dominant_wall():
    pts = np.concatenate([wall_points(3.0, 8000), ground_points(1.2, n=3000)])
    tracker = GroundPlaneTracker(PlaneFitConfig(distance_threshold_m=0.03))
    plane = tracker.update(pts)
    assert plane.status == "refitted", tracker.last_reasons
    assert plane.camera_height_m == pytest.approx(1.2, abs=0.03)


# --------------------------------------------------------------------------------------------
# Resampling to the label grid
# --------------------------------------------------------------------------------------------
def test_min_pool_keeps_a_thin_structures_own_depth():
    d = np.full((6, 9), 5.0, np.float32)
    d[1, 4] = 1.5                                    # one pixel of a thin post in front of the wall
    d[0, 0] = 0.1                                    # too near: not "in range"
    d[5, 8] = 0.0                                    # invalid
    d[3:, :3] = 0.0                                  # a footprint without any valid depth
    out = min_pool_depth(d, 3, 2, 0.3, 15.0)
    np.testing.assert_allclose(out, [[5.0, 1.5, 5.0], [0.0, 5.0, 5.0]])
    odd = min_pool_depth(d, 4, 4, 0.3, 15.0)         # non-integer ratio: the footprint minimum
    assert odd.shape == (4, 4) and (odd == 1.5).sum() == 1 and odd[1, 2] == 1.5


def test_scores_and_sky_resampling():
    s = np.zeros((5, 4, 8), np.float32)
    s[2, :, :4] = 1.0
    r = resample_scores(s, 4, 2)
    np.testing.assert_allclose(r[2], [[1, 1, 0, 0], [1, 1, 0, 0]])
    odd = resample_scores(np.full((5, 150, 240), 0.5, np.float32), 160, 100)  # non-integer shrink
    assert odd.shape == (5, 100, 160) and np.allclose(odd, 0.5)
    mono = np.ones((4, 8), np.float32)
    mono[:2] = 0.0
    mono[2, 0] = 0.0                                 # a quarter of one footprint: not sky
    assert sky_mask(mono, 4, 2, 0.5).tolist() == [[True] * 4, [False] * 4]


# --------------------------------------------------------------------------------------------
# The prior on label-grid arrays
# --------------------------------------------------------------------------------------------
def test_correct_labels_components_and_posterior():
    h, w = 10, 12
    scores = np.zeros((5, h, w), np.float32)
    height = np.full((h, w), np.nan, np.float32)
    # three trellis strips (trellis 0.8, trunk 0.6 second-best), separated by unscored columns
    for c0, top in ((0, 0.6), (4, 2.5), (8, None)):
        scores[TRELLIS - 1, :, c0:c0 + 2] = 0.8
        scores[TRUNK - 1, :, c0:c0 + 2] = 0.6
        if top is not None:
            height[:, c0:c0 + 2] = np.linspace(top, 0.0, h)[:, None]
    cfg = HeightPriorConfig()
    labels, raw, post, extras = correct_labels(scores, height, None, cfg)
    assert (raw[:, [0, 1, 4, 5, 8, 9]] == TRELLIS).all()
    assert (labels[:, 0:2] == TRUNK).all()       # tallest pixel 0.6 m < 0.8 m: demoted to trunk
    assert (labels[:, 4:6] == TRELLIS).all()     # reaches 2.5 m: kept (trunk also vetoed above 1 m)
    assert (labels[:, 8:10] == TRELLIS).all()    # no depth: abstains
    assert (labels[:, [2, 3, 6, 7, 10, 11]] == IGNORE).all()   # no prompt explains these
    assert extras["trellis_components"] == 3
    assert extras["demoted_components"] == 1 and extras["abstained_components"] == 1
    labelled = labels != IGNORE
    np.testing.assert_allclose(post[:, labelled].sum(axis=0), 1.0, rtol=1e-6)
    assert not post[:, ~labelled].any()
    np.testing.assert_array_equal(post.argmax(axis=0)[labelled], labels[labelled])
    assert post[TRELLIS, 0, 0] == 0.0            # the demoted class has no posterior mass

    off = correct_labels(scores, height, None, HeightPriorConfig(enabled=False))[0]
    np.testing.assert_array_equal(off, raw)


def test_correct_labels_pixel_bands_and_sky():
    scores = np.zeros((5, 1, 5), np.float32)
    scores[CANOPY - 1] = 0.9
    scores[GROUND - 1] = [0.5, 0.5, 0.5, 0.0, 0.5]
    height = np.array([[0.3, 0.75, np.nan, 0.2, 0.3]], np.float32)
    sky = np.array([[False, False, False, False, True]])
    labels, raw, post, _ = correct_labels(scores, height, sky, for_species("pear"))
    assert raw.tolist() == [[CANOPY, CANOPY, CANOPY, CANOPY, SKY]]
    # 0.3 m: canopy vetoed -> ground; 0.75 m: kept; unknown: kept; nothing left: ignore; sky last
    assert labels.tolist() == [[GROUND, CANOPY, CANOPY, IGNORE, SKY]]
    np.testing.assert_array_equal(post[:, 0, 4], [1, 0, 0, 0, 0, 0])
    apple = correct_labels(scores, np.full((1, 5), 0.65, np.float32), None, for_species("apple"))[0]
    assert (apple == CANOPY).all()               # apple canopy band starts at 0.6 m
    with pytest.raises(ValueError, match="species"):
        for_species("cherry")


# --------------------------------------------------------------------------------------------
# The prior on a constructed keyframe (real files, back-projection, min-pooling, sky)
# --------------------------------------------------------------------------------------------
W, H, F = 240, 150, 120.0
CAM = CameraCalibration("cam_2", W, H, np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), T_ROBOT_CAM)
WALL_Z = 6.0


def scene_depth() -> np.ndarray:
    """Level camera 1.2 m above flat ground, a vertical wall 6 m ahead."""
    v = np.arange(H)[:, None] + 0.5
    ray_y = (v - H / 2) / F
    with np.errstate(divide="ignore"):
        ground = np.where(ray_y > 0, 1.2 / ray_y, np.inf)
    return np.broadcast_to(np.minimum(ground, WALL_Z), (H, W)).astype(np.float32).copy()


def wall_row(height_m: float) -> int:
    """Image row where the wall is `height_m` above the ground."""
    return int(round((1.2 - height_m) / WALL_Z * F + H / 2 - 0.5))


def make_frame(tmp_path, depth: bool = True, mono: bool = True) -> CameraFrame:
    d = scene_depth()
    d[:, 176:192] = 0.0                              # a post without stereo depth
    paths = {"rgb": tmp_path / "rgb" / "1-000000000.jpg"}
    if depth:
        paths["depth"] = tmp_path / "depth" / "1-000000000.png"
        write_depth(paths["depth"], d, 0.001)
    if mono:
        inv = np.where(scene_depth() > 0, 1.0 / scene_depth(), 0.0)
        inv[:10] = 0.0                               # sky along the top rows
        paths["depth_anything"] = tmp_path / "depth_anything" / "1-000000000.png"
        write_mono_inverse_depth(paths["depth_anything"], inv)
    return CameraFrame(1_000_000_000, CAM, 0.001, paths)


def scene_scores() -> np.ndarray:
    s = np.zeros((5, H, W), np.float32)
    ground0 = wall_row(0.0)
    s[GROUND - 1, ground0:] = 0.8
    s[CANOPY - 1, :ground0] = 0.7                    # the wall reads as canopy ...
    s[CANOPY - 1, ground0 + 5:, 0:40] = 0.9          # ... and canopy spills onto the ground
    for c0, top in ((60, 0.6), (120, 3.0), (180, 0.6)):   # short post, tall post, post without depth
        r = wall_row(top)
        s[:, r:ground0, c0:c0 + 8] = 0.0
        s[TRELLIS - 1, r:ground0, c0:c0 + 8] = 0.8
        s[TRUNK - 1, r:ground0, c0:c0 + 8] = 0.6
    r0, r1 = wall_row(2.5), wall_row(1.5)            # a tall "trunk" with trellis second-best
    s[:, r0:r1, 210:218] = 0.0
    s[TRUNK - 1, r0:r1, 210:218] = 0.8
    s[TRELLIS - 1, r0:r1, 210:218] = 0.5
    return s


def lab(row: int, col: int) -> tuple[int, int]:
    """Image pixel -> label pixel at 120x75."""
    return row // 2, col // 2


def test_apply_height_prior_on_a_constructed_keyframe(tmp_path):
    cfg = for_species("pear", label_width=120, label_height=75)
    tracker = GroundPlaneTracker(cfg.plane, camera_up(CAM))
    t = apply_height_prior(scene_scores(), make_frame(tmp_path), tracker, cfg)
    assert t.labels.shape == t.raw_labels.shape == t.height_m.shape == (75, 120)
    assert t.posterior.shape == (6, 75, 120) and t.labels.dtype == np.uint8
    assert t.plane.status == "fitted"
    assert t.plane.camera_height_m == pytest.approx(1.2, abs=0.03)
    g0 = wall_row(0.0)
    assert t.height_m[lab(g0 + 30, 100)] == pytest.approx(0.0, abs=0.05)
    assert t.height_m[lab(wall_row(2.0), 100)] == pytest.approx(2.0, abs=0.1)

    spill = lab(g0 + 20, 20)
    assert t.raw_labels[spill] == CANOPY and t.labels[spill] == GROUND
    short = lab(wall_row(0.3), 64)
    assert t.raw_labels[short] == TRELLIS and t.labels[short] == TRUNK
    tall = lab(wall_row(1.5), 124)
    assert t.labels[tall] == TRELLIS
    nodepth = lab(wall_row(0.3), 184)
    assert np.isnan(t.height_m[nodepth]) and t.labels[nodepth] == TRELLIS
    high_trunk = lab(wall_row(2.0), 214)
    assert t.raw_labels[high_trunk] == TRUNK and t.labels[high_trunk] == TRELLIS
    low_wall = lab(wall_row(0.4), 100)               # canopy below 0.7 m, nothing else scored
    assert t.labels[low_wall] == IGNORE
    assert (t.labels[:5] == SKY).all() and (t.raw_labels[:5] == SKY).all()
    assert (t.posterior[SKY, :5] == 1).all()
    assert t.extras["demoted_components"] == 1 and t.extras["abstained_components"] == 1


def test_frame_without_depth_or_mono_falls_back(tmp_path):
    cfg = for_species("pear", label_width=120, label_height=75)
    tracker = GroundPlaneTracker(cfg.plane, camera_up(CAM))
    frame = make_frame(tmp_path / "a", depth=False)
    assert frame.depth_m is None and frame.stereo_points is None
    t = apply_height_prior(scene_scores(), frame, tracker, cfg)
    assert t.plane.status == "none" and t.extras["depth"] == "unavailable"
    assert np.isnan(t.height_m).all()
    np.testing.assert_array_equal(t.labels, t.raw_labels)   # the prior abstains
    # once a plane is known, a frame without depth reuses the median plane
    apply_height_prior(scene_scores(), make_frame(tmp_path / "b"), tracker, cfg)
    assert apply_height_prior(scene_scores(), frame, tracker, cfg).plane.status == "fallback"
    t = apply_height_prior(scene_scores(), make_frame(tmp_path / "c", mono=False), tracker, cfg)
    assert t.extras["sky"] == "unavailable" and not (t.labels == SKY).any()


def test_bad_scores_are_rejected(tmp_path):
    cfg = for_species("pear", label_width=120, label_height=75)
    frame = make_frame(tmp_path)
    tracker = GroundPlaneTracker(cfg.plane)
    with pytest.raises(ValueError, match=r"\(5, h, w\)"):
        apply_height_prior(np.zeros((6, 75, 120)), frame, tracker, cfg)
    with pytest.raises(ValueError, match="aspect"):
        apply_height_prior(np.zeros((5, 75, 75)), frame, tracker, cfg)
    with pytest.raises(ValueError, match="NaN"):
        apply_height_prior(np.full((5, 75, 120), np.nan), frame, tracker, cfg)


# --------------------------------------------------------------------------------------------
# Simulated orchards: every preset, generated once for this module (small and short)
# --------------------------------------------------------------------------------------------
PRESETS = ("apple_dormancy", "apple_flowering", "apple_harvesting",
           "pear_dormancy", "pear_flowering", "pear_harvesting")
# 110 frames reach the turn and the way back along the second alley, where the forward camera
# sees the rows (the first leg of a short route looks at the row ends and the headland). The label
# study runs on ground-truth poses and reads no LiDAR, so a 16-beam LiDAR (a quarter of the
# generator's time per frame goes to ray casting 64 beams) changes nothing it measures.
SIM = dict(frames=110, val_frames=2, seed=1, width=160, height=100)
SIM_OPTIONS = dict(lidar_beams=16)


@pytest.fixture(scope="module")
def orchards(tmp_path_factory):
    from arborsplat_ti.sim.generate import generate
    from arborsplat_ti.sim.options import SimOptions

    root = tmp_path_factory.mktemp("orchards")
    for preset in PRESETS:
        generate(preset, root / preset, progress=False, options=SimOptions(**SIM_OPTIONS), **SIM)
    return root


def _label(sequence, out, variant: str = "full") -> dict:
    """The label study (`arborsplat label`): keyframes on ground-truth poses, labelled and scored;
    returns the training traversal's block of labels.json."""
    from arborsplat_ti.config import RunConfig
    from arborsplat_ti.run import OnlineRun, RunOptions

    OnlineRun(sequence, out, RunConfig(), RunOptions(stages=("track", "label"), poses="ground-truth",
                                                     variant=variant)).run()
    return json.loads((out / "labels.json").read_text())["traversals"]["train"]


@pytest.fixture(scope="module")
def reports(orchards, tmp_path_factory):
    out = tmp_path_factory.mktemp("labels")
    return {p: (out / p, _label(orchards / p, out / p)) for p in PRESETS}


def _trunk_trellis_confusions(confusion) -> int:
    return confusion[TRUNK][TRELLIS] + confusion[TRELLIS][TRUNK]


@pytest.mark.parametrize("preset", PRESETS)
def test_height_prior_raises_miou_on_every_preset(reports, preset):
    _, r = reports[preset]
    print(f"{preset}: {r['keyframes']} keyframes, mIoU raw {r['miou_raw']:.3f} -> corrected "
          f"{r['miou_corrected']:.3f}; planes {r['plane_status']}")
    assert r["keyframes"] >= 8
    assert r["miou_corrected"] > r["miou_raw"] + 0.01
    # trunk read as trellis (and posts read as trunk) are component errors the prior undoes
    before = _trunk_trellis_confusions(r["confusion_raw"])
    after = _trunk_trellis_confusions(r["confusion_corrected"])
    assert after < 0.7 * before, (before, after)
    assert r["iou_corrected"]["trunk"] > r["iou_raw"]["trunk"]
    assert r["iou_corrected"]["trellis"] > r["iou_raw"]["trellis"]
    # the ground plane is found on most keyframes, at a plausible camera height
    st = r["plane_status"]
    assert st["fitted"] + st["refitted"] >= 0.8 * r["keyframes"] and st["none"] == 0
    heights = [f["camera_height_m"] for f in r["frames"]]
    assert all(1.0 < h < 1.4 for h in heights), heights


def test_label_files_match_the_report(orchards, reports):
    from arborsplat_ti.data.formats import read_labels, stamp_name
    from arborsplat_ti.data.reader import open_sequence
    from arborsplat_ti.evaluation.semantic import ConfusionMatrix
    from arborsplat_ti.evaluation.trajectory import read_tum
    from arborsplat_ti.imaging import resize_labels

    preset = "apple_harvesting"
    out, r = reports[preset]
    stamps, _ = read_tum(out / "trajectory_train.tum")
    assert [f["stamp"] for f in r["frames"]] == [stamp_name(int(s)) for s in stamps]
    frames = {f.stamp_ns: f for f in open_sequence(orchards / preset).train.inline_frames}
    cm = ConfusionMatrix()
    for stamp in stamps:
        lab = read_labels(out / "labels" / "train" / f"{stamp_name(int(stamp))}.png")
        assert lab.shape == (150, 240)
        cm.update(resize_labels(frames[int(stamp)].labels_gt, 240, 150), lab)
    assert cm.miou() == pytest.approx(r["miou_corrected"], abs=1e-6)
    assert sorted(p.name for p in (out / "labels" / "train").glob("*.png")) == sorted(
        f"{f['stamp']}.png" for f in r["frames"])
    assert {"miou_raw", "miou_corrected", "iou_raw", "iou_corrected"} <= set(r)


def test_no_height_prior_ablation_gives_raw_labels(orchards, tmp_path):
    r = _label(orchards / "pear_harvesting", tmp_path, variant="no-height-prior")
    assert r["miou_corrected"] == r["miou_raw"]
    assert r["confusion_corrected"] == r["confusion_raw"]


def test_missing_precomputed_scores_name_the_file(orchards, tmp_path):
    import shutil

    from arborsplat_ti.run import LabelWorkerError

    seq = tmp_path / "seq"
    shutil.copytree(orchards / "pear_dormancy", seq)
    victim = sorted((seq / "train/zed_multi/cam_2/segmenter").glob("*.npz"))[0]   # the first keyframe
    victim.unlink()
    with pytest.raises(LabelWorkerError, match=victim.name):
        _label(seq, tmp_path / "out")


def test_label_cli(orchards, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    res = subprocess.run([sys.executable, str(root / "tools/label.py"), str(orchards / "apple_dormancy"),
                          "--out", str(tmp_path / "out"), "--quiet"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    report = json.loads((tmp_path / "out/labels.json").read_text())["traversals"]["train"]
    assert f"mIoU raw {report['miou_raw']:.3f}, corrected {report['miou_corrected']:.3f}" in res.stdout
    assert len(list((tmp_path / "out/labels/train").glob("*.png"))) == report["keyframes"]
    env = {**os.environ, "ARBORSPLAT_SAM3_DIR": str(tmp_path / "no_weights")}
    bad = subprocess.run([sys.executable, str(root / "tools/label.py"), str(orchards / "apple_dormancy"),
                          "--out", str(tmp_path / "sam"), "--set", "segmenter=sam3", "--quiet"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2 and "does not exist" in bad.stderr and "ARBORSPLAT_SAM3_DIR" in bad.stderr
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert not (tmp_path / "sam").exists()          # checked before anything is written
