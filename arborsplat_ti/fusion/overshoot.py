"""Overshoot gate (paper Sec. III-D): trunk observations behind the monocular surface are dropped.

Stereo depth on thin structures often comes from the surface behind them, so a trunk pixel's
stereo point can land on the ground or the canopy behind the row. Monocular depth keeps the
trunk's own edges but is relative: an inverse depth with an unknown affine. Per keyframe it is
mapped to the stereo depths by a trimmed least-squares fit *in inverse depth*,

    m(u) ≈ a / z_stereo(u) + b,

over the pixels that have both (evenly strided to at most `max_samples`): fit, keep the
(1 - trim_fraction) share of all samples with the smallest absolute residual, refit, for
`iterations` rounds (least trimmed squares by concentration steps). The estimated surface depth
at a pixel is z_mono = a / (m - b). A trunk observation (its posterior's argmax is trunk) is
discarded when its stereo depth z exceeds z_mono + t.

Where the monocular depth has no value (sky, m = 0) or maps beyond infinity (m <= b), the
surface is taken as infinitely far and nothing is discarded. A keyframe without both depth
images, with fewer than `min_pixels` common pixels, or whose fit is not increasing in 1/z
(a <= 0) gets no fit, and its observations pass ungated (counted in the keyframe stats).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MonoAffine:
    """m ≈ a / z + b between monocular inverse depth m and metric depth z."""

    a: float
    b: float
    n_samples: int      # pixels with both depths used for the fit
    n_inliers: int      # kept by the last trimming step
    rmse: float         # residual RMS over the inliers, in monocular units

    def surface_depth(self, mono: np.ndarray) -> np.ndarray:
        """Monocular values -> metric depth [m]; inf where there is no value or it maps beyond infinity."""
        m = np.asarray(mono, np.float64)
        inv = (m - self.b) / self.a
        with np.errstate(divide="ignore"):
            return np.where((m > 0) & (inv > 0), 1.0 / np.where(inv > 0, inv, 1.0), np.inf)


def fit_mono_affine(mono_inv_depth: np.ndarray, stereo_depth: np.ndarray, trim_fraction: float = 0.2,
                    iterations: int = 3, min_pixels: int = 50, max_samples: int = 20000) -> MonoAffine | None:
    """Trimmed least-squares affine fit of monocular inverse depth to stereo inverse depth.

    mono_inv_depth, stereo_depth: (H, W), 0 = no value. Returns None when no usable fit exists."""
    m = np.asarray(mono_inv_depth, np.float64).reshape(-1)
    z = np.asarray(stereo_depth, np.float64).reshape(-1)
    if m.shape != z.shape:
        raise ValueError(f"monocular {np.shape(mono_inv_depth)} and stereo {np.shape(stereo_depth)} depth differ in shape")
    if not 0.0 <= trim_fraction < 1.0:
        raise ValueError(f"trim_fraction must be in [0, 1), got {trim_fraction}")
    idx = np.flatnonzero((m > 0) & (z > 0) & np.isfinite(m) & np.isfinite(z))
    if len(idx) < max(min_pixels, 2):
        return None
    if len(idx) > max_samples:
        idx = idx[np.linspace(0, len(idx) - 1, max_samples).astype(np.int64)]
    x, y = 1.0 / z[idx], m[idx]
    A = np.stack([x, np.ones_like(x)], axis=1)
    keep = np.ones(len(x), bool)
    for it in range(iterations + 1):
        (a, b), *_ = np.linalg.lstsq(A[keep], y[keep], rcond=None)
        if it == iterations:
            break
        res = np.abs(y - (a * x + b))
        keep = res <= np.quantile(res, 1.0 - trim_fraction)
    if not (np.isfinite(a) and a > 0):
        return None
    rmse = float(np.sqrt(np.mean((y[keep] - (a * x[keep] + b)) ** 2)))
    return MonoAffine(float(a), float(b), int(len(x)), int(keep.sum()), rmse)


def overshoot_discard(z_stereo: np.ndarray, mono_at_point: np.ndarray, is_trunk: np.ndarray,
                      affine: MonoAffine | None, t_m: float = 0.5) -> np.ndarray:
    """(M,) bool: trunk observations whose stereo depth lies more than t_m behind the monocular surface."""
    is_trunk = np.asarray(is_trunk, bool)
    if affine is None:
        return np.zeros(is_trunk.shape, bool)
    out = np.zeros(is_trunk.shape, bool)
    sel = np.flatnonzero(is_trunk)
    out[sel] = np.asarray(z_stereo, np.float64)[sel] > affine.surface_depth(np.asarray(mono_at_point)[sel]) + t_m
    return out
