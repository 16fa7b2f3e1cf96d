"""Ground plane of a keyframe from its stereo points (paper Sec. III-A, values Sec. IV-D).

A plane is fitted by RANSAC (`ransac_plane`: seeded, so the same points give the same plane;
Open3D's `segment_plane` is not repeatable even when seeded and single-threaded, 2-3 distinct
planes in 20 calls measured with open3d 0.20, cf. isl-org/Open3D#7270, and the deterministic mode
needs it to be) to the keyframe's stereo points in the camera frame, optionally only those below the
camera and within a range. Its normal is turned to point up (towards the camera side); the tilt
is the angle between that normal and the camera's up direction (default -y of the OpenCV axes,
or the robot's z axis seen from the camera, `camera_up`), and the camera height is the distance
of the camera origin from the plane.

A fit is accepted when tilt <= max_tilt_deg (25 deg), min <= height <= max (0.7-2.0 m), it has
at least `min_inliers` inliers and, once `median_min_count` earlier keyframes gave planes, its
height lies within `height_tolerance_m` of their running median (a median of one or two noisy
fits would otherwise lock out the correct plane). A rejected first fit is refitted once: near the
median plane (points within `refit_band_m` of it) once the median check applies, else on the points
left after removing the first plane's inliers (the largest plane is then often a canopy wall or
a row of posts). If the refit fails too, the tracker falls back to the running median plane
(component-wise median normal, median height); before any plane was accepted it returns status
"none" and the height prior abstains for that keyframe.

Statuses: "fitted", "refitted", "fallback", "none". Only accepted fits enter the median.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..data.calibration import CameraCalibration
from ..types import GroundPlane

OPENCV_UP = np.array([0.0, -1.0, 0.0])


def ransac_plane(points: np.ndarray, threshold_m: float, iterations: int, rng: np.random.Generator,
                 chunk: int = 64) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC plane n.x + d = 0 through (N, 3) points: `iterations` random 3-point samples, the one
    with the most points within `threshold_m` wins, then a least-squares refit (SVD) on its
    inliers. Returns (unit normal (3,), d, inlier indices) or None without a valid sample."""
    n_pts = len(points)
    samples = np.stack([rng.choice(n_pts, 3, replace=False) for _ in range(iterations)])
    a, b, c = (points[samples[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not ok.any():
        return None
    normals, a = normals[ok] / norms[ok, None], a[ok]
    ds = -np.einsum("ij,ij->i", normals, a)
    counts = np.concatenate([(np.abs(points @ normals[i:i + chunk].T + ds[i:i + chunk]) <= threshold_m).sum(0)
                             for i in range(0, len(normals), chunk)])
    best = int(np.argmax(counts))                                   # first of the ties: repeatable
    inliers = np.nonzero(np.abs(points @ normals[best] + ds[best]) <= threshold_m)[0]
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][2]
    d = -float(normal @ centre)
    return normal, d, np.nonzero(np.abs(points @ normal + d) <= threshold_m)[0]


@dataclass
class PlaneFitConfig:
    max_tilt_deg: float = 25.0            # paper Sec. IV-D
    min_camera_height_m: float = 0.7      # paper Sec. IV-D
    max_camera_height_m: float = 2.0      # paper Sec. IV-D
    height_tolerance_m: float = 0.15      # deviation from the running median that triggers a refit
    median_min_count: int = 3             # accepted planes before the median check applies
    distance_threshold_m: float = 0.1     # RANSAC inlier distance
    ransac_iterations: int = 300
    max_points: int = 20000               # random subsample (seeded) before RANSAC
    min_inliers: int = 100
    max_range_m: float = 10.0             # points farther from the camera are not fitted
    below_camera_only: bool = True        # fit only points below the camera (p . up < 0)
    refit_band_m: float = 0.3             # refit: points within this distance of the median plane
    median_window: int = 30               # accepted keyframes kept for the running median
    seed: int = 0


def camera_up(camera: CameraCalibration) -> np.ndarray:
    """The robot's up axis (z of the z-up robot frame) in the camera frame, unit (3,)."""
    up = camera.T_robot_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return up / np.linalg.norm(up)


@dataclass
class PlaneCandidate:
    normal: np.ndarray       # (3,) unit, pointing up
    offset: float            # camera height [m]
    tilt_deg: float
    inliers: np.ndarray      # indices into the points it was fitted to
    reason: str = ""         # why it was rejected; "" if accepted


class GroundPlaneTracker:
    """Fits a keyframe's ground plane and keeps the running median of accepted planes.

    One tracker per camera and traversal; call `update` once per keyframe, in keyframe order."""

    def __init__(self, cfg: PlaneFitConfig | None = None, up_cam: np.ndarray = OPENCV_UP):
        self.cfg = cfg or PlaneFitConfig()
        up = np.asarray(up_cam, np.float64)
        self.up = up / np.linalg.norm(up)
        self._heights: deque[float] = deque(maxlen=self.cfg.median_window)
        self._normals: deque[np.ndarray] = deque(maxlen=self.cfg.median_window)
        self.last_reasons: list[str] = []    # why the last update rejected its fits (diagnostics)

    # ---- running median --------------------------------------------------------------------
    @property
    def accepted(self) -> int:
        return len(self._heights)

    def median_plane(self) -> GroundPlane | None:
        """Running median of the accepted planes (status "fallback"), or None before the first."""
        if not self._heights:
            return None
        n = np.median(np.stack(self._normals), axis=0)
        n /= np.linalg.norm(n)
        return GroundPlane(n, float(np.median(self._heights)), "fallback", self._tilt_deg(n))

    # ---- fitting ---------------------------------------------------------------------------
    def _tilt_deg(self, n: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip(n @ self.up, -1.0, 1.0))))

    def select_points(self, points_cam: np.ndarray) -> np.ndarray:
        """The stereo points used for fitting: finite, in range, below the camera, subsampled."""
        cfg = self.cfg
        p = np.asarray(points_cam, np.float64).reshape(-1, 3)
        r = np.linalg.norm(p, axis=1)
        keep = np.isfinite(p).all(axis=1) & (r > 1e-6) & (r <= cfg.max_range_m)
        if cfg.below_camera_only:
            keep &= p @ self.up < 0.0
        p = p[keep]
        if len(p) > cfg.max_points:
            rng = np.random.default_rng(cfg.seed)
            p = p[np.sort(rng.choice(len(p), cfg.max_points, replace=False))]
        return p

    def ransac(self, points: np.ndarray) -> PlaneCandidate | None:
        """One seeded RANSAC plane with its normal turned up; None if too few points."""
        cfg = self.cfg
        if len(points) < max(3, cfg.min_inliers):
            return None
        fit = ransac_plane(points, cfg.distance_threshold_m, cfg.ransac_iterations, np.random.default_rng(cfg.seed))
        if fit is None:
            return None
        n, d, inliers = fit
        if n @ self.up < 0:
            n, d = -n, -d
        return PlaneCandidate(n, d, self._tilt_deg(n), np.asarray(inliers, np.int64))

    def check(self, cand: PlaneCandidate | None, median: GroundPlane | None) -> str:
        """"" if the candidate is acceptable, else the reason it is not."""
        cfg = self.cfg
        if cand is None:
            return "too few points for a plane"
        if len(cand.inliers) < cfg.min_inliers:
            return f"{len(cand.inliers)} inliers < {cfg.min_inliers}"
        if cand.tilt_deg > cfg.max_tilt_deg:
            return f"tilt {cand.tilt_deg:.1f} deg > {cfg.max_tilt_deg:g}"
        if not cfg.min_camera_height_m <= cand.offset <= cfg.max_camera_height_m:
            return (f"camera height {cand.offset:.2f} m outside "
                    f"{cfg.min_camera_height_m:g}-{cfg.max_camera_height_m:g} m")
        if median is not None and abs(cand.offset - median.offset) > cfg.height_tolerance_m:
            return (f"camera height {cand.offset:.2f} m deviates from the running median "
                    f"{median.offset:.2f} m by more than {cfg.height_tolerance_m:g} m")
        return ""

    def update(self, points_cam: np.ndarray | None) -> GroundPlane:
        """Plane of one keyframe from its (M, 3) camera-frame stereo points (None: no stereo).

        Returns the accepted fit ("fitted"/"refitted"), else the median ("fallback"), else a
        plane with status "none" (NaN offset: every height is unknown)."""
        fallback = self.median_plane()
        median = fallback if self.accepted >= self.cfg.median_min_count else None
        self.last_reasons = []
        pts = self.select_points(points_cam) if points_cam is not None else np.zeros((0, 3))
        first = self.ransac(pts)
        reason = self.check(first, median)
        chosen, status = (first, "fitted") if not reason else (None, "")
        if reason:
            self.last_reasons.append(f"fit: {reason}")
            if median is not None:
                near = np.abs(pts @ median.normal + median.offset) <= self.cfg.refit_band_m
                rest = pts[near]
            elif first is not None:
                keep = np.ones(len(pts), bool)
                keep[first.inliers] = False
                rest = pts[keep]
            else:
                rest = np.zeros((0, 3))
            second = self.ransac(rest)
            reason2 = self.check(second, median)
            if not reason2:
                chosen, status = second, "refitted"
            else:
                self.last_reasons.append(f"refit: {reason2}")
        if chosen is not None:
            self._heights.append(float(chosen.offset))
            self._normals.append(chosen.normal.copy())
            return GroundPlane(chosen.normal.copy(), float(chosen.offset), status, chosen.tilt_deg)
        if fallback is not None:
            return fallback
        return GroundPlane(self.up.copy(), float("nan"), "none", float("nan"))
