"""Trajectory evaluation (paper Sec. IV-B, "Trajectory") and TUM trajectory files.

ATE is the RMSE of estimated robot positions against the ground truth at the same stamps, after
the rigid (SE(3), no scale) Umeyama alignment of the estimate onto the ground truth. Each
traversal is aligned on its own; odometry stalls stay in the error (nothing is trimmed).

TUM files hold one pose per line, `t x y z qx qy qz qw`, t in seconds; `evo` reads them.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.formats import atomic_write_text
from ..geometry import pose_from_xyz_quat, xyz_quat_from_pose

_DECIMAL_RE = re.compile(r"^(\d+)(?:\.(\d*))?$")


def umeyama_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid transform (4, 4) T minimising sum |target_i - T source_i|^2 (Umeyama 1991, no scale).

    `source`, `target`: (N, 3) corresponding points, N >= 1. With fewer than three non-collinear
    points the rotation is not unique; the SVD then returns one of the minimisers."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape or len(src) == 0:
        raise ValueError(f"need two (N, 3) point sets of equal N >= 1, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)  # (3, 3) cross-covariance target x source
    U, _, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0  # a reflection is not a rotation
    T = np.eye(4)
    T[:3, :3] = U @ D @ Vt
    T[:3, 3] = mu_d - T[:3, :3] @ mu_s
    return T


@dataclass
class AteResult:
    rmse: float                 # [m]
    errors: np.ndarray          # (N,) position error of each pose after alignment [m]
    T_gt_est: np.ndarray        # (4, 4) alignment applied to the estimate

    @property
    def n(self) -> int:
        return len(self.errors)

    @property
    def mean(self) -> float:
        return float(self.errors.mean())

    @property
    def max(self) -> float:
        return float(self.errors.max())


def _positions(poses_or_xyz: np.ndarray) -> np.ndarray:
    a = np.asarray(poses_or_xyz, dtype=np.float64)
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return a[:, :3, 3]
    if a.ndim == 2 and a.shape[1] == 3:
        return a
    raise ValueError(f"expected (N, 4, 4) poses or (N, 3) positions, got shape {a.shape}")


def absolute_trajectory_error(estimate: np.ndarray, ground_truth: np.ndarray) -> AteResult:
    """ATE of an estimate against the ground truth at the same stamps, row for row.

    Both are (N, 4, 4) poses or (N, 3) positions. The estimate is aligned onto the ground truth by
    `umeyama_alignment` (SE(3), no scale), then the RMSE of the position errors is taken."""
    est, gt = _positions(estimate), _positions(ground_truth)
    if est.shape != gt.shape:
        raise ValueError(f"estimate has {len(est)} poses, ground truth {len(gt)}: they must pair up")
    if not (np.isfinite(est).all() and np.isfinite(gt).all()):
        raise ValueError("trajectory contains NaN or inf")
    T = umeyama_alignment(est, gt)
    err = np.linalg.norm(gt - (est @ T[:3, :3].T + T[:3, 3]), axis=1)
    return AteResult(float(np.sqrt(np.mean(err ** 2))), err, T)


def path_length(poses_or_xyz: np.ndarray) -> float:
    """Length [m] of the polyline through the positions."""
    p = _positions(poses_or_xyz)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


# --------------------------------------------------------------------------------------------
# TUM files
# --------------------------------------------------------------------------------------------
def _seconds_text(stamp_ns: int) -> str:
    """Nanoseconds -> exact decimal seconds ('1700000000.000500000')."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"negative stamp {stamp_ns}")
    return f"{stamp_ns // 1_000_000_000}.{stamp_ns % 1_000_000_000:09d}"


def _parse_seconds(text: str) -> int:
    """Decimal seconds -> nanoseconds, exact for plain decimals; other float forms via float()."""
    m = _DECIMAL_RE.match(text)
    if m:
        frac = (m.group(2) or "")[:9].ljust(9, "0")
        return int(m.group(1)) * 1_000_000_000 + int(frac)
    return int(round(float(text) * 1e9))


def write_tum(path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write (K,) stamps [ns] and (K, 4, 4) poses as a TUM file, atomically."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    xyz, q = xyz_quat_from_pose(poses)
    lines = ["# t x y z qx qy qz qw"]
    for s, p, r in zip(stamps, xyz, q):
        lines.append(f"{_seconds_text(s)} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                     f"{r[0]:.9f} {r[1]:.9f} {r[2]:.9f} {r[3]:.9f}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """TUM file -> (K,) int64 stamps [ns], (K, 4, 4) poses. '#' lines and blank lines are skipped."""
    path = Path(path)
    stamps, rows = [], []
    for k, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{k}: expected 8 values 't x y z qx qy qz qw', got {len(parts)}")
        try:
            stamps.append(_parse_seconds(parts[0]))
            rows.append([float(x) for x in parts[1:]])
        except ValueError:
            raise ValueError(f"{path}:{k}: not a number in {line!r}") from None
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 4, 4))
    data = np.array(rows, dtype=np.float64)
    q = data[:, 3:7]
    norms = np.linalg.norm(q, axis=1)
    if (np.abs(norms - 1.0) > 1e-3).any():
        raise ValueError(f"{path}: quaternion not unit length")
    return np.array(stamps, dtype=np.int64), pose_from_xyz_quat(data[:, :3], q / norms[:, None])
