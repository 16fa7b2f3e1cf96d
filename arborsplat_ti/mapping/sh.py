"""Real spherical harmonics colour (INRIA 3DGS `sh_utils.py` constants and conventions).

Colour = max(0, 0.5 + sum_k SH_k(d) * c_k) with d the unit direction from the camera centre to
the Gaussian; degree 0 reduces to 0.5 + C0 * f_dc, the PLY's `f_dc` convention.
"""
from __future__ import annotations

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
      0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_rest(degree: int) -> int:
    """Coefficients per channel beyond the DC term: 0, 3, 8, 15."""
    return (degree + 1) ** 2 - 1


def rgb_to_dc(rgb: torch.Tensor) -> torch.Tensor:
    """Colour in [0, 1] -> DC coefficient (inverse of degree-0 evaluation)."""
    return (rgb - 0.5) / C0


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """(N, 3) unit directions -> (N, (degree+1)^2) basis values, INRIA ordering and signs."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy), C3[1] * xy * z, C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy), C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_colors(sh_dc: torch.Tensor, sh_rest: torch.Tensor, means: torch.Tensor,
                cam_center: torch.Tensor) -> torch.Tensor:
    """(N, 3) DC and (N, K, 3) rest coefficients -> (N, 3) colours seen from `cam_center` (3,)."""
    degree = {0: 0, 3: 1, 8: 2, 15: 3}[sh_rest.shape[1]]
    if degree == 0:
        return torch.clamp_min(0.5 + C0 * sh_dc, 0.0)
    dirs = means - cam_center[None, :]
    dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-9)
    basis = sh_basis(degree, dirs)                                  # (N, (d+1)^2)
    coeffs = torch.cat([sh_dc[:, None, :], sh_rest], dim=1)         # (N, (d+1)^2, 3)
    return torch.clamp_min(0.5 + (basis[:, :, None] * coeffs).sum(dim=1), 0.0)
