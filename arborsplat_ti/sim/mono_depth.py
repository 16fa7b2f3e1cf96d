"""Monocular depth as a Depth Anything-like network gives it: relative inverse depth.

inv = a / z_gt + b per frame, with an unknown affine (a log-uniform in [0.5, 2], b in
[0.005, 0.05] * a, so every value is positive), times a smooth low-frequency distortion of up to
±6 % (a random 4×3 control grid, bicubically upsampled), then a slight edge blur (σ = 0.7 px,
normalised over non-sky pixels, so nothing bleeds into the sky). It is exactly 0 where the ray
hits nothing (sky) and positive everywhere else. It stays sharp at thin structures (unlike stereo
depth), which the fusion's overshoot gate relies on.
"""
from __future__ import annotations

import cv2
import numpy as np


def mono_inverse_depth(depth_gt: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 relative inverse depth, 0 = no value (sky)."""
    H, W = depth_gt.shape
    valid = depth_gt > 0
    a = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    b = a * float(rng.uniform(0.005, 0.05))
    inv = np.where(valid, a / np.maximum(depth_gt, 1e-3) + b, 0.0).astype(np.float32)
    grid = rng.uniform(-1.0, 1.0, (3, 4)).astype(np.float32)
    field = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    inv *= 1.0 + 0.06 * np.clip(field, -1.0, 1.0)
    w = valid.astype(np.float32)
    num = cv2.GaussianBlur(inv * w, (0, 0), 0.7)
    den = cv2.GaussianBlur(w, (0, 0), 0.7)
    out = np.where(valid, num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)
