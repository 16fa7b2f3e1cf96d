"""Rigid-body helpers shared across the pipeline. Poses are 4x4 float64 `T_a_b` (b -> a)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation, Slerp


def pose_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(K,3) positions and (K,4) quaternions x,y,z,w -> (K,4,4) poses."""
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    T[:, :3, 3] = xyz
    return T


def xyz_quat_from_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,4,4) poses -> (K,3) positions, (K,4) quaternions x,y,z,w (w >= 0)."""
    T = np.asarray(T).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    return T[:, :3, 3].copy(), q


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4,4) or a stack (K,4,4) of rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4,4) T to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


class PoseInterpolator:
    """Poses at any stamps of a time-ordered (P,) / (P, 4, 4) series: lerp position, slerp rotation.

    Built once per series (O(P)), then O(log P) per query, so a per-keyframe lookup in a long
    route's ground truth does not grow with the route. Queries outside [stamps[0], stamps[-1]]
    raise ValueError (no extrapolation)."""

    def __init__(self, stamps_ns: np.ndarray, poses: np.ndarray):
        self.stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        self.poses = poses
        # Times relative to the first stamp keep float64 resolution at the nanosecond level.
        self._t = (self.stamps_ns - self.stamps_ns[0]).astype(np.float64)
        self._slerp = Slerp(self._t, Rotation.from_matrix(poses[:, :3, :3])) if len(self.stamps_ns) > 1 else None

    def __call__(self, query_ns) -> np.ndarray:
        """(K, 4, 4) for (K,) stamps, (4, 4) for a scalar."""
        scalar = np.ndim(query_ns) == 0
        q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        stamps_ns, poses = self.stamps_ns, self.poses
        if len(stamps_ns) == 1:
            if (q != stamps_ns[0]).any():
                raise ValueError("one pose only: cannot interpolate at other stamps")
            out = np.repeat(poses[:1], len(q), axis=0)
            return out[0] if scalar else out
        lo, hi = stamps_ns[0], stamps_ns[-1]
        if (q < lo).any() or (q > hi).any():
            raise ValueError(f"stamp outside the pose span [{lo}, {hi}] ns")
        tq = (q - lo).astype(np.float64)
        out = np.tile(np.eye(4), (len(q), 1, 1))
        out[:, :3, :3] = self._slerp(tq).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(tq, self._t, poses[:, k, 3])
        return out[0] if scalar else out


def interpolate_poses(stamps_ns: np.ndarray, poses: np.ndarray, query_ns) -> np.ndarray:
    """Poses at `query_ns` from a time-ordered (P,) / (P,4,4) series (PoseInterpolator, once)."""
    return PoseInterpolator(stamps_ns, poses)(query_ns)


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a (3,3) rotation."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def hull_volume(points: np.ndarray) -> float:
    """Convex-hull volume [m^3] of (N, 3) points (Qhull); 0 for fewer than 4 or flat sets."""
    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except QhullError:
        return 0.0
