"""Stereo depth from a real matcher: OpenCV semi-global block matching on the rendered pair.

The left and right images share K and differ by the baseline along the camera x axis, i.e. they
are rectified, so SGBM's disparity d gives depth z = fx * B / d. As a ZED-like camera does, depth
is computed at a reduced working size (at most 320 px wide; wider pairs are area-downsampled and
the depth upsampled back, nearest) and post-processed: gaps of invalid disparity up to 16 px wide
(at 960 px; scaled with the width) along a row are filled with the farther of their two valid
neighbours (occlusion filling), a 5×5 median smooths the result, and pixels are invalidated where
the left image has no texture (the 7×7 standard deviation of the slightly denoised image under
1 DN, e.g. open sky), in the left border SGBM cannot match, or beyond 20 m. Thin structures in front
of a textured background (trunks, posts, wires) take the background's disparity at their edges,
as in the field: some of their pixels get depth far behind the true surface (`bleed_counts`).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..classes import TRELLIS, TRUNK

MAX_DEPTH_M = 20.0
MIN_DEPTH_M = 0.75
TEXTURE_STD_DN = 1.0
FILL_GAP_PX_AT_960 = 16
WORK_WIDTH = 320


def fill_gaps(disp: np.ndarray, valid: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Fill runs of invalid pixels (at most `max_gap` wide, valid on both sides) along each row
    with the smaller (farther) of the two bounding disparities."""
    H, W = disp.shape
    idx = np.broadcast_to(np.arange(W), (H, W))
    left = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, idx, W)[:, ::-1], axis=1)[:, ::-1]
    fill = ~valid & (left >= 0) & (right < W) & (right - left - 1 <= max_gap)
    rows = np.arange(H)[:, None]
    d_left = disp[rows, np.clip(left, 0, W - 1)]
    d_right = disp[rows, np.clip(right, 0, W - 1)]
    out = np.where(fill, np.minimum(d_left, d_right), disp)
    return out, valid | fill


class StereoMatcher:
    """SGBM at a working width of at most `WORK_WIDTH` px (as a ZED computes depth at a reduced
    internal resolution): wider pairs are area-downsampled first and the depth map is upsampled
    back (nearest), so depth quality per degree of view does not depend on the image size."""

    def __init__(self, fx: float, baseline_m: float, width: int, height: int):
        self.width, self.height = int(width), int(height)
        self.work_w = min(self.width, WORK_WIDTH)
        self.work_h = max(1, int(round(self.height * self.work_w / self.width)))
        self.fx = float(fx) * self.work_w / self.width       # focal length at the working size
        self.baseline = float(baseline_m)
        self.num_disp = int(16 * math.ceil(self.fx * self.baseline / MIN_DEPTH_M / 16.0))
        self.block_size = 5 if self.work_w >= 400 else 3
        self.max_gap = max(2, int(round(FILL_GAP_PX_AT_960 * self.work_w / 960)))
        bs = self.block_size
        speckle = max(20, int(100 * self.work_w * self.work_h / (960 * 600)))
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=self.num_disp, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
            disp12MaxDiff=1, preFilterCap=31, uniquenessRatio=10, speckleWindowSize=speckle, speckleRange=2,
            mode=cv2.StereoSGBM_MODE_SGBM_3WAY)

    def depth(self, left_gray: np.ndarray, right_gray: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres along the camera z axis, 0 = invalid."""
        if self.work_w != self.width:
            size = (self.work_w, self.work_h)
            left_gray = cv2.resize(left_gray, size, interpolation=cv2.INTER_AREA)
            right_gray = cv2.resize(right_gray, size, interpolation=cv2.INTER_AREA)
        disp = self._sgbm.compute(left_gray, right_gray).astype(np.float32) / 16.0  # < 0: invalid
        valid = disp > 0.5
        valid[:, : self.num_disp] = False
        disp, valid = fill_gaps(disp, valid, self.max_gap)
        disp = cv2.medianBlur(np.where(valid, disp, 0.0).astype(np.float32), 5)
        g = cv2.GaussianBlur(left_gray.astype(np.float32), (0, 0), 1.0)
        mean = cv2.blur(g, (7, 7))
        var = cv2.blur(g * g, (7, 7)) - mean * mean
        valid = (disp > 0.5) & (var > TEXTURE_STD_DN ** 2)
        valid[:, : self.num_disp] = False
        z = np.where(valid, self.fx * self.baseline / np.maximum(disp, 1e-3), 0.0).astype(np.float32)
        z[z > MAX_DEPTH_M] = 0.0
        if self.work_w != self.width:
            z = cv2.resize(z, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
        return z


def stereo_points(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, stride: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every `stride`-th pixel (rows and columns) with valid depth into the camera frame.
    -> (M, 3) float32 points and (M, 3) uint8 colours; pixel centres at (j + 0.5, i + 0.5)."""
    H, W = depth.shape
    i, j = np.mgrid[stride // 2:H:stride, stride // 2:W:stride]
    z = depth[i, j]
    ok = z > 0
    i, j, z = i[ok], j[ok], z[ok]
    x = (j + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (i + 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1).astype(np.float32), rgb[i, j]


def bleed_counts(stereo: np.ndarray, depth_gt: np.ndarray, labels: np.ndarray, margin_m: float = 0.5,
                 classes: tuple[int, ...] = (TRUNK, TRELLIS)) -> tuple[int, int, int]:
    """(thin pixels, of which with valid stereo depth, of which stereo depth > margin behind the truth)."""
    thin = np.isin(labels, classes) & (depth_gt > 0)
    valid = thin & (stereo > 0)
    behind = valid & (stereo > depth_gt + margin_m)
    return int(thin.sum()), int(valid.sum()), int(behind.sum())


def bleed_fraction(counts: tuple[int, int, int]) -> float:
    """Share of thin-structure pixels with valid stereo depth that lie far behind their true depth."""
    _, valid, behind = counts
    return behind / valid if valid else 0.0
