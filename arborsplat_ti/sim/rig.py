"""The simulated robot's sensor rig and its calibration.yaml.

Robot frame: x forward, y left, z up, origin on the ground between the wheels.
- cam_2 (forward inline camera, left lens of a ZED-like stereo pair): 0.45 m ahead, 1.20 m up,
  0.06 m left of the centre line, pitched 6° down; OpenCV axes; the right lens is `BASELINE_M`
  along the camera x axis (so the pair is centred on the robot).
- LiDAR (Ouster-like, sensor x forward, y left, z up): 1.30 m up on a mast, with a small mounting
  rotation (0.8° yaw, 1.2° pitch) so that consumers must apply the extrinsics.
"""
from __future__ import annotations

import numpy as np

from ..data.calibration import Calibration, CameraCalibration
from .camera import default_intrinsics

BASELINE_M = 0.12
CAMERA_XYZ = (0.45, 0.06, 1.20)
CAMERA_PITCH_DEG = 6.0
LIDAR_XYZ = (0.05, 0.0, 1.30)
LIDAR_YAW_DEG = 0.8
LIDAR_PITCH_DEG = 1.2
DEPTH_SCALE_M = 0.001


def T_robot_camera() -> np.ndarray:
    p = np.deg2rad(CAMERA_PITCH_DEG)
    z_cam = np.array([np.cos(p), 0.0, -np.sin(p)])   # optical axis, tilted down
    y_cam = np.array([-np.sin(p), 0.0, -np.cos(p)])  # image down
    x_cam = np.cross(y_cam, z_cam)                   # image right = robot -y
    T = np.eye(4)
    T[:3, :3] = np.stack([x_cam, y_cam, z_cam], axis=1)
    T[:3, 3] = CAMERA_XYZ
    return T


def T_robot_lidar() -> np.ndarray:
    y, p = np.deg2rad(LIDAR_YAW_DEG), np.deg2rad(LIDAR_PITCH_DEG)
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry
    T[:3, 3] = LIDAR_XYZ
    return T


def make_calibration(width: int, height: int) -> Calibration:
    cam = CameraCalibration("cam_2", int(width), int(height), default_intrinsics(width, height),
                            T_robot_camera(), BASELINE_M)
    return Calibration(T_robot_lidar(), {"cam_2": cam}, DEPTH_SCALE_M)
