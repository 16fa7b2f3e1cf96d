"""Mapping losses (paper Sec. III-B): photometric L1 + SSIM, opacity-normalized semantic
cross-entropy (eqs. 2-3), and homoscedastic loss balancing with a pinned semantic weight (eq. 4)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..classes import IGNORE


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """(size,) normalized 1-D Gaussian; the SSIM window is its outer product with itself (INRIA
    3DGS `create_window`), applied as a row then a column pass."""
    x = torch.arange(size, dtype=torch.float32) - (size // 2)
    g = torch.exp(-(x ** 2) / (2.0 * sigma ** 2))
    return g / g.sum()


def ssim(img: torch.Tensor, ref: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H, W, 3) images with the Gaussian window g g^T of the (k,) `window`, zero
    padding (INRIA 3DGS). The window is separable, so the five local moments are blurred along
    rows and then columns in one depthwise convolution each: the same sums as the 2-D window's,
    at 2k instead of k^2 taps per pixel (on the CPU 2.4x faster at 240x150, 9x at 960x600)."""
    c = img.shape[-1]
    x = img.permute(2, 0, 1)
    y = ref.permute(2, 0, 1)
    moments = torch.cat([x, y, x * x, y * y, x * y])[None]                       # (1, 5c, H, W)
    n, k = moments.shape[1], window.to(img)
    pad = k.numel() // 2
    blur = F.conv2d(moments, k.view(1, 1, 1, -1).expand(n, 1, 1, -1), padding=(0, pad), groups=n)
    blur = F.conv2d(blur, k.view(1, 1, -1, 1).expand(n, 1, -1, 1), padding=(pad, 0), groups=n)
    mu_x, mu_y, e_xx, e_yy, e_xy = blur[0].split(c)
    sxx = e_xx - mu_x ** 2
    syy = e_yy - mu_y ** 2
    sxy = e_xy - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))
    return s.mean()


def photometric_loss(render: torch.Tensor, target: torch.Tensor, window: torch.Tensor,
                     ssim_weight: float = 0.2) -> torch.Tensor:
    """L_c = (1 - w) L1 + w (1 - SSIM), w = 0.2 (AgriGS-SLAM)."""
    l1 = (render - target).abs().mean()
    return (1.0 - ssim_weight) * l1 + ssim_weight * (1.0 - ssim(render, target, window))


def sky_opacity_loss(A: torch.Tensor, sky: torch.Tensor) -> torch.Tensor:
    """L_sky = mean over the sky pixels of the accumulated opacity A (H, W); sky: (H, W) bool.
    Zero (with a graph) if the view has no sky."""
    if not bool(sky.any()):
        return A.sum() * 0.0
    return A[sky].mean()


def depth_loss(D: torch.Tensor, A: torch.Tensor, observed_m: torch.Tensor) -> torch.Tensor:
    """L_d = mean over pixels with an observed depth d > 0 of |D - A d| / d.

    D: (H, W) composited depth sum of w z [m], A: (H, W) accumulated opacity, observed_m: (H, W)
    stereo depth [m], 0 where none. D - A d = sum of w (z - d): each Gaussian's depth is pulled to
    the observed surface in proportion to its weight in the pixel, without forcing the pixel
    opaque (a canopy pixel may stay partly transparent); relative, so a far pixel's stereo error
    (growing with the square of depth) does not dominate. Zero (with a graph) if no pixel has one."""
    valid = observed_m > 0
    if not bool(valid.any()):
        return D.sum() * 0.0
    d = observed_m[valid]
    return ((D[valid] - A[valid] * d).abs() / d).mean()


def normalized_logits(S: torch.Tensor, A: torch.Tensor, opacity_norm: bool = True,
                      eps: float = 1e-3) -> torch.Tensor:
    """Eq. 2's softmax argument: S / max(A, eps) (or S itself without opacity normalization).

    S: (H, W, C) composited logits, A: (H, W) accumulated opacity."""
    if not opacity_norm:
        return S
    return S / torch.clamp_min(A, eps)[..., None]


def semantic_loss(S: torch.Tensor, A: torch.Tensor, labels: torch.Tensor, opacity_norm: bool = True,
                  eps: float = 1e-3, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 3 with uniform class weights: mean cross-entropy of softmax(S / max(A, eps)) over the
    pixels whose label is not IGNORE. labels: (H, W) int64. Zero (with a graph) if none is.

    weights: (H, W) per-pixel factors in [0, 1] (label confidence); the sum of the weighted terms
    is still divided by the number of labelled pixels, so weights of 1 give the plain mean."""
    z = normalized_logits(S, A, opacity_norm, eps).reshape(-1, S.shape[-1])
    y = labels.reshape(-1)
    labelled = y != IGNORE
    if not bool(labelled.any()):
        return z.sum() * 0.0
    if weights is None:
        return F.cross_entropy(z, y, ignore_index=IGNORE)
    ce = F.cross_entropy(z, y, ignore_index=IGNORE, reduction="none")
    return (ce * weights.reshape(-1)).sum() / labelled.sum()


class LossBalancer(torch.nn.Module):
    """Eq. 4: L = sum_k [0.5 exp(-v_k) L_k + 0.5 v_k].

    v_photo is learnable from `v_photo_init` (0). v_sem is pinned at `v_sem` (-2.5, weight
    0.5 e^2.5 = 6.09; its 0.5 v term is a constant) unless `learn_v_sem`, when it is learnable
    from 0 like v_photo (the "learned v_sem" ablation)."""

    def __init__(self, v_photo_init: float = 0.0, v_sem: float = -2.5, learn_v_sem: bool = False):
        super().__init__()
        self.v_photo = torch.nn.Parameter(torch.tensor(float(v_photo_init)))
        self.learn_v_sem = learn_v_sem
        if learn_v_sem:
            self.v_sem = torch.nn.Parameter(torch.tensor(0.0))
        else:
            self.register_buffer("v_sem", torch.tensor(float(v_sem)))

    def forward(self, l_photo: torch.Tensor | None, l_sem: torch.Tensor | None) -> torch.Tensor:
        """l_photo None: a semantics-only step (a replayed view), which leaves v_photo alone."""
        total = 0.0 if l_photo is None else 0.5 * torch.exp(-self.v_photo) * l_photo + 0.5 * self.v_photo
        if l_sem is not None:
            total = total + 0.5 * torch.exp(-self.v_sem) * l_sem + 0.5 * self.v_sem
        return total

    def weights(self) -> dict[str, float]:
        """The current weights 0.5 exp(-v_k)."""
        return {"photo": float(0.5 * torch.exp(-self.v_photo.detach())),
                "sem": float(0.5 * torch.exp(-self.v_sem.detach()))}
