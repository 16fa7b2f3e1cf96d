"""Front-to-back alpha compositing of depth-sorted tile lists, forward and hand-written backward.

Per pixel p (centre (j + 0.5, i + 0.5)) and Gaussian g of its tile's list, in depth order::

    delta = mean2d_g - p                                   (pixels)
    sigma = 1/2 (a dx^2 + c dy^2) + b dx dy                (conic (a, b, c))
    alpha = min(alpha_max, o_g exp(-sigma))
    skip the pair if sigma < 0 or alpha < 1/255
    stop (excluding g) if T (1 - alpha) <= 1e-4            (gsplat's exclusive rule)
    w = alpha T;  out += w * feat_g;  T *= 1 - alpha

``feat`` is every composited channel of a Gaussian: colour (3), semantic logits (C, possibly 0) and
camera depth (1), F = C + 4 values rendered in one pass. The output ``alpha`` is 1 - T_final (= sum
of w in exact arithmetic) and the colour gets T_final * background (a constant). The last
contributing list index of each pixel is kept for the backward.

Backward, also front to back (no division by 1 - alpha to undo T): with v the upstream gradient of
the pixel's features, P = v . out and Q = sum over earlier pairs of w (v . feat),

    dL/dalpha_g = T (v . feat_g) - (P - Q - w_g v . feat_g) / (1 - alpha_g)
                  + dL/dA T_final / (1 - alpha_g)

(the middle term is the features behind g, whose transmittance alpha_g scales; the background
enters as dL/dA -= background . dL/dcolour). Where alpha is clamped at alpha_max it depends on
neither sigma nor opacity (gsplat's rule).

Two schedules composite the same pairs in the same per-pixel order (same image; gradients equal up
to the order of float sums):

- ``"tiles"`` (CPU): one thread per tile walks the tile's list once and, for each Gaussian, visits
  only the pixel centres inside its opacity-aware ellipse (row spans solved from the conic), so pairs
  that cannot reach alpha = 1/255 are never evaluated. Per-pixel state lives in the output buffers
  (a tile is cache-resident); a tile stops once all its pixels are saturated. The backward walks the
  list up to the tile's last contributor, sums each Gaussian's gradient over the tile in registers
  and stores it as the intersection's row; one serial pass adds each Gaussian's rows (no atomics,
  so the CPU's gradients do not depend on thread timing).
- ``"pixels"`` (CUDA): one thread per pixel, numbered tile by tile so that a warp shares a list,
  walks its tile's whole list (gsplat without shared memory); the backward stops at the pixel's last
  contributor and adds per-pair atomics.
"""

from dataclasses import dataclass

import taichi as ti
import torch

from .raster_project import ALPHA_MIN, TILE, span_sigma

T_MIN = 1e-4
"""Compositing stops before a pair that would bring the transmittance to or below this."""

SCHEDULES = ("tiles", "pixels")

_f32_1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
_f32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
_f32_3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_i32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)


@dataclass
class CompositeStats:
    """Work counters of one render (for benchmarks): Gaussian-pixel pairs whose alpha was evaluated,
    per tile. ``tile_pairs_backward`` is filled when the backward pass runs."""

    n_intersections: int
    tile_pairs_forward: torch.Tensor
    tile_pairs_backward: torch.Tensor

    @classmethod
    def zeros(cls, n_intersections: int, n_tiles: int, device: torch.device) -> "CompositeStats":
        """Counters of a render with ``n_intersections`` (tile, Gaussian) pairs over ``n_tiles``."""
        return cls(n_intersections, torch.zeros(n_tiles, dtype=torch.int32, device=device),
                   torch.zeros(n_tiles, dtype=torch.int32, device=device))

    @property
    def pairs_forward(self) -> int:
        return int(self.tile_pairs_forward.sum())

    @property
    def pairs_backward(self) -> int:
        return int(self.tile_pairs_backward.sum())


# --- feature vectors: colour (3) | logits (C) | depth (1), packed as the last axis of one array
# ((N, F) per Gaussian, (H, W, F) per pixel) so that a pair's F channels are adjacent in memory ---

@ti.func
def _load(arr: ti.template(), g, F: ti.template()):
    """The F channels of row g of an (N, F) array."""
    fv = ti.Vector.zero(ti.f32, F)
    for f in ti.static(range(F)):
        fv[f] = arr[g, f]
    return fv


@ti.func
def _load_pixel(img: ti.template(), i, j, F: ti.template()):
    """The F channels of pixel (i, j) of an (H, W, F) array."""
    fv = ti.Vector.zero(ti.f32, F)
    for f in ti.static(range(F)):
        fv[f] = img[i, j, f]
    return fv


@ti.func
def _store_pixel(img: ti.template(), i, j, fv, F: ti.template()):
    for f in ti.static(range(F)):
        img[i, j, f] = fv[f]


@ti.func
def _atomic_add_row(arr: ti.template(), g, fv, F: ti.template()):
    for f in ti.static(range(F)):
        arr[g, f] += fv[f]


# --- per-pair math shared by both schedules ---

@ti.func
def _pair_alpha(mx, my, ca, cb, cc, o, px, py, alpha_max):
    """Gaussian falloff at pixel centre (px, py): returns (dx, dy, sigma, vis = exp(-sigma), alpha)."""
    dx = mx - px
    dy = my - py
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    vis = ti.exp(-sigma)
    return dx, dy, sigma, vis, ti.min(alpha_max, o * vis)


@ti.func
def _pair_grad(t, q, p, v_a_tf, alpha, vis, o, alpha_max, d):
    """Gradient of one contributing pair, front to back.

    Args: t transmittance in front of the Gaussian; q = sum of w (v . feat) of the pairs in front;
    p = v . out of the pixel; v_a_tf = dL/dA * T_final; d = v . feat of this Gaussian.
    Returns (w, q including this pair, dL/dsigma, dL/dopacity).
    """
    w = alpha * t
    q_incl = q + w * d
    ra = 1.0 / (1.0 - alpha)
    v_alpha = t * d - (p - q_incl) * ra + v_a_tf * ra
    v_sigma = 0.0
    v_o = 0.0
    if o * vis <= alpha_max:
        v_sigma = -o * vis * v_alpha
        v_o = vis * v_alpha
    return w, q_incl, v_sigma, v_o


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
def _finish_pixel(out_feat: ti.template(), alpha: ti.template(), t_final: ti.template(),
                  background: ti.template(), i, j, t):
    """Store T_final and alpha = 1 - T_final, and add T_final * background to the colour."""
    t_final[i, j] = t
    alpha[i, j] = 1.0 - t
    for f in ti.static(range(3)):
        out_feat[i, j, f] = out_feat[i, j, f] + t * background[f]  # not `+=`: no atomic needed


@ti.func
def _pixel_backward_constants(out_feat: ti.template(), t_final: ti.template(),
                              background: ti.template(), v_feat: ti.template(),
                              v_alpha: ti.template(), i, j, F: ti.template()):
    """Per-pixel constants of the backward: (v, P = v . composited features, dL/dA_total * T_final).

    The colour output holds T_final * background, so it is removed from P and its dependence on
    A (colour = ... + (1 - A) background) is folded into dL/dA.
    """
    v_f = _load_pixel(v_feat, i, j, F)
    t_fin = t_final[i, j]
    v_bg = 0.0
    for f in ti.static(range(3)):
        v_bg += background[f] * v_f[f]
    p = v_f.dot(_load_pixel(out_feat, i, j, F)) - t_fin * v_bg
    return v_f, p, (v_alpha[i, j] - v_bg) * t_fin


@ti.func
def _zero_gauss_grads(v_means2d: ti.template(), v_conics: ti.template(),
                      v_opacities: ti.template(), v_feats: ti.template(), F: ti.template()):
    for g in range(v_opacities.shape[0]):
        for d in ti.static(range(2)):
            v_means2d[g, d] = 0.0
        for d in ti.static(range(3)):
            v_conics[g, d] = 0.0
        for f in ti.static(range(F)):
            v_feats[g, f] = 0.0
        v_opacities[g] = 0.0


@ti.func
def _tile_bounds(tile, tiles_x, height, width):
    i0 = (tile // tiles_x) * TILE
    j0 = (tile % tiles_x) * TILE
    return i0, ti.min(i0 + TILE, height), j0, ti.min(j0 + TILE, width)


# --- "tiles" schedule (CPU) ---

PARTIAL_COLUMNS = 6
"""Columns of a per-intersection gradient row before the F feature columns: d means2d (2),
d conics (3), d opacity (1)."""


@ti.func
def _store_partial(partial: ti.template(), k, acc_m, acc_c, acc_o, acc_f, F: ti.template()):
    """Row k (one (tile, Gaussian) intersection) of the tiles backward's gradients: plain stores,
    as every row has one writer; the rows of one Gaussian are summed afterwards."""
    for d in ti.static(range(2)):
        partial[k, d] = acc_m[d]
    for d in ti.static(range(3)):
        partial[k, 2 + d] = acc_c[d]
    partial[k, 5] = acc_o
    for f in ti.static(range(F)):
        partial[k, PARTIAL_COLUMNS + f] = acc_f[f]


@ti.kernel
def _fwd_tiles(
    means2d: _f32_2, conics: _f32_2, opacities: _f32_1, feats: _f32_2,
    rects: _i32_2, gauss_ids: _i32_1, tile_offsets: _i32_1, tiles_x: ti.i32, alpha_max: ti.f32,
    background: _f32_1,
    out_feat: _f32_3, alpha: _f32_2, t_final: _f32_2, last: _i32_2, pairs: _i32_1,
    F: ti.template(),
):
    height, width = t_final.shape[0], t_final.shape[1]
    ti.loop_config(block_dim=1)  # tiles have very uneven cost: hand them out one at a time
    for tile in range(tile_offsets.shape[0] - 1):
        i0, i1, j0, j1 = _tile_bounds(tile, tiles_x, height, width)
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            t_final[i, j] = 1.0
            last[i, j] = -1
            _store_pixel(out_feat, i, j, ti.Vector.zero(ti.f32, F), F)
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
            fv = _load(feats, g, F)
            c_lo, c_hi = ti.max(rects[g, 0], j0), ti.min(rects[g, 2], j1 - 1)
            for i in range(ti.max(rects[g, 1], i0), ti.min(rects[g, 3], i1 - 1) + 1):
                lo, hi = _row_span(mx, my, ca, cb, cc, s_span, i, c_lo, c_hi)
                for j in range(lo, hi + 1):
                    t = t_final[i, j]
                    if t > 0.0:  # a negative T marks a pixel that already stopped
                        n_eval += 1
                        _, _, sigma, _, a = _pair_alpha(
                            mx, my, ca, cb, cc, o, j + 0.5, i + 0.5, alpha_max
                        )
                        if sigma >= 0.0 and a >= ALPHA_MIN:
                            next_t = t * (1.0 - a)
                            if next_t <= T_MIN:
                                t_final[i, j] = -t
                                remaining -= 1
                            else:
                                # Plain read-add-write (`+=` on an ndarray would compile to an
                                # atomic add, needless: this thread owns the tile's pixels).
                                _store_pixel(out_feat, i, j,
                                             _load_pixel(out_feat, i, j, F) + (a * t) * fv, F)
                                t_final[i, j] = next_t
                                last[i, j] = k
        pairs[tile] = n_eval
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            _finish_pixel(out_feat, alpha, t_final, background, i, j, ti.abs(t_final[i, j]))


@ti.kernel
def _bwd_tiles(
    means2d: _f32_2, conics: _f32_2, opacities: _f32_1, feats: _f32_2,
    rects: _i32_2, gauss_ids: _i32_1, tile_offsets: _i32_1, tiles_x: ti.i32, alpha_max: ti.f32,
    background: _f32_1,
    out_feat: _f32_3, t_final: _f32_2, last: _i32_2, v_feat: _f32_3, v_alpha: _f32_2,
    state: _f32_3, partial: _f32_2, pairs: _i32_1, F: ti.template(),
):
    height, width = t_final.shape[0], t_final.shape[1]
    ti.loop_config(block_dim=1)
    for tile in range(tile_offsets.shape[0] - 1):
        i0, i1, j0, j1 = _tile_bounds(tile, tiles_x, height, width)
        start = tile_offsets[tile]
        k_hi = start - 1
        # Per-pixel state: T in front of the current pair, Q, P, dL/dA * T_final.
        for i, j in ti.ndrange((i0, i1), (j0, j1)):
            _, p, v_a_tf = _pixel_backward_constants(out_feat, t_final, background, v_feat,
                                                     v_alpha, i, j, F)
            state[i, j, 0] = 1.0
            state[i, j, 1] = 0.0
            state[i, j, 2] = p
            state[i, j, 3] = v_a_tf
            k_hi = ti.max(k_hi, last[i, j])
        n_eval = 0
        for k in range(start, k_hi + 1):
            g = gauss_ids[k]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            s_span = span_sigma(o)
            fv = _load(feats, g, F)
            acc_f = ti.Vector.zero(ti.f32, F)
            acc_c = ti.math.vec3(0.0)
            acc_m = ti.math.vec2(0.0)
            acc_o = 0.0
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
                            v_f = _load_pixel(v_feat, i, j, F)
                            t = state[i, j, 0]
                            w, q, v_sigma, v_o = _pair_grad(
                                t, state[i, j, 1], state[i, j, 2], state[i, j, 3], alpha, vis, o,
                                alpha_max, fv.dot(v_f),
                            )
                            state[i, j, 0] = t * (1.0 - alpha)
                            state[i, j, 1] = q
                            acc_f += w * v_f
                            acc_o += v_o
                            acc_c += v_sigma * ti.math.vec3(0.5 * dx * dx, dx * dy, 0.5 * dy * dy)
                            acc_m += v_sigma * ti.math.vec2(ca * dx + cb * dy, cb * dx + cc * dy)
            _store_partial(partial, k, acc_m, acc_c, acc_o, acc_f, F)
        for k in range(k_hi + 1, tile_offsets[tile + 1]):   # behind every pixel's last pair
            _store_partial(partial, k, ti.math.vec2(0.0), ti.math.vec3(0.0), 0.0,
                           ti.Vector.zero(ti.f32, F), F)
        pairs[tile] = n_eval


@ti.kernel
def _sum_partials(partial: _f32_2, gauss_ids: _i32_1, summed: _f32_2):
    """summed[gauss_ids[k]] += partial[k] for every intersection k, in order of k."""
    ti.loop_config(serialize=True)  # one thread: plain adds (no atomics), a fixed order of sums
    for k in range(partial.shape[0]):
        g = gauss_ids[k]
        for c in range(partial.shape[1]):
            summed[g, c] += partial[k, c]


# --- "pixels" schedule (CUDA) ---

@ti.kernel
def _fwd_pixels(
    means2d: _f32_2, conics: _f32_2, opacities: _f32_1, feats: _f32_2,
    gauss_ids: _i32_1, tile_offsets: _i32_1, tiles_x: ti.i32, alpha_max: ti.f32,
    background: _f32_1,
    out_feat: _f32_3, alpha: _f32_2, t_final: _f32_2, last: _i32_2, pairs: _i32_1,
    F: ti.template(),
):
    height, width = t_final.shape[0], t_final.shape[1]
    for tile, local in ti.ndrange(tile_offsets.shape[0] - 1, TILE * TILE):
        i = (tile // tiles_x) * TILE + local // TILE
        j = (tile % tiles_x) * TILE + local % TILE
        if i >= height or j >= width:
            continue
        t = 1.0
        acc = ti.Vector.zero(ti.f32, F)
        cur = -1
        n_eval = 0
        for k in range(tile_offsets[tile], tile_offsets[tile + 1]):
            g = gauss_ids[k]
            n_eval += 1
            _, _, sigma, _, a = _pair_alpha(
                means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2],
                opacities[g], j + 0.5, i + 0.5, alpha_max,
            )
            if sigma < 0.0 or a < ALPHA_MIN:
                continue
            next_t = t * (1.0 - a)
            if next_t <= T_MIN:
                break
            acc += a * t * _load(feats, g, F)
            t = next_t
            cur = k
        _store_pixel(out_feat, i, j, acc, F)
        _finish_pixel(out_feat, alpha, t_final, background, i, j, t)
        last[i, j] = cur
        pairs[tile] += n_eval


@ti.kernel
def _bwd_pixels(
    means2d: _f32_2, conics: _f32_2, opacities: _f32_1, feats: _f32_2,
    gauss_ids: _i32_1, tile_offsets: _i32_1, tiles_x: ti.i32, alpha_max: ti.f32,
    background: _f32_1,
    out_feat: _f32_3, t_final: _f32_2, last: _i32_2, v_feat: _f32_3, v_alpha: _f32_2,
    v_means2d: _f32_2, v_conics: _f32_2, v_opacities: _f32_1, v_feats: _f32_2,
    pairs: _i32_1, F: ti.template(),
):
    height, width = t_final.shape[0], t_final.shape[1]
    _zero_gauss_grads(v_means2d, v_conics, v_opacities, v_feats, F)
    for tile, local in ti.ndrange(tile_offsets.shape[0] - 1, TILE * TILE):
        i = (tile // tiles_x) * TILE + local // TILE
        j = (tile % tiles_x) * TILE + local % TILE
        if i >= height or j >= width:
            continue
        v_f, p, v_a_tf = _pixel_backward_constants(out_feat, t_final, background, v_feat,
                                                   v_alpha, i, j, F)
        t = 1.0
        q = 0.0
        n_eval = 0
        for k in range(tile_offsets[tile], last[i, j] + 1):
            g = gauss_ids[k]
            n_eval += 1
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            dx, dy, sigma, vis, a = _pair_alpha(
                means2d[g, 0], means2d[g, 1], ca, cb, cc, o, j + 0.5, i + 0.5, alpha_max
            )
            if sigma < 0.0 or a < ALPHA_MIN:
                continue
            w, q_incl, v_sigma, v_o = _pair_grad(t, q, p, v_a_tf, a, vis, o, alpha_max,
                                                 _load(feats, g, F).dot(v_f))
            q = q_incl
            t *= 1.0 - a
            _atomic_add_row(v_feats, g, w * v_f, F)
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
        ctx, means2d, conics, opacities, colors, logits, depths, rects, gauss_ids, tile_offsets,
        tiles_x, width, height, alpha_max, background, schedule, stats, means2d_grad,
    ):
        # Taichi allocates a .grad for every tensor argument that requires grad: pass detached views.
        geometry = tuple(t.detach() for t in (means2d, conics, opacities))
        feats = torch.cat([colors.detach(), logits.detach(), depths.detach()[:, None]], 1)
        dev = means2d.device
        n_feat = feats.shape[1]
        # Every output pixel is written by the kernels: no torch fills on the hot path.
        out_feat = torch.empty((height, width, n_feat), dtype=torch.float32, device=dev)
        alpha = torch.empty((height, width), dtype=torch.float32, device=dev)
        t_final = torch.empty((height, width), dtype=torch.float32, device=dev)
        last = torch.empty((height, width), dtype=torch.int32, device=dev)
        if schedule == "tiles":
            _fwd_tiles(*geometry, feats, rects, gauss_ids, tile_offsets, tiles_x, alpha_max,
                       background, out_feat, alpha, t_final, last, stats.tile_pairs_forward, n_feat)
        else:
            _fwd_pixels(*geometry, feats, gauss_ids, tile_offsets, tiles_x, alpha_max, background,
                        out_feat, alpha, t_final, last, stats.tile_pairs_forward, n_feat)
        ctx.save_for_backward(*geometry, feats, rects, gauss_ids, tile_offsets, background,
                              out_feat, t_final, last)
        ctx.config = (tiles_x, alpha_max, schedule, stats, means2d_grad, logits.shape[1])
        n_cls = logits.shape[1]
        return (out_feat[..., :3].contiguous(), out_feat[..., 3:3 + n_cls].contiguous(),
                out_feat[..., 3 + n_cls].contiguous(), alpha)

    @staticmethod
    def backward(ctx, v_color, v_logits, v_depth, v_alpha):
        saved = ctx.saved_tensors
        geometry, feats, (rects, gauss_ids, tile_offsets, background) = saved[:3], saved[3], saved[4:8]
        out_feat, t_final, last = saved[8:]
        tiles_x, alpha_max, schedule, stats, means2d_grad, n_cls = ctx.config
        v_feat = torch.cat([v_color, v_logits, v_depth[..., None]], -1)
        if schedule == "tiles":
            h, w = v_alpha.shape
            n_feat = feats.shape[1]
            state = torch.empty((h, w, 4), dtype=torch.float32, device=v_alpha.device)
            partial = torch.empty((gauss_ids.shape[0], PARTIAL_COLUMNS + n_feat),
                                  dtype=torch.float32, device=v_alpha.device)
            _bwd_tiles(*geometry, feats, rects, gauss_ids, tile_offsets, tiles_x, alpha_max,
                       background, out_feat, t_final, last, v_feat, v_alpha.contiguous(), state,
                       partial, stats.tile_pairs_backward, n_feat)
            # One serial reduction instead of float atomics (compare-and-swap loops on the CPU)
            # per (Gaussian, tile): the sums no longer depend on thread timing.
            summed = partial.new_zeros((feats.shape[0], partial.shape[1]))
            _sum_partials(partial, gauss_ids, summed)
            grads = (summed[:, :2], summed[:, 2:5], summed[:, 5], summed[:, PARTIAL_COLUMNS:])
        else:
            grads = tuple(torch.empty_like(t) for t in geometry + (feats,))  # zeroed by the kernel
            stats.tile_pairs_backward.zero_()
            _bwd_pixels(*geometry, feats, gauss_ids, tile_offsets, tiles_x, alpha_max, background,
                        out_feat, t_final, last, v_feat, v_alpha.contiguous(), *grads,
                        stats.tile_pairs_backward, feats.shape[1])
        means2d_grad.add_(grads[0])
        v_feats = grads[3]
        return (*grads[:3], v_feats[:, :3], v_feats[:, 3:3 + n_cls], v_feats[:, 3 + n_cls]) + (None,) * 11


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    logits: torch.Tensor,
    depths: torch.Tensor,
    rects: torch.Tensor,
    gauss_ids: torch.Tensor,
    tile_offsets: torch.Tensor,
    tiles_x: int,
    width: int,
    height: int,
    alpha_max: float,
    background: torch.Tensor,
    schedule: str,
    stats: CompositeStats,
    means2d_grad: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Composite the binned Gaussians front to back.

    Args: means2d (N,2) px, conics (N,3), opacities (N,), colors (N,3), logits (N,C) (C may be 0),
    depths (N,) camera z; rects (N,4) int32 pixel boxes; gauss_ids (M,) int32 and tile_offsets
    (n_tiles+1,) int32 from the binning; background (3,) constant colour; schedule "tiles" or
    "pixels"; stats receives the pair counters; means2d_grad (N,2) gets dL/dmeans2d added by every
    backward (not a graph input). All float32, contiguous.

    Returns ``(color (H,W,3) including T_final * background, logits (H,W,C), depth (H,W),
    alpha (H,W) = 1 - T_final)``, differentiable w.r.t. means2d, conics, opacities, colors, logits
    and depths.
    """
    return Composite.apply(
        means2d, conics, opacities, colors, logits, depths, rects, gauss_ids, tile_offsets,
        tiles_x, width, height, alpha_max, background, schedule, stats, means2d_grad,
    )
