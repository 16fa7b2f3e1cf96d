"""ATE (SE(3) Umeyama, no scale) and TUM files, cross-checked against the evo package."""
from __future__ import annotations

import copy

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from arborsplat_ti.evaluation.trajectory import (
    absolute_trajectory_error, path_length, read_tum, umeyama_alignment, write_tum,
)
from arborsplat_ti.geometry import xyz_quat_from_pose


def random_pose(rng, trans_scale=10.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(scale=trans_scale, size=3)
    return T


def random_trajectory(rng, n=200) -> np.ndarray:
    """A smooth wandering ground-vehicle path: (n, 4, 4)."""
    yaw = np.cumsum(rng.normal(scale=0.05, size=n))
    step = np.stack([np.cos(yaw), np.sin(yaw), 0.02 * rng.normal(size=n)], axis=1) * 0.3
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    T[:, :3, 3] = np.cumsum(step, axis=0)
    return T


def perturbed(rng, gt: np.ndarray, sigma_m: float, drift_rad_per_pose: float) -> np.ndarray:
    """The trajectory seen by a drifting odometry, in another (random) world frame."""
    out = gt.copy()
    yaw_err = np.cumsum(rng.normal(scale=drift_rad_per_pose, size=len(gt)))
    R = Rotation.from_euler("z", yaw_err[:, None]).as_matrix()
    out[:, :3, :3] = R @ gt[:, :3, :3]
    out[:, :3, 3] = np.einsum("kij,kj->ki", R, gt[:, :3, 3]) + rng.normal(scale=sigma_m, size=(len(gt), 3))
    return random_pose(rng) @ out


def evo_ate(stamps_s, est, gt) -> float:
    def traj(T):
        xyz, q = xyz_quat_from_pose(T)
        return PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=q[:, [3, 0, 1, 2]], timestamps=stamps_s)
    ref, e = sync.associate_trajectories(traj(gt), traj(est))
    e = copy.deepcopy(e)
    e.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    return ape.get_statistic(metrics.StatisticsType.rmse)


def test_umeyama_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    pts = rng.normal(scale=5.0, size=(50, 3))
    T = random_pose(rng)
    est = umeyama_alignment(pts, pts @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(est, T, atol=1e-10)
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(30, 3))
    mirrored = pts * np.array([1.0, 1.0, -1.0])  # best orthogonal fit would be a reflection
    T = umeyama_alignment(pts, mirrored)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_ate_is_invariant_to_the_estimate_world_frame_and_ignores_orientation():
    rng = np.random.default_rng(2)
    gt = random_trajectory(rng)
    moved = random_pose(rng) @ gt
    moved[:, :3, :3] = Rotation.random(len(gt), random_state=rng).as_matrix()  # ATE is positions only
    res = absolute_trajectory_error(moved, gt)
    assert res.rmse < 1e-9 and res.n == len(gt)


def test_ate_has_no_scale_correction():
    rng = np.random.default_rng(3)
    gt = random_trajectory(rng)
    shrunk = gt.copy()
    shrunk[:, :3, 3] *= 0.9
    res = absolute_trajectory_error(shrunk, gt)
    centred = gt[:, :3, 3] - gt[:, :3, 3].mean(axis=0)
    # With scale 0.9 fixed, the best rigid fit leaves 10 % of the spread about the centroid.
    assert res.rmse == pytest.approx(0.1 * np.sqrt((centred ** 2).sum(axis=1).mean()), rel=1e-6)


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_ate_matches_evo_on_random_trajectories(seed):
    rng = np.random.default_rng(seed)
    gt = random_trajectory(rng, n=150 + 50 * seed)
    est = perturbed(rng, gt, sigma_m=0.05, drift_rad_per_pose=0.002)
    stamps = 1_700_000_000.0 + 0.1 * np.arange(len(gt))
    ours = absolute_trajectory_error(est, gt)
    assert ours.rmse > 0.01
    assert ours.rmse == pytest.approx(evo_ate(stamps, est, gt), rel=1e-9, abs=1e-12)
    assert ours.rmse == pytest.approx(np.sqrt(np.mean(ours.errors ** 2)))


def test_ate_rejects_mismatched_or_bad_input():
    rng = np.random.default_rng(7)
    gt = random_trajectory(rng, n=10)
    with pytest.raises(ValueError, match="pair up"):
        absolute_trajectory_error(gt[:9], gt)
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        absolute_trajectory_error(bad, gt)
    with pytest.raises(ValueError, match="shape"):
        absolute_trajectory_error(np.zeros((10, 2)), gt)


def test_tum_round_trip_keeps_nanosecond_stamps_and_evo_reads_it(tmp_path):
    rng = np.random.default_rng(8)
    poses = random_trajectory(rng, n=40)
    stamps = 1_700_000_000_000_000_000 + np.arange(40, dtype=np.int64) * 100_000_001 + 7
    path = tmp_path / "sub" / "traj.tum"
    write_tum(path, stamps, poses)
    s2, p2 = read_tum(path)
    np.testing.assert_array_equal(s2, stamps)
    np.testing.assert_allclose(p2, poses, atol=2e-6)
    assert not list(path.parent.glob(".*.tmp"))  # written atomically, no temporary left
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(evo_traj.positions_xyz, poses[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(evo_traj.timestamps, stamps / 1e9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.array(evo_traj.poses_se3), poses, atol=2e-6)


def test_read_tum_accepts_other_writers_and_reports_bad_lines(tmp_path):
    path = tmp_path / "other.tum"
    path.write_text("# comment\n\n1.5e0 1 2 3 0 0 0 1\n1700000000.25 0 0 0 0 0 0.7071068 0.7071068\n")
    stamps, poses = read_tum(path)
    assert stamps.tolist() == [1_500_000_000, 1_700_000_000_250_000_000]
    np.testing.assert_allclose(poses[0, :3, 3], [1, 2, 3])
    assert Rotation.from_matrix(poses[1, :3, :3]).as_euler("xyz", degrees=True)[2] == pytest.approx(90.0, abs=1e-4)
    path.write_text("1.0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match="expected 8 values"):
        read_tum(path)


def test_path_length():
    xyz = np.array([[0.0, 0, 0], [3, 4, 0], [3, 4, 2]])
    assert path_length(xyz) == pytest.approx(7.0)
