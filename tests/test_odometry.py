"""LiDAR odometry (KISS-ICP / VGICP backends, "auto" settings, degeneracy), keyframe selection and tracking.

Two kinds of data: a synthetic point scene swept by a rotating LiDAR with per-point times
(exact ground truth, checks the time and frame conventions and the bad-input paths in seconds),
and short sequences from the orchard simulator (the accuracy targets of the issue)."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from scipy.linalg import expm, logm
from kiss_icp.voxelization import voxel_down_sample
from scipy.spatial.transform import Rotation

from arborsplat_ti.geometry import invert, rotation_angle
from arborsplat_ti.keyframes import KeyframeSelector
from arborsplat_ti.odometry import (LidarOdometry, OdometryConfig, predict_motion, se3_exp, se3_log, se3_power,
                                    voxel_for_points, voxel_representatives)

PERIOD_S = 0.1
START_NS = 1_700_000_000_000_000_000


# --------------------------------------------------------------------------------------------
# Synthetic sweeps
# --------------------------------------------------------------------------------------------
def synthetic_scene(rng) -> np.ndarray:
    """World points: a bumpy ground and scattered vertical cylinders (trunks, posts)."""
    g = rng.uniform(-30, 30, size=(30000, 2))
    parts = [np.c_[g, 0.05 * np.sin(1.3 * g[:, 0]) * np.cos(0.7 * g[:, 1])]]
    for _ in range(90):
        c, r, h = rng.uniform(-28, 28, 2), rng.uniform(0.05, 0.4), rng.uniform(0.5, 3.0)
        a, z = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, h, 300)
        parts.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), z])
    return np.concatenate(parts)


def robot_pose(t: float) -> np.ndarray:
    """Ground truth T_world_robot: a left curve at 1.5 m/s and 0.3 rad/s."""
    T = np.eye(4)
    yaw = 0.3 * t
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = [5.0 * np.sin(yaw), 5.0 * (1 - np.cos(yaw)), 0.0]
    return T


T_ROBOT_LIDAR = np.eye(4)
T_ROBOT_LIDAR[:3, :3] = Rotation.from_euler("xyz", [2, -8, 90], degrees=True).as_matrix()
T_ROBOT_LIDAR[:3, 3] = [0.4, 0.1, 1.2]


def synthetic_sweeps(n: int, seed: int = 0, pose=None):
    """(stamp_ns, points in the LiDAR frame at their own time, per-point t) for n sweeps along
    `pose` (t [s] -> T_world_robot; default robot_pose)."""
    pose = pose or robot_pose
    rng = np.random.default_rng(seed)
    world = synthetic_scene(rng)
    out = []
    for k in range(n):
        t0 = k * PERIOD_S
        T0 = pose(t0) @ T_ROBOT_LIDAR
        local = (world - T0[:3, 3]) @ T0[:3, :3]
        r = np.linalg.norm(local, axis=1)
        sel = (r > 1.0) & (r < 30.0) & (rng.random(len(world)) < 0.5)
        # Azimuth decides when the beam sees a point; 256 time bins per sweep (< 0.3 mm of motion).
        az = np.mod(np.arctan2(local[sel, 1], local[sel, 0]), 2 * np.pi)
        bins = np.minimum((az / (2 * np.pi) * 256).astype(int), 255)
        t_bin = (np.arange(256) + 0.5) / 256 * PERIOD_S
        T = np.array([pose(t0 + tb) @ T_ROBOT_LIDAR for tb in t_bin])[bins]  # (N, 4, 4)
        pts = np.einsum("nji,nj->ni", T[:, :3, :3], world[sel] - T[:, :3, 3])  # R^T (p - o)
        out.append((START_NS + int(round(t0 * 1e9)), pts.astype(np.float32), t_bin[bins].astype(np.float32)))
    return out


def gt_relative(stamps_ns, pose=None) -> np.ndarray:
    """Ground truth at the stamps, in the estimate's world: the robot frame at the first pose."""
    T = np.array([(pose or robot_pose)((s - START_NS) / 1e9) for s in stamps_ns])
    return invert(T[0]) @ T


@pytest.fixture(scope="module")
def sweeps():
    return synthetic_sweeps(24)


# The synthetic scene is sparse (57k scattered points over 60 m): "auto" keeps its 3000 ICP points
# at 0.67 m voxels, too coarse for the millimetre checks below, so they fix the voxel; and its
# scattered points give VGICP's neighbour covariances little surface, so the checks of time,
# frames and bad input run on KISS-ICP (the backends test below runs both).
SCENE_CONFIG = OdometryConfig(backend="kiss", voxel_size=0.3)


def run(sweeps, config=None, edit=None):
    odo = LidarOdometry(config or SCENE_CONFIG, T_ROBOT_LIDAR)
    for k, (stamp, pts, t) in enumerate(sweeps):
        if edit is not None:
            pts, t = edit(k, pts, t)
        odo.register(stamp, pts, t)
    return odo


# --------------------------------------------------------------------------------------------
# Conventions
# --------------------------------------------------------------------------------------------
def test_se3_power_matches_the_matrix_exponential():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    for f in (0.0, 0.5, 0.999, 2.0, -1.0):
        np.testing.assert_allclose(se3_power(T, f), expm(f * logm(T)).real, atol=1e-12)
    small = np.eye(4)
    small[:3, :3] = Rotation.from_rotvec([1e-8, 0, 0]).as_matrix()
    small[:3, 3] = [0.1, 0, 0]
    np.testing.assert_allclose(se3_power(small, 0.5)[:3, 3], [0.05, 0, 0], atol=1e-12)


def test_pose_stamps_are_the_sweep_ends_and_poses_follow_ground_truth(sweeps):
    odo = run(sweeps)
    assert [p.status for p in odo.track] == ["registered"] * len(sweeps)
    # KISS-ICP deskews to the latest point: each pose belongs to scan stamp + max(t), exactly.
    expected = [s + int(round(float(t.max()) * 1e9)) for s, _, t in sweeps]
    assert odo.stamps_ns.tolist() == expected
    np.testing.assert_allclose(odo.T_world_robot[0], np.eye(4), atol=1e-12)  # world = first robot pose
    gt = gt_relative(odo.stamps_ns)
    err = np.linalg.norm(odo.T_world_robot[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err.max() < 0.01, err
    rot = [rotation_angle(a[:3, :3].T @ b[:3, :3]) for a, b in zip(odo.T_world_robot, gt)]
    assert np.degrees(max(rot)) < 0.2


def test_deskewing_beats_no_deskewing_on_a_fast_curve(sweeps):
    def final_error(odo):
        gt = gt_relative(odo.stamps_ns)
        return np.linalg.norm(odo.T_world_robot[-1, :3, 3] - gt[-1, :3, 3])
    assert final_error(run(sweeps)) < 0.5 * final_error(run(sweeps, OdometryConfig(backend="kiss", voxel_size=0.3, deskew=False)))


def test_poses_at_interpolates_between_scan_poses_and_never_extrapolates(sweeps):
    odo = run(sweeps[:6])
    stamps, poses = odo.stamps_ns, odo.T_world_robot
    np.testing.assert_allclose(odo.poses_at(stamps), poses, atol=1e-12)
    mid = (stamps[2] + stamps[3]) // 2
    T = odo.poses_at(mid)
    np.testing.assert_allclose(T[:3, 3], (poses[2, :3, 3] + poses[3, :3, 3]) / 2, atol=1e-6)
    half = rotation_angle(poses[2, :3, :3].T @ T[:3, :3])
    assert half == pytest.approx(rotation_angle(poses[2, :3, :3].T @ poses[3, :3, :3]) / 2, rel=1e-4)
    assert odo.covers(mid) and not odo.covers(stamps[0] - 1) and not odo.covers(stamps[-1] + 1)
    with pytest.raises(ValueError, match="never extrapolated"):
        odo.poses_at(stamps[-1] + 1)
    with pytest.raises(ValueError, match="never extrapolated"):
        odo.poses_at([stamps[0] - 1, mid])


# --------------------------------------------------------------------------------------------
# Bad inputs
# --------------------------------------------------------------------------------------------
def test_empty_scan_keeps_constant_velocity_and_tracking_continues(sweeps, caplog):
    with caplog.at_level(logging.WARNING):
        odo = run(sweeps, edit=lambda k, p, t: (p[:0], t[:0]) if k == 10 else (p, t))
    assert odo.track[10].status == "predicted" and odo.track[10].n_points == 0
    assert "0 usable points (min_points=100): pose predicted" in caplog.text
    assert odo.events == [(sweeps[10][0], "0 usable points (min_points=100): pose predicted")]
    assert len(odo.track) == len(sweeps)
    gt = gt_relative(odo.stamps_ns)
    err = np.linalg.norm(odo.T_world_robot[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err.max() < 0.02, err


def test_nan_points_are_dropped_with_a_warning(sweeps, caplog):
    def poison(k, p, t):
        p = p.copy()
        t = t.copy()
        p[::50, 1] = np.nan
        t[1::70] = np.inf
        return p, t
    with caplog.at_level(logging.WARNING):
        odo = run(sweeps[:8], edit=poison)
    assert "non-finite points" in caplog.text
    assert all(p.status == "registered" for p in odo.track)
    gt = gt_relative(odo.stamps_ns)
    assert np.abs(odo.T_world_robot[:, :3, 3] - gt[:, :3, 3]).max() < 0.01


def test_bad_scan_raises_when_asked_and_bad_shapes_always_raise(sweeps):
    odo = LidarOdometry(OdometryConfig(bad_scan="raise"), T_ROBOT_LIDAR)
    stamp, pts, t = sweeps[0]
    with pytest.raises(ValueError, match="usable points"):
        odo.register(stamp, pts[:10], t[:10])
    with pytest.raises(ValueError, match=r"must be \(N, 3\)"):
        odo.register(stamp, pts[:, :2], t)
    with pytest.raises(ValueError, match="point times"):
        odo.register(stamp, pts, t[:-1])
    odo.register(stamp, pts, t)
    with pytest.raises(ValueError, match="time order"):
        odo.register(stamp, pts, t)
    with pytest.raises(ValueError, match="bad_scan"):
        OdometryConfig(bad_scan="ignore")
    with pytest.raises(ValueError, match="unknown odometry settings"):
        OdometryConfig.from_dict({"voxel": 0.2})


def test_empty_first_scan_is_skipped_and_the_next_one_anchors_the_world(sweeps, caplog):
    with caplog.at_level(logging.WARNING):
        odo = run(sweeps[:5], edit=lambda k, p, t: (p[:0], t[:0]) if k == 0 else (p, t))
    assert "no earlier pose to predict from" in caplog.text
    assert odo.summary()["skipped"] == 1 and odo.events[0][0] == sweeps[0][0]
    assert len(odo.track) == 4 and odo.track[0].scan_stamp_ns == sweeps[1][0]
    np.testing.assert_allclose(odo.T_world_robot[0], np.eye(4), atol=1e-12)


def test_scans_without_time_spread_are_registered_without_deskewing(sweeps, caplog):
    # KISS-ICP divides by the spread of the per-point times (and aborts the process on NaN).
    with caplog.at_level(logging.WARNING):
        odo = run(sweeps[:5], edit=lambda k, p, t: (p, np.zeros_like(t)))
    assert "not deskewed" in caplog.text
    assert odo.stamps_ns.tolist() == [s for s, _, _ in sweeps[:5]]  # no time spread: the stamp itself
    odo = run(sweeps[:5], edit=lambda k, p, t: (p, None))
    assert len(odo.track) == 5


# --------------------------------------------------------------------------------------------
# Settings from the data, backends, degeneracy
# --------------------------------------------------------------------------------------------
def test_auto_settings_follow_the_first_scan_and_explicit_values_win(sweeps):
    odo = run(sweeps[:3], OdometryConfig())           # every range and voxel setting "auto" by default
    pts = sweeps[0][1].astype(np.float64)
    r = np.linalg.norm(pts, axis=1)
    s = odo.settings
    assert s.max_range == pytest.approx(np.percentile(r, 95)) and s.min_range == 1.0
    # the voxel leaves about auto_icp_points points of the range-filtered first scan in the ICP cloud
    icp = len(voxel_down_sample(pts[(r > 1.0) & (r < s.max_range)], 1.5 * s.voxel_size))
    assert abs(icp - s.auto_icp_points) < 0.03 * s.auto_icp_points
    # the same scene at room scale (a tenth): range, voxel and min range scale with it
    small = run([(st, p * 0.1, t) for st, p, t in sweeps[:3]], OdometryConfig())
    assert small.settings.max_range == pytest.approx(0.1 * s.max_range, rel=1e-6)
    assert small.settings.voxel_size == pytest.approx(0.1 * s.voxel_size, rel=2e-3)
    assert small.settings.min_range == pytest.approx(0.1 * small.settings.max_range)
    fixed = run(sweeps[:3], OdometryConfig(max_range=20.0, voxel_size=0.4))
    assert (fixed.settings.max_range, fixed.settings.voxel_size, fixed.config.max_range) == (20.0, 0.4, 20.0)
    summary = odo.summary()
    assert summary["max_range_m"] == s.max_range and summary["voxel_size_m"] == s.voxel_size
    assert summary["scans"] == 3
    with pytest.raises(ValueError, match="max_range"):
        OdometryConfig(max_range="far")
    with pytest.raises(ValueError, match="backend"):
        OdometryConfig(backend="ndt")
    with pytest.raises(ValueError, match="motion_prior"):
        OdometryConfig(motion_prior="imu")
    with pytest.raises(ValueError, match="acceleration_gain"):
        OdometryConfig(acceleration_gain=1.5)
    with pytest.raises(ValueError, match="acceleration_window"):
        OdometryConfig(acceleration_window=1)
    with pytest.raises(ValueError, match="redeskew_passes"):
        OdometryConfig(redeskew_passes=0)


def test_voxel_for_points_finds_the_spacing_of_a_grid():
    """A 100 x 100 grid of 1 cm spacing keeps 2500 points at 2 cm cells: ICP voxel 1.5 x 1.33 cm."""
    g = np.stack(np.meshgrid(np.arange(100), np.arange(100)), -1).reshape(-1, 2) * 0.01 + 0.005
    grid = np.c_[g, np.zeros(len(g))]
    v = voxel_for_points(grid, 2500)
    assert len(voxel_down_sample(grid, 1.5 * v)) <= 2500 < len(voxel_down_sample(grid, 1.5 * v * 0.99))
    assert 0.0125 < v <= 0.0134


def _twist_motion(xi_per_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, int]:
    return se3_exp(np.asarray(xi_per_s) * dt_s), int(round(dt_s * 1e9))


def test_constant_acceleration_extrapolates_a_steadily_changing_twist():
    """Twist rates 1.0, 1.2 (per s, mean over each 0.1 s interval): the next interval's mean rate
    is 1.4 at constant acceleration, 1.2 at constant velocity; the sweep (its last 0.05 s) 1.45."""
    unit = np.array([1.0, 0.1, 0.0, 0.0, 0.0, 0.3])
    motions = [_twist_motion(1.0 * unit, 0.1), _twist_motion(1.2 * unit, 0.1)]
    nxt, sweep = predict_motion(motions, 0.1, 0.05, acceleration_gain=1.0)
    np.testing.assert_allclose(se3_log(nxt), 1.4 * unit * 0.1, atol=1e-12)
    np.testing.assert_allclose(se3_log(sweep), 1.45 * unit * 0.05, atol=1e-12)
    cv, cv_sweep = predict_motion(motions, 0.1, 0.05)
    np.testing.assert_allclose(se3_log(cv), 1.2 * unit * 0.1, atol=1e-12)
    np.testing.assert_allclose(se3_log(cv_sweep), 1.2 * unit * 0.05, atol=1e-12)
    # one interval known: constant velocity either way; an irregular interval rescales
    only, _ = predict_motion(motions[-1:], 0.15, 0.1, acceleration_gain=1.0)
    np.testing.assert_allclose(se3_log(only), 1.2 * unit * 0.15, atol=1e-12)


def test_damped_and_fitted_acceleration():
    """Gain 0.5: half the change (1.3 for the next interval). Four rates 1.0, 1.3, 1.2, 1.5: the line
    fitted through them rises 0.14 per interval, so the next is 1.5 + 0.14 (the last two alone: 1.8)."""
    unit = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.2])
    two = [_twist_motion(1.0 * unit, 0.1), _twist_motion(1.2 * unit, 0.1)]
    np.testing.assert_allclose(se3_log(predict_motion(two, 0.1, 0.05, acceleration_gain=0.5)[0]), 1.3 * unit * 0.1,
                               atol=1e-12)
    four = [_twist_motion(r * unit, 0.1) for r in (1.0, 1.3, 1.2, 1.5)]
    np.testing.assert_allclose(se3_log(predict_motion(four, 0.1, 0.05, acceleration_gain=1.0)[0]),
                               1.64 * unit * 0.1, atol=1e-12)
    np.testing.assert_allclose(se3_log(predict_motion(four[-2:], 0.1, 0.05, acceleration_gain=1.0)[0]),
                               1.8 * unit * 0.1, atol=1e-12)


def test_voxel_representatives_keep_one_real_point_per_voxel():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(5000, 3))
    idx = voxel_representatives(pts, 0.7)
    cells = np.floor(pts / 0.7).astype(int)
    assert len({tuple(c) for c in cells[idx]}) == len(idx) == len({tuple(c) for c in cells})
    assert len(idx) == len(voxel_down_sample(pts, 0.7))


def wobbling_pose(t: float) -> np.ndarray:
    """Ground truth with a yaw wobble of ±15 deg/s at 1 Hz on top of the curve (robot_pose)."""
    T = robot_pose(t)
    wobble = np.eye(4)
    wobble[:3, :3] = Rotation.from_euler("z", 0.2618 / (2 * np.pi) * (1 - np.cos(2 * np.pi * t))).as_matrix()
    return T @ wobble


def test_deskewing_again_with_the_registered_motion_follows_a_wobble():
    """Constant velocity mis-deskews a sweep whose yaw rate changed since the last interval;
    deskewing it again with the motion its registration found (redeskew_tolerance) halves the error."""
    wobbly = synthetic_sweeps(10, seed=2, pose=wobbling_pose)

    def error(config):
        odo = run(wobbly, config)
        gt = gt_relative(odo.stamps_ns, wobbling_pose)
        return np.linalg.norm(odo.T_world_robot[:, :3, 3] - gt[:, :3, 3], axis=1).max(), odo.summary()
    once, once_summary = error(OdometryConfig(backend="kiss", redeskew_tolerance=None))
    twice, summary = error(OdometryConfig(backend="kiss", redeskew_tolerance=0.25))
    assert once_summary["redeskewed"] == 0 and summary["redeskewed"] > 0
    assert twice < 0.5 * once, (twice, once)


def test_the_sweep_rotation_is_measured_from_its_two_halves():
    """A sweep deskewed with 1 deg too much yaw: its registered pose at the sweep end takes about
    half of that error, which the interval's motion keeps; the orientations of its two halves,
    each registered on its own, halve what is left (KISS-ICP on the synthetic scene)."""
    wobbly = synthetic_sweeps(8, seed=2, pose=wobbling_pose)
    odo = run(wobbly[:7])
    stamp, pts, t = wobbly[7]
    pose_ns, span_s, times = odo._timing(stamp, t.astype(np.float64))
    t0 = (stamp - START_NS) * 1e-9
    true = invert(wobbling_pose(t0 + times.min()) @ T_ROBOT_LIDAR) @ wobbling_pose(t0 + times.max()) @ T_ROBOT_LIDAR
    yaw = np.eye(4)
    yaw[:3, :3] = Rotation.from_euler("z", 1.0, degrees=True).as_matrix()  # about the LiDAR's axis
    wrong = true @ yaw
    kept, kept_t, _ = odo._reduce(pts.astype(np.float64), times)
    registered = odo._registration.align(odo._registration.prepare(odo._deskew(kept, kept_t, wrong)),
                                         odo._last_pose @ odo._predict(pose_ns, span_s)[0])
    measured = odo._measured_sweep_motion(kept, kept_t, span_s, pose_ns, wrong, registered.pose)
    from_interval = se3_power(invert(odo._last_pose) @ registered.pose, span_s * 1e9 / (pose_ns - odo.track[-1].stamp_ns))
    interval_error = np.degrees(rotation_angle(from_interval[:3, :3].T @ true[:3, :3]))
    measured_error = np.degrees(rotation_angle(measured[:3, :3].T @ true[:3, :3]))
    assert interval_error > 0.3                       # 0.38 deg
    assert measured_error < 0.5 * interval_error      # 0.18 deg


@pytest.mark.parametrize("backend, tolerance", [("kiss", 0.01), ("gicp", 0.05)])
def test_both_backends_track_the_curve_and_report_a_condition(sweeps, backend, tolerance):
    odo = run(sweeps[:12], OdometryConfig(backend=backend, voxel_size=0.3))
    gt = gt_relative(odo.stamps_ns)
    assert np.linalg.norm(odo.T_world_robot[:, :3, 3] - gt[:, :3, 3], axis=1).max() < tolerance
    conditions = np.array([p.condition for p in odo.track[1:]])
    assert np.all(conditions > 2 * OdometryConfig().min_condition)  # ground and trunks pin every motion
    assert odo.summary()["degenerate"] == 0


def test_a_bare_plane_is_degenerate_its_poses_predicted_and_counted(sweeps, caplog):
    """On a plane alone, shifts within it and yaw leave every residual unchanged."""
    rng = np.random.default_rng(1)
    plane = [(s, np.c_[rng.uniform(-20, 20, (20000, 2)), np.full(20000, -1.2)], np.linspace(0, 0.099, 20000))
             for s, _, _ in sweeps[:4]]
    with caplog.at_level(logging.WARNING):
        odo = run(plane)
    assert "degenerate registration" in caplog.text
    assert [p.degenerate for p in odo.track] == [False, True, True, True]
    assert all(p.status == "predicted" and p.condition < 1e-6 for p in odo.track[1:])
    assert odo.summary()["degenerate"] == 3 and odo.summary()["predicted"] == 3
    # with the check off the same scans count as registered
    assert run(plane, OdometryConfig(min_condition=0.0)).summary()["degenerate"] == 0


# --------------------------------------------------------------------------------------------
# Keyframe selection
# --------------------------------------------------------------------------------------------
def test_keyframe_selector_thresholds():
    sel = KeyframeSelector(translation_m=1.0, rotation_deg=15.0)
    def pose(x, yaw_deg):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
        T[0, 3] = x
        return T
    decisions = [sel.offer(pose(x, 0.0)) for x in np.arange(0.0, 3.05, 0.1)]
    assert np.flatnonzero(decisions).tolist() == [0, 10, 20, 30]  # first frame, then every 1.0 m
    assert not sel.offer(pose(3.0, 14.9))
    assert sel.offer(pose(3.0, 15.1))
    assert not sel.offer(pose(3.5, 20.0))  # measured from the last keyframe
    with pytest.raises(ValueError):
        KeyframeSelector(0.0, 15.0)
    assert math.isclose(KeyframeSelector(2.0, 30.0).rotation_rad, math.pi / 6)


# --------------------------------------------------------------------------------------------
# Simulated orchard sequences (generated once per module)
# --------------------------------------------------------------------------------------------
SIM_FRAMES = 70          # the shortest train route that holds the whole U-turn
SIM_VAL_FRAMES = 30


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    return tmp_path_factory.mktemp("orchards")


def _generate(root, preset):
    from arborsplat_ti.sim.generate import generate
    out = root / preset
    if not out.exists():
        generate(preset, out, frames=SIM_FRAMES, val_frames=SIM_VAL_FRAMES, width=64, height=40, seed=0,
                 progress=False)
    return out


class Tracked:
    """A traversal tracked the way the run's keyframe source tracks it (poses in the world)."""

    def __init__(self, traversal, config: OdometryConfig | None = None):
        from arborsplat_ti.evaluation.trajectory import absolute_trajectory_error
        from arborsplat_ti.run.keyframe_source import KeyframeSource

        self.source = KeyframeSource(traversal, "odometry", config or OdometryConfig(), 1.0, 15.0)
        self.keyframes = list(self.source)
        self.scans = self.source.scans
        odo = self.source.odometry
        self.frame_stamps_ns = np.array([f.stamp_ns for f in traversal.inline_frames if odo.covers(f.stamp_ns)])
        self.frame_poses = self.source.T_world_odom @ odo.poses_at(self.frame_stamps_ns)
        scored = [k for k in self.keyframes if k.T_world_robot_gt is not None]
        self.ate = absolute_trajectory_error(np.array([k.T_world_robot for k in scored]),
                                             np.array([k.T_world_robot_gt for k in scored]))
        self.n_predicted = sum(s.status == "predicted" for s in self.scans)
        self.keyframe_stamps_ns = np.array([k.stamp_ns for k in self.keyframes])


@pytest.fixture(scope="module")
def tracked(sim_root):
    """preset -> (sequence dir, {traversal: Tracked}) for both harvesting presets."""
    from arborsplat_ti.data.reader import open_sequence
    out = {}
    for preset in ("pear_harvesting", "apple_harvesting"):
        seq_dir = _generate(sim_root, preset)
        out[preset] = (seq_dir, {name: Tracked(trav) for name, trav in open_sequence(seq_dir).traversals.items()})
    return out


@pytest.mark.parametrize("preset", ["pear_harvesting", "apple_harvesting"])
def test_harvesting_ate_well_under_10_cm(tracked, preset):
    _, tracks = tracked[preset]
    assert set(tracks) == {"train", "val"}
    for name, tr in tracks.items():
        assert tr.n_predicted == 0
        assert tr.ate is not None and tr.ate.n == len(tr.keyframes) >= 3
        assert tr.ate.rmse < 0.05, (preset, name, tr.ate.rmse)
        # the scans cover the traversal: every camera frame but the one exposed during the first sweep
        assert len(tr.frame_stamps_ns) >= (SIM_VAL_FRAMES if name == "val" else SIM_FRAMES) - 2


def test_keyframe_spacing_follows_the_thresholds(tracked):
    _, tracks = tracked["pear_harvesting"]
    for tr in tracks.values():
        kf_stamps = tr.keyframe_stamps_ns
        assert kf_stamps[0] == tr.frame_stamps_ns[0]  # the first posed frame is a keyframe
        is_kf = np.isin(tr.frame_stamps_ns, kf_stamps)
        last = None
        for T, kf in zip(tr.frame_poses, is_kf):
            if last is not None:
                moved = np.linalg.norm(T[:3, 3] - last[:3, 3])
                turned = np.degrees(rotation_angle(last[:3, :3].T @ T[:3, :3]))
                assert kf == (moved >= 1.0 or turned >= 15.0)
            if kf:
                last = T
        # on the ground truth, keyframes are a metre apart on straights (0.1 m per frame), closer
        # in the U-turn, where 15 deg come first (radius 1.9 m: 0.5 m of arc)
        gt = np.array([k.T_world_robot_gt for k in tr.keyframes])
        steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
        assert np.all(steps > 0.4) and np.all(steps < 1.2), steps


def test_keyframes_are_released_online_with_interpolated_poses(tracked):
    from arborsplat_ti.data.reader import open_sequence
    from arborsplat_ti.keyframes import stream_keyframes
    seq_dir, tracks = tracked["pear_harvesting"]
    val = open_sequence(seq_dir).val
    odo = LidarOdometry(OdometryConfig(), val.calibration.T_robot_lidar)
    released = []
    for kf in stream_keyframes(val, odo, KeyframeSelector(1.0, 15.0)):
        stamps = odo.stamps_ns
        # released by the first scan pose at or after the frame: interpolated, as early as possible
        assert stamps[-2] < kf.stamp_ns <= stamps[-1]
        np.testing.assert_allclose(kf.T_world_robot, odo.poses_at(kf.stamp_ns), atol=1e-12)
        np.testing.assert_allclose(kf.T_world_robot_gt, val.gt_pose_at(kf.stamp_ns), atol=1e-12)
        assert kf.index == len(released)
        released.append(kf)
        if len(released) == 3:
            break  # the stream is lazy: stopping here leaves the later scans unread
    assert len(odo.track) < len(val.scan_files)
    batch = tracks["val"].keyframes[:3]
    assert [k.stamp_ns for k in released] == [k.stamp_ns for k in batch]  # deterministic
    in_world = [tracks["val"].source.T_world_odom @ k.T_world_robot for k in released]  # the run's anchor
    np.testing.assert_allclose(in_world, [k.T_world_robot for k in batch], atol=1e-9)


def test_the_track_study_writes_tum_files_whose_ate_agrees_with_evo(tracked, tmp_path):
    from evo.core import metrics, sync
    from evo.tools import file_interface
    from arborsplat_ti.config import RunConfig
    from arborsplat_ti.evaluation.trajectory import read_tum
    from arborsplat_ti.run import OnlineRun, RunOptions
    seq_dir, tracks = tracked["pear_harvesting"]
    m = OnlineRun(seq_dir, tmp_path, RunConfig(), RunOptions(stages=("track",))).run()
    for name, tr in tracks.items():
        est_stamps, est = read_tum(tmp_path / f"trajectory_{name}.tum")
        gt_stamps, gt = read_tum(tmp_path / f"gt_{name}.tum")
        assert est_stamps.tolist() == gt_stamps.tolist() == tr.keyframe_stamps_ns.tolist()
        np.testing.assert_allclose(est, [k.T_world_robot for k in tr.keyframes], atol=1e-5)
        odo_stamps, odo = read_tum(tmp_path / f"odometry_{name}.tum")
        assert odo_stamps.tolist() == [s.stamp_ns for s in tr.scans]
        np.testing.assert_allclose(odo, tr.source.result().scan_poses, atol=1e-5)
        assert m["timings"][name]["scans_predicted"] == tr.n_predicted
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / f"gt_{name}.tum"))
        e = file_interface.read_tum_trajectory_file(str(tmp_path / f"trajectory_{name}.tum"))
        ref, e = sync.associate_trajectories(ref, e, max_diff=1e-6)
        e.align(ref, correct_scale=False)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, e))
        assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(tr.ate.rmse, abs=2e-5)
        assert m[f"ate_{name}_m"] == pytest.approx(tr.ate.rmse, abs=2e-5)
    assert m["psnr_train_db"] is None and not (tmp_path / "map.ply").exists()   # no map stage


def test_the_odometry_process_gives_the_keyframes_sweeps_and_track_of_odometry_in_the_run(tracked):
    # The run tracks in its own process (run/tracking_worker.py): the same keyframes and poses as
    # a KeyframeSource here, each keyframe's sweep deskewed with the track as it stood when the
    # next keyframe was posed (what the run used when odometry ran one keyframe ahead of it), the
    # same track; with the least room (one keyframe ahead) as with the default; at most N taken.
    # One registration thread: its parallel sums are in thread order otherwise.
    from arborsplat_ti.data.reader import open_sequence
    from arborsplat_ti.run.keyframe_source import KeyframeSource
    from arborsplat_ti.run.tracking_worker import TrackingWorker
    seq_dir = tracked["pear_harvesting"][0]
    val = open_sequence(seq_dir).val
    config = OdometryConfig(max_num_threads=1)
    source = KeyframeSource(val, "odometry", config, 1.0, 15.0)
    expected, sweeps, last = [], {}, None
    for kf in source:
        if last is not None:
            sweeps[last.index] = source.lidar_world(last.stamp_ns)
        expected.append(kf)
        last = kf
    sweeps[last.index] = source.lidar_world(last.stamp_ns)
    track = source.result()
    for lookahead in (1, 3):
        worker = TrackingWorker(seq_dir, "odometry", config, 1.0, 15.0, lookahead=lookahead)
        try:
            got = []
            for kf in worker.keyframes(val, lidar=True):
                assert kf.frame is val.inline_frames[[f.stamp_ns for f in val.inline_frames].index(kf.stamp_ns)]
                np.testing.assert_array_equal(worker.lidar_world(kf), sweeps[kf.index])
                got.append(kf)
            assert [(k.index, k.stamp_ns) for k in got] == [(k.index, k.stamp_ns) for k in expected]
            for a, b in zip(got, expected):
                np.testing.assert_array_equal(a.T_world_robot, b.T_world_robot)
                np.testing.assert_array_equal(a.T_world_robot_gt, b.T_world_robot_gt)
            result = worker.result()
            np.testing.assert_array_equal(result.scan_stamps_ns, track.scan_stamps_ns)
            np.testing.assert_array_equal(result.scan_poses, track.scan_poses)
            timed = {"ms_per_scan"}
            assert {k: v for k, v in result.summary.items() if k not in timed} == \
                {k: v for k, v in track.summary.items() if k not in timed}
            assert result.summary["predicted"] == track.summary["predicted"] == 0
            # the next traversal on the same process, cut short
            assert [k.index for k in worker.keyframes(val, max_keyframes=2)] == [0, 1]
            assert 0 < len(worker.result().scan_stamps_ns) < len(track.scan_stamps_ns)
        finally:
            worker.close()


def test_a_bad_scan_file_stops_the_odometry_process_with_its_name(tracked, tmp_path):
    import shutil
    from arborsplat_ti.data.formats import DatasetError
    from arborsplat_ti.data.reader import open_sequence
    from arborsplat_ti.run.tracking_worker import TrackingWorker
    copy = tmp_path / "seq"
    shutil.copytree(tracked["pear_harvesting"][0], copy)
    bad = sorted((copy / "val" / "ouster" / "points").glob("*.ply"))[12]
    bad.write_bytes(b"ply\nformat nonsense\n")
    worker = TrackingWorker(copy, "odometry", OdometryConfig(), 1.0, 15.0)
    try:
        with pytest.raises(DatasetError, match=bad.name):
            for kf in worker.keyframes(open_sequence(copy).val):
                pass
    finally:
        worker.close()


def test_bad_scans_on_disk_are_survived(tracked, tmp_path, caplog):
    import shutil
    from arborsplat_ti.data import formats
    from arborsplat_ti.data.reader import open_sequence
    seq_dir = tracked["pear_harvesting"][0]
    copy = tmp_path / "seq"
    shutil.copytree(seq_dir, copy)
    for path in sorted((copy / "val" / "ouster" / "points").glob("*.ply"))[18:]:
        path.unlink()  # a short traversal keeps the test fast; its later frames get no pose
    scans = open_sequence(copy).val.scan_files
    empty_path, nan_path = scans[6][1], scans[10][1]
    formats.write_lidar_scan(empty_path, np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    cols = formats.read_ply(nan_path)
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    pts[::7] = np.nan
    formats.write_lidar_scan(nan_path, pts, cols["intensity"], cols["t"])
    with caplog.at_level(logging.WARNING):
        tr = Tracked(open_sequence(copy).val)
    status = [s.status for s in tr.scans]
    assert len(status) == 18 and status[6] == "predicted" and status.count("predicted") == 1
    assert tr.scans[10].status == "registered" and tr.scans[10].n_points > 1000  # NaN rows dropped
    assert "usable points (min_points=100): pose predicted" in caplog.text
    assert tr.ate.n >= 2 and tr.ate.rmse < 0.03
