"""Tile binning: (tile, depth)-sorted Gaussian lists per 16x16 tile (no gradients).

As in gsplat: every visible Gaussian writes one 64-bit key per tile its pixel box touches,
``tile_id << 32 | float_bits(depth)`` (depth > 0, so its IEEE bits sort like the float), the keys
are sorted, and each tile's list is the contiguous run of its keys: front to back by camera depth.
"""

import taichi as ti
import torch

from .raster_project import TILE

_f32_1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_i32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
_i64_1 = ti.types.ndarray(dtype=ti.i64, ndim=1)


@ti.kernel
def _isect_kernel(
    rects: _i32_2,
    depths: _f32_1,
    tile_counts: _i32_1,
    tile_ends: _i64_1,
    tiles_x: ti.i32,
    keys: _i64_1,
    gauss_ids: _i32_1,
):
    for g in range(rects.shape[0]):
        count = tile_counts[g]
        if count > 0:
            out = tile_ends[g] - count
            depth_bits = ti.cast(ti.bit_cast(depths[g], ti.i32), ti.i64)
            for ty in range(rects[g, 1] // TILE, rects[g, 3] // TILE + 1):
                for tx in range(rects[g, 0] // TILE, rects[g, 2] // TILE + 1):
                    tile = ti.cast(ty * tiles_x + tx, ti.i64)
                    keys[out] = (tile << 32) | depth_bits
                    gauss_ids[out] = g
                    out += 1


def isect_tiles(
    rects: torch.Tensor, depths: torch.Tensor, tile_counts: torch.Tensor, tiles_x: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tile intersections sorted by (tile, depth).

    Args: rects (N,4) int32 inclusive pixel boxes (x0, y0, x1, y1); depths (N,) camera z;
    tile_counts (N,) int32 tiles per Gaussian (0 = culled); tiles_x tiles per image row.

    Returns ``(tile_ids (M,) int64, gauss_ids (M,) int32)``, M = sum(tile_counts), sorted by tile
    then front to back.
    """
    tile_ends = torch.cumsum(tile_counts, dim=0, dtype=torch.int64)
    m = int(tile_ends[-1]) if tile_ends.numel() > 0 else 0
    if m == 0:
        empty = torch.empty((0,), dtype=torch.int64, device=rects.device)
        return empty, empty.to(torch.int32)
    keys = torch.empty((m,), dtype=torch.int64, device=rects.device)
    gauss_ids = torch.empty((m,), dtype=torch.int32, device=rects.device)
    _isect_kernel(rects, depths, tile_counts, tile_ends, tiles_x, keys, gauss_ids)
    # A 1-D integer sort: torch uses a parallel radix sort on CPU for large inputs.
    keys, order = torch.sort(keys)
    return keys >> 32, gauss_ids[order]


def isect_offsets(tile_ids: torch.Tensor, n_tiles: int) -> torch.Tensor:
    """(n_tiles + 1,) int32: tile t's Gaussians are ``gauss_ids[offsets[t]:offsets[t + 1]]``."""
    bounds = torch.arange(n_tiles + 1, dtype=torch.int64, device=tile_ids.device)
    return torch.searchsorted(tile_ids, bounds).to(torch.int32)
