"""Front-to-back alpha compositing of depth-sorted tile lists, forward and hand-written backward.

Per pixel p (centre (j + 0.5, i + 0.5)) and Gaussian g of its tile's list, in depth order::

    delta = mean2d_g - p                                   (pixels)
    sigma = 1/2 (a dx^2 + c dy^2) + b dx dy                (conic (a, b, c))
    alpha = min(alpha_max, o_g exp(-sigma))
    skip the pair if sigma < 0 or alpha < 1/255
    stop (excluding g) if T (1 - alpha) <= 1e-4            (gsplat's exclusive rule)
    w = alpha T;  out += w * feat_g;  T *= 1 - alpha

``feat`` packs every composited channel of a Gaussian (colour, semantic logits, camera depth), so one
pass renders them all; the output ``alpha`` is ``1 - T_final`` (= sum of w, exactly in real arithmetic).

Two schedules compute exactly the same pairs in the same per-pixel order:

- ``"tiles"`` (CPU): one thread per tile walks the tile's list once, and for each Gaussian visits only
  the pixel centres inside its opacity-aware ellipse (row spans solved from the conic), so pairs that
  cannot reach alpha = 1/255 are never evaluated. Per-pixel state lives in the output buffers (one
  tile is L1-resident); the tile stops when all its pixels are saturated. The backward pass walks the
  list back to front from the tile's last contributor, accumulates each Gaussian's gradient over the
  tile in registers and adds it with one set of atomics per (Gaussian, tile).
- ``"pixels"`` (CUDA): one thread per pixel walks its tile's whole list (gsplat without shared
  memory); the backward pass starts at the pixel's last contributor and adds per-pair atomics.
"""

from dataclasses import dataclass

import taichi as ti
import torch

from .raster_project import ALPHA_MIN, TILE, span_sigma

T_MIN = 1e-4
"""Compositing stops before a pair that would bring the transmittance to or below this."""

_f32_1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
_f32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
_f32_3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_i32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

SCHEDULES = ("tiles", "pixels")


@dataclass
class CompositeStats:
    """Work counters of one render (for benchmarks): Gaussian-pixel pairs whose alpha was evaluated,
    per tile. ``tile_pairs_backward`` is filled when the backward pass runs."""

    n_intersections: int
    tile_pairs_forward: torch.Tensor
    tile_pairs_backward: torch.Tensor

    @property
    def pairs_forward(self) -> int:
        return int(self.tile_pairs_forward.sum())

    @property
    def pairs_backward(self) -> int:
        return int(self.tile_pairs_backward.sum())


@ti.func
def _pair_alpha(mx, my, ca, cb, cc, o, px, py, alpha_max):
    """Gaussian falloff at pixel centre (px, py): returns (dx, dy, sigma, vis = exp(-sigma), alpha)."""
    dx = mx - px
    dy = my - py
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    vis = ti.exp(-sigma)
    return dx, dy, sigma, vis, ti.min(alpha_max, o * vis)


@ti.func
def _row_span(mx, my, ca, cb, cc, s_span, i, c_lo, c_hi):
    """Columns [lo, hi] of row i whose pixel centres lie in ``sigma <= s_span``, within [c_lo, c_hi].

    Solves 1/2 a dx^2 + b dy dx + 1/2 c dy^2 = s_span for dx at dy = (i + 0.5) - my.
    """
    dy = (i + 0.5) - my
    disc = cb * cb * dy * dy - ca * (cc * dy * dy - 2.0 * s_span)
    lo = c_hi + 1
    hi = c_hi
    if disc >= 0.0:
        h = ti.sqrt(disc) / ca
        xc = mx - cb * dy / ca
        # Clamp in float before the int cast: spans of Gaussians far off screen are huge.
        lo = ti.cast(ti.ceil(ti.math.clamp(xc - h - 0.5, c_lo * 1.0, c_hi + 1.0)), ti.i32)
        hi = ti.cast(ti.floor(ti.math.clamp(xc + h - 0.5, c_lo - 1.0, c_hi * 1.0)), ti.i32)
    return lo, hi


@ti.func
def _tile_bounds(tile, tiles_x, height, width):
    i0 = (tile // tiles_x) * TILE
    j0 = (tile % tiles_x) * TILE
    return i0, ti.min(i0 + TILE, height), j0, ti.min(j0 + TILE, width)


@ti.func
def _load_features(feats: ti.template(), g, F: ti.template()):
    return ti.Vector([feats[g, f] for f in ti.static(range(F))], ti.f32)


@ti.func
def _pair_backward(t_after, t_final, alpha, vis, o, alpha_max, fv, buf, v_f, v_a_out, ra):
    """Gradients of one contributing pair, walking back to front.

    Args: t_after = transmittance behind the Gaussian; buf = sum of w * feat of the Gaussians behind
    it; v_f / v_a_out = upstream gradients of the pixel's features / alpha (= 1 - T_final).
    Returns (T in front of the Gaussian, updated buf, dL/dfeat, dL/dsigma, dL/dopacity).
    """
    t = t_after * ra
    w = alpha * t
    # d out_f / d alpha = feat_f T - (sum behind w feat_f) / (1 - alpha); d(1 - T_final)/d alpha =
    # T_final / (1 - alpha).
    v_alpha = v_a_out * t_final * ra + (fv * t - buf * ra).dot(v_f)
    v_sigma = 0.0
    v_o = 0.0
    # Where alpha is clamped at alpha_max it does not depend on sigma or o (gsplat's rule).
    if o * vis <= alpha_max:
        v_sigma = -o * vis * v_alpha
        v_o = vis * v_alpha
    return t, buf + w * fv, w * v_f, v_sigma, v_o


@ti.kernel
def _fwd_tiles(
    means2d: _f32_2,
    conics: _f32_2,
    opacities: _f32_1,
    feats: _f32_2,
    rects: _i32_2,
    gauss_ids: _i32_1,
    tile_offsets: _i32_1,
    tiles_x: ti.i32,
    alpha_max: ti.f32,
    render: _f32_3,
    t_final: _f32_2,
    last: _i32_2,
    pairs: _i32_1,
    F: ti.template(),
):
    height, width = render.shape[0], render.shape[1]
    ti.loop_config(block_dim=1)  # tiles have very uneven cost: hand them out one at a time
    for tile in range(tile_offsets.shape[0] - 1):
        i0, i1, j0, j1 = _tile_bounds(tile, tiles_x, height, width)
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            t_final[i, j] = 1.0
            last[i, j] = -1
            for f in ti.static(range(F)):
                render[i, j, f] = 0.0
        remaining = (i1 - i0) * (j1 - j0)
        n_eval = 0
        for k in range(tile_offsets[tile], tile_offsets[tile + 1]):
            if remaining == 0:
                break
            g = gauss_ids[k]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            s_span = span_sigma(o)
            fv = _load_features(feats, g, F)
            c_lo, c_hi = ti.max(rects[g, 0], j0), ti.min(rects[g, 2], j1 - 1)
            for i in range(ti.max(rects[g, 1], i0), ti.min(rects[g, 3], i1 - 1) + 1):
                lo, hi = _row_span(mx, my, ca, cb, cc, s_span, i, c_lo, c_hi)
                for j in range(lo, hi + 1):
                    t = t_final[i, j]
                    if t > 0.0:  # a negative T marks a pixel that already stopped
                        n_eval += 1
                        _, _, sigma, _, alpha = _pair_alpha(
                            mx, my, ca, cb, cc, o, j + 0.5, i + 0.5, alpha_max
                        )
                        if sigma >= 0.0 and alpha >= ALPHA_MIN:
                            next_t = t * (1.0 - alpha)
                            if next_t <= T_MIN:
                                t_final[i, j] = -t
                                remaining -= 1
                            else:
                                w = alpha * t
                                for f in ti.static(range(F)):
                                    render[i, j, f] += w * fv[f]
                                t_final[i, j] = next_t
                                last[i, j] = k
        pairs[tile] = n_eval
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            t_final[i, j] = ti.abs(t_final[i, j])


@ti.kernel
def _bwd_tiles(
    means2d: _f32_2,
    conics: _f32_2,
    opacities: _f32_1,
    feats: _f32_2,
    rects: _i32_2,
    gauss_ids: _i32_1,
    tile_offsets: _i32_1,
    tiles_x: ti.i32,
    alpha_max: ti.f32,
    t_final: _f32_2,
    last: _i32_2,
    v_render: _f32_3,
    v_alpha: _f32_2,
    t_cur: _f32_2,
    buf: _f32_3,
    v_means2d: _f32_2,
    v_conics: _f32_2,
    v_opacities: _f32_1,
    v_feats: _f32_2,
    pairs: _i32_1,
    F: ti.template(),
):
    height, width = t_final.shape[0], t_final.shape[1]
    ti.loop_config(block_dim=1)
    for tile in range(tile_offsets.shape[0] - 1):
        i0, i1, j0, j1 = _tile_bounds(tile, tiles_x, height, width)
        start = tile_offsets[tile]
        k_hi = start - 1
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            t_cur[i, j] = t_final[i, j]
            for f in ti.static(range(F)):
                buf[i, j, f] = 0.0
            k_hi = ti.max(k_hi, last[i, j])
        n_eval = 0
        for kk in range(k_hi - start + 1):
            k = k_hi - kk
            g = gauss_ids[k]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            s_span = span_sigma(o)
            fv = _load_features(feats, g, F)
            acc_f = ti.Vector.zero(ti.f32, F)
            acc_c = ti.math.vec3(0.0)
            acc_m = ti.math.vec2(0.0)
            acc_o = 0.0
            touched = 0
            c_lo, c_hi = ti.max(rects[g, 0], j0), ti.min(rects[g, 2], j1 - 1)
            for i in range(ti.max(rects[g, 1], i0), ti.min(rects[g, 3], i1 - 1) + 1):
                lo, hi = _row_span(mx, my, ca, cb, cc, s_span, i, c_lo, c_hi)
                for j in range(lo, hi + 1):
                    if k <= last[i, j]:
                        n_eval += 1
                        dx, dy, sigma, vis, alpha = _pair_alpha(
                            mx, my, ca, cb, cc, o, j + 0.5, i + 0.5, alpha_max
                        )
                        if sigma >= 0.0 and alpha >= ALPHA_MIN:
                            touched = 1
                            b = ti.Vector([buf[i, j, f] for f in ti.static(range(F))], ti.f32)
                            v_f = ti.Vector([v_render[i, j, f] for f in ti.static(range(F))], ti.f32)
                            t, b, d_f, v_sigma, v_o = _pair_backward(
                                t_cur[i, j], t_final[i, j], alpha, vis, o, alpha_max, fv, b, v_f,
                                v_alpha[i, j], 1.0 / (1.0 - alpha),
                            )
                            t_cur[i, j] = t
                            for f in ti.static(range(F)):
                                buf[i, j, f] = b[f]
                            acc_f += d_f
                            acc_o += v_o
                            acc_c += v_sigma * ti.math.vec3(0.5 * dx * dx, dx * dy, 0.5 * dy * dy)
                            acc_m += v_sigma * ti.math.vec2(ca * dx + cb * dy, cb * dx + cc * dy)
            if touched:
                v_means2d[g, 0] += acc_m[0]
                v_means2d[g, 1] += acc_m[1]
                for d in ti.static(range(3)):
                    v_conics[g, d] += acc_c[d]
                v_opacities[g] += acc_o
                for f in ti.static(range(F)):
                    v_feats[g, f] += acc_f[f]
        pairs[tile] = n_eval


@ti.kernel
def _fwd_pixels(
    means2d: _f32_2,
    conics: _f32_2,
    opacities: _f32_1,
    feats: _f32_2,
    gauss_ids: _i32_1,
    tile_offsets: _i32_1,
    tiles_x: ti.i32,
    alpha_max: ti.f32,
    render: _f32_3,
    t_final: _f32_2,
    last: _i32_2,
    pairs: _i32_1,
    F: ti.template(),
):
    for i, j in ti.ndrange(render.shape[0], render.shape[1]):
        tile = (i // TILE) * tiles_x + j // TILE
        t = 1.0
        acc = ti.Vector.zero(ti.f32, F)
        cur = -1
        n_eval = 0
        for k in range(tile_offsets[tile], tile_offsets[tile + 1]):
            g = gauss_ids[k]
            n_eval += 1
            _, _, sigma, _, alpha = _pair_alpha(
                means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2],
                opacities[g], j + 0.5, i + 0.5, alpha_max,
            )
            if sigma < 0.0 or alpha < ALPHA_MIN:
                continue
            next_t = t * (1.0 - alpha)
            if next_t <= T_MIN:
                break
            acc += alpha * t * _load_features(feats, g, F)
            t = next_t
            cur = k
        for f in ti.static(range(F)):
            render[i, j, f] = acc[f]
        t_final[i, j] = t
        last[i, j] = cur
        pairs[tile] += n_eval


@ti.kernel
def _bwd_pixels(
    means2d: _f32_2,
    conics: _f32_2,
    opacities: _f32_1,
    feats: _f32_2,
    gauss_ids: _i32_1,
    tile_offsets: _i32_1,
    tiles_x: ti.i32,
    alpha_max: ti.f32,
    t_final: _f32_2,
    last: _i32_2,
    v_render: _f32_3,
    v_alpha: _f32_2,
    v_means2d: _f32_2,
    v_conics: _f32_2,
    v_opacities: _f32_1,
    v_feats: _f32_2,
    pairs: _i32_1,
    F: ti.template(),
):
    for i, j in ti.ndrange(t_final.shape[0], t_final.shape[1]):
        tile = (i // TILE) * tiles_x + j // TILE
        start = tile_offsets[tile]
        t_fin = t_final[i, j]
        t = t_fin
        b = ti.Vector.zero(ti.f32, F)
        v_f = ti.Vector([v_render[i, j, f] for f in ti.static(range(F))], ti.f32)
        v_a = v_alpha[i, j]
        k_last = last[i, j]
        n_eval = 0
        for kk in range(k_last - start + 1):
            k = k_last - kk
            g = gauss_ids[k]
            n_eval += 1
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            dx, dy, sigma, vis, alpha = _pair_alpha(
                means2d[g, 0], means2d[g, 1], ca, cb, cc, o, j + 0.5, i + 0.5, alpha_max
            )
            if sigma < 0.0 or alpha < ALPHA_MIN:
                continue
            t, b, d_f, v_sigma, v_o = _pair_backward(
                t, t_fin, alpha, vis, o, alpha_max, _load_features(feats, g, F), b, v_f, v_a,
                1.0 / (1.0 - alpha),
            )
            for f in ti.static(range(F)):
                v_feats[g, f] += d_f[f]
            v_opacities[g] += v_o
            v_conics[g, 0] += v_sigma * 0.5 * dx * dx
            v_conics[g, 1] += v_sigma * dx * dy
            v_conics[g, 2] += v_sigma * 0.5 * dy * dy
            v_means2d[g, 0] += v_sigma * (ca * dx + cb * dy)
            v_means2d[g, 1] += v_sigma * (cb * dx + cc * dy)
        pairs[tile] += n_eval


class Composite(torch.autograd.Function):
    """Differentiable compositing; see :func:`composite`."""

    @staticmethod
    def forward(
        ctx, means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, tiles_x, width,
        height, alpha_max, schedule, stats, means2d_grad,
    ):
        dev = means2d.device
        n_feat = feats.shape[1]
        render = torch.zeros((height, width, n_feat), dtype=torch.float32, device=dev)
        t_final = torch.ones((height, width), dtype=torch.float32, device=dev)
        last = torch.full((height, width), -1, dtype=torch.int32, device=dev)
        if gauss_ids.numel() > 0:
            if schedule == "tiles":
                _fwd_tiles(
                    means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, tiles_x,
                    alpha_max, render, t_final, last, stats.tile_pairs_forward, n_feat,
                )
            else:
                _fwd_pixels(
                    means2d, conics, opacities, feats, gauss_ids, tile_offsets, tiles_x,
                    alpha_max, render, t_final, last, stats.tile_pairs_forward, n_feat,
                )
        ctx.save_for_backward(
            means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, t_final, last
        )
        ctx.config = (tiles_x, alpha_max, schedule, stats, means2d_grad)
        ctx.mark_non_differentiable(t_final)
        return render, 1.0 - t_final

    @staticmethod
    def backward(ctx, v_render, v_alpha):
        means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, t_final, last = (
            ctx.saved_tensors
        )
        tiles_x, alpha_max, schedule, stats, means2d_grad = ctx.config
        n_feat = feats.shape[1]
        v_means2d = torch.zeros_like(means2d)
        v_conics = torch.zeros_like(conics)
        v_opacities = torch.zeros_like(opacities)
        v_feats = torch.zeros_like(feats)
        if gauss_ids.numel() > 0:
            v_render = v_render.contiguous()
            v_alpha = v_alpha.contiguous()
            stats.tile_pairs_backward.zero_()
            if schedule == "tiles":
                _bwd_tiles(
                    means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, tiles_x,
                    alpha_max, t_final, last, v_render, v_alpha,
                    torch.empty_like(t_final), torch.empty_like(v_render),
                    v_means2d, v_conics, v_opacities, v_feats, stats.tile_pairs_backward, n_feat,
                )
            else:
                _bwd_pixels(
                    means2d, conics, opacities, feats, gauss_ids, tile_offsets, tiles_x,
                    alpha_max, t_final, last, v_render, v_alpha,
                    v_means2d, v_conics, v_opacities, v_feats, stats.tile_pairs_backward, n_feat,
                )
        means2d_grad.add_(v_means2d)
        return (v_means2d, v_conics, v_opacities, v_feats) + (None,) * 10


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    feats: torch.Tensor,
    rects: torch.Tensor,
    gauss_ids: torch.Tensor,
    tile_offsets: torch.Tensor,
    tiles_x: int,
    width: int,
    height: int,
    alpha_max: float,
    schedule: str,
    stats: CompositeStats,
    means2d_grad: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite the binned Gaussians front to back.

    Args: means2d (N,2) px, conics (N,3), opacities (N,), feats (N,F) channels to composite; rects
    (N,4) int32 pixel boxes; gauss_ids (M,) int32 and tile_offsets (n_tiles+1,) int32 from the
    binning; schedule "tiles" or "pixels"; stats receives the pair counters; means2d_grad (N,2) gets
    dL/dmeans2d added during backward (it is not a graph input).

    Returns ``(render (H,W,F), alpha (H,W) = 1 - T_final)``, differentiable w.r.t. means2d, conics,
    opacities and feats.
    """
    return Composite.apply(
        means2d, conics, opacities, feats, rects, gauss_ids, tile_offsets, tiles_x, width, height,
        alpha_max, schedule, stats, means2d_grad,
    )
