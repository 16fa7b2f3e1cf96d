"""Height gate (paper eq. 6): near-ground voxels of another class become ground.

A voxel's height h(x) is measured above the local ground: the median height of the
ground-labelled voxels of its 1 m² horizontal (world x-y) cell. Non-ground voxels with
h(x) < τ_h = 0.15 m (including those below the local ground) are relabelled ground; cells with
fewer than ten ground-labelled voxels stay unchanged. Heights are the mean z of the points the
voxel accumulated (finer than the 10 cm voxel centres). Applied at publication time to the voted
labels; the stored evidence is never modified.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..classes import GROUND


@dataclass(frozen=True)
class HeightGateStats:
    cells_with_ground: int      # cells holding at least one ground voxel
    cells_gated: int            # of those, cells with enough ground voxels to gate
    relabelled: int             # non-ground voxels turned into ground


def _cell_keys(xy: np.ndarray, cell_m: float) -> np.ndarray:
    c = np.floor(xy / cell_m).astype(np.int64) + (1 << 31)
    return (c[:, 0] << 32) | c[:, 1]


def height_gate(positions: np.ndarray, labels: np.ndarray, tau_m: float = 0.15, cell_m: float = 1.0,
                min_ground: int = 10) -> tuple[np.ndarray, HeightGateStats]:
    """(N, 3) world positions (z up), (N,) labels -> (gated labels (N,) uint8, stats)."""
    pos = np.asarray(positions, np.float64)
    out = np.asarray(labels).astype(np.uint8, copy=True)
    if len(out) == 0:
        return out, HeightGateStats(0, 0, 0)
    keys = _cell_keys(pos[:, :2], cell_m)
    ground = out == GROUND
    gk, gz = keys[ground], pos[ground, 2]
    order = np.lexsort((gz, gk))
    gk, gz = gk[order], gz[order]
    cells, start, count = np.unique(gk, return_index=True, return_counts=True)
    if len(cells) == 0:
        return out, HeightGateStats(0, 0, 0)
    mid = start + count // 2
    median = np.where(count % 2 == 1, gz[mid], 0.5 * (gz[np.maximum(mid - 1, start)] + gz[mid]))
    enough = count >= min_ground

    other = np.flatnonzero(~ground)
    where = np.searchsorted(cells, keys[other])
    where_c = np.minimum(where, len(cells) - 1)
    found = (where < len(cells)) & (cells[where_c] == keys[other]) & enough[where_c]
    low = found & (pos[other, 2] - median[where_c] < tau_m)
    out[other[low]] = GROUND
    return out, HeightGateStats(int(len(cells)), int(enough.sum()), int(low.sum()))
