"""Scan-to-map registration backends of the odometry (`OdometryConfig.backend`).

Both register a deskewed, range-filtered sweep (N, 3) [m] in the LiDAR frame against a local map in
the odometry frame, starting from a guess T_odom_lidar (4, 4), and keep that map:

- "gicp": voxelized GICP (VGICP, Koide et al. 2021) with small_gicp. The sweep is downsampled to
  `voxel_size`, each point gets the covariance of its `gicp_neighbors` nearest neighbours, and
  each is matched to the Gaussian of the map voxel it falls in (voxels `map_voxel_factor` x
  `voxel_size`, small_gicp's GaussianVoxelMap; a voxel no scan touched for `map_horizon` scans
  is dropped). The residual weighs the local surface shape, so a row of smooth crowns still pins
  the motion across and along it where point-to-point pairs slide. It reports how well the final
  normal equations are conditioned (`condition_number`).
- "kiss": KISS-ICP's point-to-point ICP with its adaptive threshold against its voxel-hash map
  (the package's own components, as in `KissICP.register_frame`). Its own normal equations stay
  well-conditioned when the geometry is not (every pair constrains all three directions), so the
  condition it reports is that of point-to-plane normal equations of the ICP cloud with its own
  normals (small_gicp, `gicp_neighbors` neighbours): how well the scan's surfaces pin each motion
  (as in Zhang et al. 2016, "On degeneracy of optimization-based state estimation problems").

`prepare(frame)` builds a backend's representation of a sweep once; `align(prepared, guess, refine)`
returns an `Alignment` (refine: a second pass from an earlier estimate of the same scan); `insert(prepared, T_odom_lidar)` adds the sweep to the map; `clear()`
empties the map.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import small_gicp
from kiss_icp.mapping import get_voxel_hash_map
from kiss_icp.registration import get_registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample

from .geometry import invert


@dataclass(frozen=True)
class Alignment:
    pose: np.ndarray     # (4, 4) T_odom_lidar
    condition: float     # condition_number at the solution; nan: not measured (kiss, empty map)
    inliers: int         # scan points matched to the map at the solution (kiss: all of them)


def point_to_plane_hessian(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Gauss-Newton Hessian (6, 6), ordered (rotation, translation), of point-to-plane residuals
    n·(R p + t - q) at the identity for points (N, 3) with unit normals (N, 3): J = [p × n, n]."""
    J = np.concatenate([np.cross(points, normals), normals], axis=1)
    return J.T @ J


def rms_range(points: np.ndarray) -> float:
    """Root mean square distance [m] of points (N, 3+) from the sensor: the rotation scale."""
    return float(np.sqrt(np.mean(np.sum(points[:, :3] ** 2, axis=1))))


def condition_number(H: np.ndarray, length_m: float) -> float:
    """λmin / λmax of a Gauss-Newton Hessian H (6, 6) ordered (rotation, translation) as small_gicp's,
    its rotation part rescaled to metres of motion at `length_m` (a turn by θ moves a point there by
    θ·length), so that turning and shifting compare. Near 0 when some motion leaves the residuals
    unchanged: in-plane shift and yaw on a bare plane, the along-axis shift in a uniform corridor."""
    S = np.diag([1.0 / length_m] * 3 + [1.0] * 3)
    ev = np.linalg.eigvalsh(S @ H @ S)
    return float(max(ev[0], 0.0) / ev[-1]) if ev[-1] > 0 else 0.0  # λmin may round below 0


class GicpRegistration:
    """VGICP against a Gaussian voxel map (small_gicp)."""

    def __init__(self, settings):
        self._voxel = settings.voxel_size
        self.input_resolution = settings.voxel_size  # the finest the sweep is used at [m]
        self._map_voxel = settings.voxel_size * settings.map_voxel_factor
        self._neighbors = settings.gicp_neighbors
        self._horizon = settings.map_horizon
        self._max_distance = settings.gicp_max_distance_factor * self._map_voxel
        self._iterations = settings.gicp_iterations
        self._threads = settings.max_num_threads or len(os.sched_getaffinity(0))
        self.clear()

    def clear(self) -> None:
        self._map = small_gicp.GaussianVoxelMap(self._map_voxel)
        self._map.set_lru(horizon=self._horizon, clear_cycle=10)

    def prepare(self, frame: np.ndarray) -> small_gicp.PointCloud:
        cloud, _ = small_gicp.preprocess_points(frame, downsampling_resolution=self._voxel,
                                                num_neighbors=self._neighbors, num_threads=self._threads)
        return cloud

    def align(self, cloud: small_gicp.PointCloud, guess: np.ndarray, refine: bool = False) -> Alignment:
        if self._map.size() == 0:
            return Alignment(guess, float("nan"), cloud.size())
        result = small_gicp.align(self._map, cloud, guess, max_correspondence_distance=self._max_distance,
                                  num_threads=self._threads, max_iterations=self._iterations)
        return Alignment(np.asarray(result.T_target_source),
                         condition_number(np.asarray(result.H), rms_range(cloud.points())),
                         int(result.num_inliers))

    def insert(self, cloud: small_gicp.PointCloud, pose: np.ndarray) -> None:
        self._map.insert(cloud, pose)


class KissRegistration:
    """KISS-ICP: point-to-point ICP within 3 sigma, robust kernel sigma (adaptive threshold)."""

    def __init__(self, settings):
        kiss = settings.kiss_config()
        self._voxel = settings.voxel_size
        self.input_resolution = 0.5 * settings.voxel_size  # the map's cloud, the finest the sweep is used at [m]
        self._neighbors = settings.gicp_neighbors
        self._threads = settings.max_num_threads or len(os.sched_getaffinity(0))
        self._threshold = get_threshold_estimator(kiss)
        self._registration = get_registration(kiss)
        self._map = get_voxel_hash_map(kiss)

    def clear(self) -> None:
        self._map.clear()

    def prepare(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map takes the fine cloud (voxel / 2), ICP the coarse one (1.5 voxel)."""
        fine = voxel_down_sample(frame, self._voxel * 0.5)
        return fine, voxel_down_sample(fine, self._voxel * 1.5)

    def align(self, clouds: tuple[np.ndarray, np.ndarray], guess: np.ndarray, refine: bool = False) -> Alignment:
        """refine: a second pass from an earlier estimate, whose deviation the threshold does not learn."""
        if self._map.empty():
            return Alignment(guess, float("nan"), len(clouds[1]))
        sigma = self._threshold.get_threshold()
        pose = self._registration.align_points_to_map(points=clouds[1], voxel_map=self._map, initial_guess=guess,
                                                      max_correspondance_distance=3 * sigma, kernel=sigma)
        # The deviation from the guess feeds the adaptive threshold
        if not refine:
            self._threshold.update_model_deviation(invert(guess) @ pose)
        return Alignment(pose, self._condition(clouds[1]), len(clouds[1]))

    def _condition(self, points: np.ndarray) -> float:
        cloud = small_gicp.PointCloud(points)
        small_gicp.estimate_normals(cloud, num_neighbors=self._neighbors, num_threads=self._threads)
        normals = cloud.normals()[:, :3]
        ok = np.isfinite(normals).all(axis=1) & (np.linalg.norm(normals, axis=1) > 0.5)
        return condition_number(point_to_plane_hessian(points[ok], normals[ok]), rms_range(points[ok]))

    def insert(self, clouds: tuple[np.ndarray, np.ndarray], pose: np.ndarray) -> None:
        """Add the fine cloud at its pose (KISS-ICP drops voxels beyond max_range from it)."""
        self._map.update(clouds[0], pose)


BACKENDS = {"gicp": GicpRegistration, "kiss": KissRegistration}
