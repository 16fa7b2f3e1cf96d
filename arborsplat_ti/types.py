"""Records passed between the stages of Fig. 1: odometry -> segmentation -> mapper / fusion.

Shapes are given per field; all poses are 4x4 float64 `T_world_<sensor>` (world z-up).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .data.calibration import CameraCalibration
from .data.reader import CameraFrame


@dataclass
class Keyframe:
    """A camera frame released by the keyframe selector, posed by LiDAR odometry."""

    index: int                   # 0, 1, ... within its traversal
    traversal: str               # "train" or "val"
    frame: CameraFrame           # images, loaded lazily
    T_world_robot: np.ndarray    # (4, 4) estimated robot pose at the frame's stamp
    T_world_robot_gt: np.ndarray | None = None  # (4, 4) ground truth at the same stamp, if known

    @property
    def stamp_ns(self) -> int:
        return self.frame.stamp_ns

    @property
    def camera(self) -> CameraCalibration:
        return self.frame.camera

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) camera pose (OpenCV axes) in the world."""
        return self.T_world_robot @ self.frame.camera.T_robot_cam


@dataclass
class GroundPlane:
    """Ground plane n·x + d = 0 in the camera frame (unit n pointing up, away from the ground)."""

    normal: np.ndarray           # (3,) unit, camera frame
    offset: float                # d [m]; camera height above the plane = d (camera at origin)
    status: str                  # "fitted", "refitted", "fallback" (running median), "none"
    tilt_deg: float = float("nan")  # angle between n and the camera's up direction (-y) [deg]

    @property
    def camera_height_m(self) -> float:
        return float(self.offset)

    def height_of(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N,) heights above the plane [m]."""
        return points_cam @ self.normal + self.offset


@dataclass
class SemanticTarget:
    """A keyframe's semantic supervision after the height prior (paper Sec. III-A).

    Everything is at the label resolution (config; the paper supervises at 240x150), which has
    the aspect of the camera image: pixel (i, j) covers image pixels scaled by W/w, H/h.
    """

    labels: np.ndarray           # (h, w) uint8 corrected class ids, 255 = ignore
    raw_labels: np.ndarray       # (h, w) uint8 argmax of the raw scores with sky, before the prior
    posterior: np.ndarray        # (6, h, w) float32 class posterior after the vetoes; 0 on ignore pixels
    height_m: np.ndarray         # (h, w) float32 height above the ground plane, NaN where unknown
    plane: GroundPlane
    extras: dict = field(default_factory=dict)  # diagnostics (vetoed pixel counts, demoted components)
