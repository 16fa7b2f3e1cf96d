"""The simulated orchard generator: layout, determinism, sensor agreement, stereo bleed, segmenter.

Small sequences (240x150, a few dozen frames) generated once per module into tmp folders.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from arborsplat_ti.classes import CANOPY, GROUND, IGNORE, SKY, TRELLIS, TRUNK
from arborsplat_ti.data import formats as F
from arborsplat_ti.data.calibration import Calibration
from arborsplat_ti.data.reader import open_sequence
from arborsplat_ti.sim.generate import SimWorld, generate
from arborsplat_ti.sim.layout import plan_layout
from arborsplat_ti.sim.options import SimOptions
from arborsplat_ti.sim.presets import PRESETS, get_preset
from arborsplat_ti.sim.segmenter import confusion, iou_per_class, miou, raw_labels
from arborsplat_ti.sim.stereo import bleed_counts, bleed_fraction
from arborsplat_ti.sim.terrain import Terrain
from arborsplat_ti.sim.trajectory import Trajectory, train_route, val_route

W, H = 240, 150
CAM = "zed_multi/cam_2"
ALLEY = 8.0  # first leg [m]: every frame of the short test sequences looks down a real alley


@pytest.fixture(scope="module")
def pear(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gen") / "pear_harvesting"
    generate("pear_harvesting", out, frames=60, val_frames=24, seed=3, width=W, height=H, progress=False,
             min_leg_m=ALLEY)
    return out


@pytest.fixture(scope="module")
def apple(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gen") / "apple_dormancy"
    generate("apple_dormancy", out, frames=40, val_frames=12, seed=5, width=W, height=H, progress=False,
             min_leg_m=ALLEY)
    return out


def _stamps(folder: Path, suffix: str) -> list[int]:
    return sorted(F.parse_stamp(p.stem) for p in folder.glob(f"*{suffix}"))


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------
def test_layout_and_contracts(pear):
    calib = Calibration.load(pear / "calibration.yaml")
    cam = calib.cameras["cam_2"]
    assert (cam.width, cam.height) == (W, H) and cam.baseline_m == pytest.approx(0.12)
    assert calib.depth_scale_m == pytest.approx(0.001)
    assert 1.0 <= cam.T_robot_cam[2, 3] <= 1.4 and 1.0 <= calib.T_robot_lidar[2, 3] <= 1.4
    info = F.read_yaml(pear / "sequence.yaml")
    assert info["simulated"] is True and info["complete"] is True
    assert (info["species"], info["stage"], info["preset"], info["seed"]) == ("pear", "harvesting", "pear_harvesting", 3)
    assert (pear / info["scene"]["file"]).is_file()
    for name, n in (("train", 60), ("val", 24)):
        base = pear / name
        assert info["traversals"][name]["frames"] == n
        cams = _stamps(base / CAM / "rgb", ".jpg")
        assert len(cams) == n
        for part, suffix in (("depth", ".png"), ("depth_gt", ".png"), ("labels", ".png"), ("depth_anything", ".png"),
                             ("segmenter", ".npz"), ("point_cloud", ".ply")):
            assert _stamps(base / CAM / part, suffix) == cams, part
        scans = _stamps(base / "ouster/points", ".ply")
        assert len(scans) == n and set(np.diff(scans)) == {100_000_000}
        assert all(s % 1_000_000_000 != 0 for s in scans[:3])
        assert scans[0] // 1_000_000_000 >= 1_700_000_000
        poses = _stamps(base / "fixposition/odometry/poses", ".csv")
        # a pose at every sweep start, at the end of the last sweep, and at every camera stamp
        assert set(scans) | set(cams) | {scans[-1] + 100_000_000} == set(poses)
        # camera frame j is exposed within sweep j, offset from the LiDAR stamps
        assert all(0 < c - s < 100_000_000 for s, c in zip(scans, cams))
    seq = open_sequence(pear, require_val=True)
    frame = seq.train.inline_frames[5]
    assert frame.rgb.shape == (H, W, 3)
    scores = frame.segmenter_scores
    assert scores.shape[0] == 5 and scores.shape[2] == W and scores.min() >= 0 and scores.max() <= 1
    scan = next(seq.train.scans())
    assert len(scan.points) > 10_000 and 0 <= scan.t.min() and scan.t.max() < 0.1


def test_deterministic(tmp_path):
    kw = dict(frames=6, val_frames=3, width=160, height=100, progress=False)
    generate("apple_flowering", tmp_path / "a", seed=11, **kw)
    generate("apple_flowering", tmp_path / "b", seed=11, jobs=2, **kw)   # worker processes: same bytes
    generate("apple_flowering", tmp_path / "c", seed=12, **kw)
    a, b, c = (_digest(tmp_path / x) for x in "abc")
    assert a == b
    # another seed: another orchard and other camera stamp jitter, the same layout of files
    folders = lambda d: sorted(str(Path(k).parent) for k in d)  # noqa: E731
    assert folders(a) == folders(c)
    rgb = lambda d: [v for k, v in sorted(d.items()) if "/rgb/" in k]  # noqa: E731
    assert not set(rgb(a)) & set(rgb(c))


def test_refuses_to_overwrite(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        generate("pear_dormancy", tmp_path / "x", frames=4, width=160, height=100, overwrite=True, progress=False)
    assert (tmp_path / "x" / "notes.txt").read_text() == "mine"
    # a route that cannot be laid out fails before anything is written
    for bad, match in ((SimOptions(alleys=1), "alleys"), (SimOptions(turn_radius_m=5.0), "turn radius")):
        with pytest.raises(ValueError, match=match):
            generate("pear_dormancy", tmp_path / "y", frames=4, width=160, height=100, progress=False, options=bad)
        assert not (tmp_path / "y").exists()


def test_route_turns_and_val_differs():
    preset = get_preset("apple_harvesting")
    lay = plan_layout(preset.species, 220)
    terrain = Terrain(lay, 0)
    tr = Trajectory(train_route(lay), terrain, 0)
    va = Trajectory(val_route(lay, 160, 10.0), terrain, 1)
    T = tr.poses(np.arange(220) * 0.1)
    V = va.poses(np.arange(160) * 0.1)
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    assert yaw[-1] - yaw[0] == pytest.approx(np.pi, abs=0.3)          # a left U-turn
    vyaw = np.unwrap(np.arctan2(V[:, 1, 0], V[:, 0, 0]))
    assert vyaw[-1] - vyaw[0] == pytest.approx(-np.pi, abs=0.3)       # the reverse (right) U-turn
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / 0.1
    assert 0.9 < speed.mean() < 1.1
    assert np.all(T[:, 2, 2] > np.cos(np.deg2rad(6)))                # small roll/pitch from the ground
    # the val path runs 0.3 m beside the train path (offset), never on it
    d = np.min(np.linalg.norm(V[:, None, :2, 3] - T[None, :, :2, 3], axis=2), axis=1)
    assert np.median(d) > 0.15
    # by default a short route stays in the first alley; with a 1 m first leg, 70 frames hold the turn
    pear = get_preset("pear_harvesting").species
    for min_leg, turn in ((8.0, 0.0), (1.0, np.pi)):
        lay = plan_layout(pear, 70, min_leg)
        T = Trajectory(train_route(lay), Terrain(lay, 0), 0).poses(np.arange(71) * 0.1)
        yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
        assert yaw[-1] - yaw[0] == pytest.approx(turn, abs=0.3)
        assert np.all(T[:, 0, 3] <= lay.turn_x + lay.turn_radius_m + 0.2)  # never beyond the headland


def test_a_serpentine_route_drives_every_alley_between_the_rows():
    pear = get_preset("pear_harvesting").species
    frames = 1200                                   # 120 m over four alleys
    lay = plan_layout(pear, frames, alleys=4)
    assert len(lay.rows_y) == 7 and len(lay.alley_y) == 4
    T = Trajectory(train_route(lay), Terrain(lay, 0), 0).poses(np.arange(frames + 1) * 0.1)
    x, y = T[:, 0, 3], T[:, 1, 3]
    step = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1)
    assert 0.9 < step.mean() / 0.1 < 1.1 and step.max() < 0.13          # no jump where segments join
    # inside the rows the robot is in an alley, never on a row line, and visits the alleys in order
    in_rows = (x > lay.x_start) & (x < lay.x_end)
    alley = np.argmin(np.abs(y[:, None] - np.asarray(lay.alley_y)[None]), axis=1)
    assert np.all(np.abs(y[in_rows] - np.asarray(lay.alley_y)[alley[in_rows]]) < 0.3)
    visits = alley[in_rows][np.r_[True, np.diff(alley[in_rows]) != 0]]
    assert visits.tolist() == [0, 1, 2, 3]
    # it turns around the row ends at both ends: left at the far end, right at the start, left again
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    assert yaw[-1] - yaw[0] == pytest.approx(np.pi, abs=0.3) and yaw.min() > -0.3 and yaw.max() < np.pi + 0.3
    west, east = lay.route_x_range
    assert x.min() == pytest.approx(west, abs=0.2) and x.max() == pytest.approx(east, abs=0.2)
    assert lay.hedge[0] < west and east < lay.hedge[1]
    # the middle alleys are driven along the whole row, the last as far as the first leg
    assert x[-1] == pytest.approx(0.0, abs=1.0)
    # a generated serpentine: six rows of trees, the route turning around the rows' start
    world = SimWorld.lidar_only("pear_dormancy", 100, 2, options=SimOptions(alleys=3))
    assert sorted(set(world.orchard.truth.tree_row)) == list(range(6))
    assert world.layout.route_x_range[0] < world.layout.x_start


def test_default_options_are_the_presets():
    preset = get_preset("pear_harvesting")
    assert SimOptions().changed() == {} and SimOptions().apply(preset) is preset
    opts = SimOptions(row_spacing_m=3.0, crown="ellipsoid", crown_roughness_m=0.1)
    assert opts.changed() == {"row_spacing_m": 3.0, "crown": "ellipsoid", "crown_roughness_m": 0.1}
    changed = opts.apply(preset).species
    assert (changed.row_spacing_m, changed.crown, changed.crown_roughness_m) == (3.0, "ellipsoid", 0.1)
    with pytest.raises(ValueError, match="crown"):
        SimOptions(crown="cone")


def test_lidar_beams_and_vertical_fov_options():
    world = SimWorld.lidar_only("pear_dormancy", 4, 2, options=SimOptions(lidar_beams=16, lidar_elevation_deg=(15.0, -15.0)))
    p = world.scan(0, 1).points.astype(np.float64)
    # points are in the sensor frame at their firing time: each lies on its beam's elevation
    elevation = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    beams = np.unique(np.round(elevation, 2))
    assert len(beams) <= 16 and beams.min() >= -15.01 and beams.max() <= 15.01
    assert np.all(np.diff(beams) > 1.9)  # 30 deg over 15 gaps


def test_speed_turn_radius_and_row_spacing_options():
    pear = get_preset("pear_harvesting").species
    opts = SimOptions(row_spacing_m=3.0, speed_mps=2.0, turn_radius_m=0.8)
    lay = plan_layout(opts.apply(get_preset("pear_harvesting")).species, 120, speed_mps=2.0, turn_radius_m=0.8)
    assert np.allclose(np.diff(lay.rows_y), 3.0) and lay.turn_radius_m == 0.8
    T = Trajectory(train_route(lay), Terrain(lay, 0), 0, lay.speed_mps).poses(np.arange(121) * 0.1)
    step = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1)
    assert 1.9 < step.mean() / 0.1 < 2.1 and step.max() < 0.25   # 2 m/s, no jump where the arcs join
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    assert yaw[-1] - yaw[0] == pytest.approx(np.pi, abs=0.3)
    # the arcs turn at speed / radius (2.5 rad/s), between them a straight across to alley B
    assert np.max(np.abs(np.diff(yaw))) / 0.1 == pytest.approx(2.0 / 0.8, rel=0.2)
    assert T[-1, 1, 3] == pytest.approx(lay.alley_y[1], abs=0.15)
    with pytest.raises(ValueError, match="turn radius"):
        plan_layout(pear, 120, turn_radius_m=0.6 * pear.row_spacing_m)


def test_ellipsoid_crowns_replace_branches_and_keep_the_trees():
    from arborsplat_ti.sim.scene import build_orchard
    preset = get_preset("apple_dormancy")
    lay = plan_layout(preset.species, 20)
    branches = build_orchard(preset, lay, 0)
    blobs = build_orchard(SimOptions(crown="ellipsoid", crown_roughness_m=0.1).apply(preset), lay, 0)
    assert blobs.mesh.num_triangles < branches.mesh.num_triangles
    np.testing.assert_array_equal(blobs.truth.tree_base, branches.truth.tree_base)
    np.testing.assert_array_equal(blobs.truth.tree_trunk_height, branches.truth.tree_trunk_height)


def _world_points_of_pixels(depth, K, T_wc):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    pc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
    return v, u, pc @ np.ascontiguousarray(T_wc[:3, :3].T) + T_wc[:3, 3]


def test_lidar_projects_onto_camera_depth(pear):
    seq = open_sequence(pear)
    calib = seq.calibration
    cam = calib.cameras["cam_2"]
    trav = seq.train
    scans = trav.scan_files
    frames = trav.inline_frames
    good, n_all, err_deskew, err_naive = 0, 0, [], []
    for j in (10, 25, 40, 55):
        stamp, path = scans[j]
        scan = trav.load_scan(stamp, path)
        T_wl = trav.gt_pose_at(stamp + np.round(scan.t.astype(np.float64) * 1e9).astype(np.int64)) @ calib.T_robot_lidar
        pw = np.einsum("nij,nj->ni", T_wl[:, :3, :3], scan.points.astype(np.float64)) + T_wl[:, :3, 3]
        T0 = trav.gt_pose_at(stamp) @ calib.T_robot_lidar
        pw_naive = scan.points.astype(np.float64) @ np.ascontiguousarray(T0[:3, :3].T) + T0[:3, 3]
        f = frames[j]
        T_cw = np.linalg.inv(trav.gt_pose_at(f.stamp_ns) @ cam.T_robot_cam)
        depth = f.depth_gt_m
        for pts, errs in ((pw, err_deskew), (pw_naive, err_naive)):
            pc = pts @ np.ascontiguousarray(T_cw[:3, :3].T) + T_cw[:3, 3]
            z = pc[:, 2]
            ok = (z > 0.5) & (z < 12.0)
            # continuous pixel-centre coordinates; the GT depth is interpolated bilinearly where its
            # four neighbours lie on one smooth surface (the ground changes depth a lot per pixel)
            x = pc[ok, 0] / z[ok] * cam.K[0, 0] + cam.K[0, 2] - 0.5
            y = pc[ok, 1] / z[ok] * cam.K[1, 1] + cam.K[1, 2] - 0.5
            zz = z[ok]
            j0, i0 = np.floor(x).astype(int), np.floor(y).astype(int)
            inside = (j0 >= 0) & (j0 < W - 1) & (i0 >= 0) & (i0 < H - 1)
            j0, i0, ax, ay, zz = j0[inside], i0[inside], (x - np.floor(x))[inside], (y - np.floor(y))[inside], zz[inside]
            q = np.stack([depth[i0, j0], depth[i0, j0 + 1], depth[i0 + 1, j0], depth[i0 + 1, j0 + 1]])
            smooth = (q.min(0) > 0) & (q.max(0) < 1.1 * q.min(0))
            d = ((1 - ay) * ((1 - ax) * q[0] + ax * q[1]) + ay * ((1 - ax) * q[2] + ax * q[3]))[smooth]
            e = np.abs(zz[smooth] - d)
            errs.append(e)
            if errs is err_deskew:
                good += int((e < 0.05).sum())
                n_all += len(e)
    e_deskew = np.concatenate(err_deskew)
    e_naive = np.concatenate(err_naive)
    assert n_all > 2000
    assert good / n_all > 0.8, f"only {good / n_all:.2f} of LiDAR points agree with the GT depth within 5 cm"
    assert np.median(e_deskew) < 0.025
    # points must be de-skewed with their own time: ignoring `t` is measurably worse
    assert np.mean(e_naive < 0.05) < np.mean(e_deskew < 0.05) - 0.02


def test_stereo_bleeds_at_thin_structures(pear, apple):
    counts = np.zeros(3, np.int64)
    ground_err = []
    for root in (pear, apple):
        for f in open_sequence(root).train.inline_frames[::3]:
            stereo, gt, lab = f.depth_m, f.depth_gt_m, f.labels_gt
            counts += bleed_counts(stereo, gt, lab)
            g = (lab == GROUND) & (stereo > 0) & (gt > 0) & (gt < 8)
            ground_err.append(np.abs(stereo[g] - gt[g]) / gt[g])
    assert counts[0] > 500 and counts[1] > 0.4 * counts[0]
    frac = bleed_fraction(tuple(counts))
    assert 0.03 < frac < 0.6, f"bleed fraction {frac:.3f}"
    assert np.median(np.concatenate(ground_err)) < 0.03   # where the texture is good, stereo is right


def test_mono_depth_zero_exactly_at_sky(pear):
    for f in open_sequence(pear).val.inline_frames[::4]:
        mono, lab, gt = f.mono_inv_depth, f.labels_gt, f.depth_gt_m
        assert np.array_equal(mono == 0, lab == SKY)
        assert np.array_equal(gt == 0, lab == SKY)
        near, far = (gt > 0) & (gt < 3), (gt > 8)
        if near.any() and far.any():
            assert np.median(mono[near]) > np.median(mono[far])  # inverse depth: larger = nearer


def _raw_and_height(root: Path, trav_name: str):
    """Per frame: GT labels, raw segmenter labels, upsampled scores, pixel height above ground."""
    seq = open_sequence(root)
    cam = seq.calibration.cameras["cam_2"]
    z = np.load(root / "scene.npz")
    ground = RegularGridInterpolator((z["ground_y"], z["ground_x"]), z["ground_z"], bounds_error=False, fill_value=None)
    trav = seq.traversals[trav_name]
    for f in trav.inline_frames:
        scores, mono = f.segmenter_scores, f.mono_inv_depth
        up = np.stack([cv2.resize(s, (W, H), interpolation=cv2.INTER_LINEAR) for s in scores])
        T_wc = trav.gt_pose_at(f.stamp_ns) @ cam.T_robot_cam
        height = np.full((H, W), np.nan)
        v, u, pw = _world_points_of_pixels(f.depth_gt_m, cam.K, T_wc)
        height[v, u] = pw[:, 2] - ground(np.stack([pw[:, 1], pw[:, 0]], 1))
        yield f.labels_gt, raw_labels(scores, mono), up, mono, height


@pytest.mark.parametrize("which", ["pear", "apple"])
def test_segmenter_raw_miou_band_and_fixable_errors(which, request):
    root = request.getfixturevalue(which)
    info = F.read_yaml(root / "sequence.yaml")
    bands = info["height_bands_m"]
    raw_conf = np.zeros((6, 7), np.int64)
    veto_conf = np.zeros((6, 7), np.int64)
    high_trunk = low_canopy = unexplained = 0
    for name in ("train", "val"):
        for gt, raw, up, mono, h in _raw_and_height(root, name):
            raw_conf += confusion(gt, raw)
            known = np.isfinite(h)
            high_trunk += int(((raw == TRUNK) & known & (h > bands["trunk_max"])).sum())
            low_canopy += int(((raw == CANOPY) & known & (h < bands["canopy_min"])).sum())
            unexplained += int((raw == IGNORE).sum())
            # an oracle height prior (true heights): canopy below its band and trunk above its
            # ceiling are vetoed, the pixel takes its best remaining class
            s = up.copy()
            s[1][known & (h < bands["canopy_min"])] = -1
            s[2][known & (h > bands["trunk_max"])] = -1
            lab = (np.argmax(s, 0) + 1).astype(np.uint8)
            lab[up.max(0) < 1e-3] = IGNORE
            lab[mono <= 0] = SKY
            veto_conf += confusion(gt, lab)
    m = miou(raw_conf)
    assert 0.50 <= m <= 0.80, f"raw segmenter mIoU {m:.3f} outside [0.50, 0.80]"
    assert m == pytest.approx(info["statistics"]["segmenter_raw_miou"], abs=1e-6)
    iou = iou_per_class(raw_conf)
    assert iou[SKY] > 0.95 and iou[TRUNK] < 0.8 and iou[TRELLIS] < 0.8   # thin classes carry the errors
    assert high_trunk > 0 and low_canopy > 0 and unexplained > 0
    assert miou(veto_conf) > m + 0.005, "a height prior should fix part of the segmenter's errors"


def test_scene_heights_match_the_paper_bands(pear, apple):
    for root in (pear, apple):
        info = F.read_yaml(root / "sequence.yaml")
        sp = PRESETS[info["preset"]].species
        z = np.load(root / "scene.npz")
        assert np.all(z["tree_trunk_height"] < sp.trunk_max_m)
        assert np.all(z["tree_trunk_height"] >= sp.canopy_min_m - 1e-9)
        assert np.all(z["post_height"] > 2.5) and np.all(z["post_height"] > z["tree_trunk_height"].max() + 1.5)
        # posts stand 8-12 m apart along each row (shorter rows: one span) and at both row ends
        for row in np.unique(z["post_row"]):
            x = np.sort(z["post_base"][z["post_row"] == row, 0])
            trees = z["tree_base"][z["tree_row"] == row, 0]
            assert x[0] < trees.min() and x[-1] > trees.max()
            assert np.all(np.diff(x) < 12.5)
        # GT pixels: canopy never below its band, trunk never above its ceiling
        for gt, _, _, _, h in _raw_and_height(root, "train"):
            c = (gt == CANOPY) & np.isfinite(h)
            t = (gt == TRUNK) & np.isfinite(h)
            assert np.sum(h[c] < sp.canopy_min_m - 0.06) <= 0.002 * max(1, c.sum())
            assert np.sum(h[t] > sp.trunk_max_m + 0.06) <= 0.002 * max(1, t.sum())
            assert not np.any((gt == IGNORE) & ~np.isfinite(h))   # outside-the-orchard pixels have depth


def test_ground_truth_inventory_tables(pear):
    """ground_truth/*.csv hold scene.npz's trees and posts, and every fruit where the labels see it."""
    from arborsplat_ti.classes import FRUIT
    from arborsplat_ti.data.inventory_files import read_inventory

    gt = read_inventory(pear / "ground_truth")
    z = np.load(pear / "scene.npz")
    trees, posts, fruit = gt["trees"], gt["posts"], gt["fruit"]
    sp = get_preset("pear_harvesting").species
    np.testing.assert_allclose(np.column_stack([trees["trunk_x"], trees["trunk_y"], trees["trunk_z"]]),
                               z["tree_base"], atol=1e-4)
    np.testing.assert_allclose(trees["tree_height_m"], z["tree_height"], atol=1e-4)
    np.testing.assert_allclose(posts["height_m"], z["post_height"], atol=1e-4)
    assert ((trees["trunk_diameter_m"] > 2 * sp.trunk_radius_m * 0.75)
            & (trees["trunk_diameter_m"] < 2 * sp.trunk_radius_m * 1.2)).all()
    assert (trees["canopy_volume_m3"] > 0.2).all() and (trees["canopy_volume_m3"] < 10).all()
    hanging = fruit["fallen"] == 0
    assert trees["fruit_count"].sum() == hanging.sum() > 0 and (fruit["fallen"] == 1).any()
    assert ((fruit["diameter_m"] > 1.6 * sp.fruit_radius_m) & (fruit["diameter_m"] < 2.4 * sp.fruit_radius_m)).all()
    tid = fruit["tree_id"]
    above = fruit["z"] - trees["trunk_z"][tid]
    assert (above[hanging] > sp.canopy_min_m).all() and (above[~hanging] < 0.15).all()
    # a hanging fruit whose front surface the ground-truth depth sees at its centre's pixel is mostly labelled
    # fruit there (the rest: a leaf touching it; fruit covers 0.6 % of the pixels, so a misplaced table scores ~0)
    seq = open_sequence(pear)
    cam = seq.calibration.cameras["cam_2"]
    trav = seq.traversals["train"]
    centres = np.column_stack([fruit["x"], fruit["y"], fruit["z"]])[hanging]
    front = 0.5 * fruit["diameter_m"][hanging]
    hits = fruit_pixels = 0
    for f in trav.inline_frames[::6]:
        T_cw = np.linalg.inv(trav.gt_pose_at(f.stamp_ns) @ cam.T_robot_cam)
        pc = centres @ T_cw[:3, :3].T + T_cw[:3, 3]
        ok = pc[:, 2] > 0.3
        u = np.floor(pc[ok, 0] / pc[ok, 2] * cam.K[0, 0] + cam.K[0, 2]).astype(int)
        v = np.floor(pc[ok, 1] / pc[ok, 2] * cam.K[1, 1] + cam.K[1, 2]).astype(int)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        depth, labels = f.depth_gt_m, f.labels_gt
        d = depth[v[inside], u[inside]]
        seen = np.abs(d - (pc[ok, 2][inside] - front[ok][inside])) < 0.03
        hits += int(seen.sum())
        fruit_pixels += int((labels[v[inside], u[inside]][seen] == FRUIT).sum())
    assert hits >= 20 and fruit_pixels >= 0.7 * hits
