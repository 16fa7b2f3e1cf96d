"""Brute-force splat renderer in plain torch (use float64): the oracle for ``kernels.rasterize``.

Every Gaussian is evaluated at every pixel, with no tiles and no extents, under the same image
formation rules (ARCHITECTURE "Image formation", gsplat "classic"):

- EWA projection, Jacobian x/z and y/z clamped to [-(c/f + 0.3 t), (size - c)/f + 0.3 t] with
  t = size / (2 f) (zero gradient through a clamped coordinate, as torch.clamp gives), the projected
  mean unclamped; 2D covariance + eps2d I; Gaussians with camera z outside [near, far] are dropped;
- pixel centres (j + 0.5, i + 0.5); sigma = 1/2 (a dx^2 + c dy^2) + b dx dy with conic (a, b, c);
  alpha = min(alpha_max, o exp(-sigma)) (torch.clamp: no gradient where clamped);
- front to back by camera z; a pair with sigma < 0 or alpha < 1/255 is skipped;
- early stop, gsplat's exclusive rule: at the first non-skipped pair whose next transmittance
  T (1 - alpha) is <= 1e-4, that pair and every later one are dropped;
- w = alpha T; colour = sum w c + T_final background; logits S = sum w s; A = sum w; depth = sum w z.

Gradients come from torch autograd. Memory is O(H W N): for test scenes only.
"""
from __future__ import annotations

import torch


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N,4) wxyz (any norm) -> (N,3,3) rotations of the normalised quaternions."""
    w, x, y, z = (quats / quats.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def project(means, quats, scales, viewmat, K, width, height, eps2d):
    """Returns (means2d (N,2), conics (N,3) as (a, b, c), z (N,), tx/z and ty/z before clamping)."""
    dtype = means.dtype
    viewmat = viewmat.to(dtype)
    K = K.to(dtype)
    rot = quat_to_rotmat(quats)
    m = rot * scales[:, None, :]  # R diag(s)
    cov3d = m @ m.transpose(1, 2)
    r_cw, t_cw = viewmat[:3, :3], viewmat[:3, 3]
    mean_c = means @ r_cw.T + t_cw
    cov_c = r_cw @ cov3d @ r_cw.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = mean_c.unbind(-1)
    # Dropped Gaussians (z outside [near, far]) get z = 1 so that nothing below is inf or NaN.
    z = torch.where(z > 0, z, torch.ones_like(z))
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    xr, yr = x / z, y / z
    txr = torch.clamp(xr, -(cx / fx + 0.3 * tan_fovx), (width - cx) / fx + 0.3 * tan_fovx)
    tyr = torch.clamp(yr, -(cy / fy + 0.3 * tan_fovy), (height - cy) / fy + 0.3 * tan_fovy)
    zero = torch.zeros_like(z)
    jac = torch.stack(
        [
            torch.stack([fx / z, zero, -fx * txr / z], -1),
            torch.stack([zero, fy / z, -fy * tyr / z], -1),
        ],
        -2,
    )
    cov2d = jac @ cov_c @ jac.transpose(1, 2) + eps2d * torch.eye(2, dtype=dtype)
    inv = torch.linalg.inv(cov2d)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    return means2d, conics, mean_c[:, 2], xr, yr


def render(means, quats, scales, opacities, colors, logits, viewmat, K, width, height,
           near=0.01, far=1e10, alpha_max=0.99, eps2d=0.3, background=None):
    """Brute-force render. Returns a dict: color (H,W,3), logits (H,W,C) or None, alpha (H,W),
    depth (H,W), means2d (N,2) (non-leaf, ``retain_grad`` when it requires grad), contributing (N,) bool (some pair
    kept), n_stopped (pixels that hit the early stop), n_clamped (kept pairs whose alpha was clamped
    at alpha_max), xr / yr (N,) x/z and y/z of each mean."""
    dtype = means.dtype
    means2d, conics, z, xr, yr = project(means, quats, scales, viewmat, K, width, height, eps2d)
    if means2d.requires_grad:
        means2d.retain_grad()
    in_range = (z >= near) & (z <= far)
    order = torch.argsort(torch.where(in_range, z, torch.full_like(z, float("inf"))))
    order = order[in_range[order]]

    jj, ii = torch.meshgrid(torch.arange(width, dtype=dtype), torch.arange(height, dtype=dtype),
                            indexing="xy")
    px = (jj + 0.5).reshape(-1, 1)
    py = (ii + 0.5).reshape(-1, 1)
    mu = means2d[order]
    a, b, c = conics[order].unbind(-1)
    dx = mu[:, 0][None] - px  # (P, Nv) mean minus pixel centre
    dy = mu[:, 1][None] - py
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    unclamped = opacities[order][None] * torch.exp(-sigma)
    alpha = torch.clamp(unclamped, max=alpha_max)
    with torch.no_grad():
        include = (sigma >= 0) & (alpha >= 1.0 / 255.0)
        t_next = torch.cumprod(1 - torch.where(include, alpha, torch.zeros_like(alpha)), dim=1)
        stop = include & (t_next <= 1e-4)
        keep = include & (torch.cumsum(stop.to(torch.int64), dim=1) == 0)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1 - alpha, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    w = alpha * t_excl
    t_final = t_incl[:, -1] if t_incl.shape[1] > 0 else torch.ones(px.shape[0], dtype=dtype)

    def image(values):
        return (w @ values).reshape(height, width, -1)

    color = image(colors[order])
    if background is not None:
        color = color + t_final.reshape(height, width, 1) * background.to(dtype)
    contributing = torch.zeros(means.shape[0], dtype=torch.bool)
    contributing[order] = keep.any(dim=0)
    return {
        "color": color,
        "logits": None if logits is None else image(logits[order]),
        "alpha": w.sum(dim=1).reshape(height, width),
        "depth": image(z[order][:, None])[..., 0],
        "means2d": means2d,
        "contributing": contributing,
        "n_stopped": int(stop.any(dim=1).sum()),
        "n_clamped": int((keep & (unclamped > alpha_max)).sum()),
        "xr": xr.detach(),
        "yr": yr.detach(),
    }
