"""Geometry the inventory is built from: the ground height, clusters, rows, hull volumes.

Clustering is Open3D's DBSCAN, neighbour queries scipy's cKDTree (hull volumes:
`arborsplat_ti.geometry.hull_volume`, Qhull). Points are (N, 3) float64, world frame, metres, z up.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree


def dbscan(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """(N,) int cluster ids of (N, 2 or 3) points (-1: noise), Open3D's DBSCAN; 2-D points are
    clustered on the plane z = 0."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    p = np.zeros((len(points), 3))
    p[:, : points.shape[1]] = points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return np.asarray(cloud.cluster_dbscan(eps=eps_m, min_points=min_points, print_progress=False), np.int64)


def cluster_members(ids: np.ndarray) -> list[np.ndarray]:
    """Indices of each cluster (id >= 0), in id order."""
    if not len(ids) or ids.max() < 0:
        return []
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.arange(ids.max() + 2))
    return [order[bounds[k]:bounds[k + 1]] for k in range(ids.max() + 1)]


class GroundModel:
    """Ground height at any xy: the median z of the `k` nearest ground points within `radius_m`;
    where there are none, NaN."""

    def __init__(self, ground_xyz: np.ndarray, k: int, radius_m: float):
        self.z = ground_xyz[:, 2]
        self.tree = cKDTree(ground_xyz[:, :2]) if len(ground_xyz) else None
        self.k, self.radius_m = k, radius_m

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(M, 2) -> (M,) ground z [m] (NaN where no ground point is within the radius)."""
        if self.tree is None or len(xy) == 0:
            return np.full(len(xy), np.nan)
        k = min(self.k, len(self.z))
        d, i = self.tree.query(xy, k=k, distance_upper_bound=self.radius_m)
        d, i = d.reshape(len(xy), k), i.reshape(len(xy), k)
        z = np.where(np.isfinite(d), self.z[np.minimum(i, len(self.z) - 1)], np.nan)
        out = np.full(len(xy), np.nan)
        some = np.isfinite(d).any(axis=1)
        out[some] = np.nanmedian(z[some], axis=1)
        return out


def row_direction(xy: np.ndarray, bin_m: float = 0.2) -> np.ndarray:
    """(2,) unit direction of the rows through the (N, 2) trunk positions: the heading (mod 180°,
    1° steps) along which the trunks line up best, the one whose across coordinates (left normal)
    bunch into the fewest `bin_m` bins (largest sum of squared bin counts: trees of a row share
    one across coordinate; a stray or split detection changes it by one count, not the heading);
    +x when there are fewer than two trunks."""
    if len(xy) < 2:
        return np.array([1.0, 0.0])
    angles = np.deg2rad(np.arange(180.0))
    normals = np.column_stack([-np.sin(angles), np.cos(angles)])          # (180, 2)
    across = np.floor(xy @ normals.T / bin_m).astype(np.int64)            # (N, 180)
    score = [np.square(np.unique(across[:, k], return_counts=True)[1]).sum() for k in range(len(angles))]
    a = angles[int(np.argmax(score))]
    d = np.array([np.cos(a), np.sin(a)])
    return d if d[np.abs(d).argmax()] > 0 else -d


def rows_of(xy: np.ndarray, direction: np.ndarray, gap_m: float) -> np.ndarray:
    """(N,) row index of each (N, 2) position: positions sorted across `direction` (its left
    normal) start a new row after a gap wider than `gap_m`; rows numbered from the right."""
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    across = xy @ np.array([-direction[1], direction[0]])
    order = np.argsort(across)
    row_sorted = np.concatenate([[0], np.cumsum(np.diff(across[order]) > gap_m)])
    rows = np.empty(len(xy), np.int64)
    rows[order] = row_sorted
    return rows


def circle_diameter(xy: np.ndarray) -> float:
    """Diameter [m] of the least-squares circle (algebraic fit) through (N, 2) points; NaN when
    fewer than 3 points or collinear."""
    if len(xy) < 3:
        return float("nan")
    c = xy.mean(axis=0)
    p = xy - c
    A = np.column_stack([2 * p, np.ones(len(p))])
    sol, _, rank, _ = np.linalg.lstsq(A, (p ** 2).sum(axis=1), rcond=None)
    if rank < 3:
        return float("nan")
    r2 = sol[2] + sol[0] ** 2 + sol[1] ** 2
    return float(2.0 * np.sqrt(r2)) if r2 > 0 else float("nan")


def column_levels(xy: np.ndarray, level: np.ndarray, cell_m: float, radius_m: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical columns of points on a ground-plane grid: the occupied `cell_m` cells' centres
    (C, 2), the number of distinct levels (C,) among the points within `radius_m` of each cell
    centre, and each point's cell (N,). `level`: (N,) int height level of each (N, 2) point,
    0..62. A vertical object (a trunk, a post) fills many levels in a small disc; a horizontal
    streak of stereo or Gaussian noise crosses it at one or two."""
    ij = np.floor(xy / cell_m).astype(np.int64)
    cells, point_cell = np.unique(ij, axis=0, return_inverse=True)
    point_cell = point_cell.reshape(-1)
    masks = np.zeros(len(cells), np.int64)
    np.bitwise_or.at(masks, point_cell, np.left_shift(np.int64(1), np.clip(level, 0, 62).astype(np.int64)))
    centres = (cells + 0.5) * cell_m
    union = np.zeros(len(cells), np.int64)
    for c, near in enumerate(cKDTree(centres).query_ball_point(centres, radius_m)):
        union[c] = np.bitwise_or.reduce(masks[near])
    levels = np.array([bin(int(m)).count("1") for m in union], np.int64)
    return centres, levels, point_cell


def peaks(centres: np.ndarray, score: np.ndarray, min_score: float, radius_m: float) -> np.ndarray:
    """Indices of the (C, 2) cells that are the highest `score` (C,) within `radius_m` (greedy
    non-maximum suppression, highest first) and reach `min_score`, in descending score."""
    order = np.argsort(-score, kind="stable")
    near = cKDTree(centres).query_ball_point(centres, radius_m)
    suppressed = np.zeros(len(centres), bool)
    out = []
    for c in order:
        if score[c] < min_score:
            break
        if not suppressed[c]:
            out.append(c)
            suppressed[near[c]] = True
    return np.asarray(out, np.int64)


def row_lines(xy: np.ndarray, rows: np.ndarray, direction: np.ndarray) -> dict[int, tuple[float, float]]:
    """Per row id: (intercept, slope) of its line, the across-row coordinate (left normal of
    `direction`) as a function of the along-row one, a Theil-Sen fit (robust to a stray
    detection) of the row's (N, 2) positions; a row of one or two: flat through their median."""
    from scipy.stats import theilslopes

    along, across = xy @ direction, xy @ np.array([-direction[1], direction[0]])
    lines = {}
    for r in np.unique(rows):
        a, c = along[rows == r], across[rows == r]
        if len(a) >= 3 and np.ptp(a) > 0:
            slope, intercept, _, _ = theilslopes(c, a)
            lines[int(r)] = (float(intercept), float(slope))
        else:
            lines[int(r)] = (float(np.median(c)), 0.0)
    return lines


def row_offsets(xy: np.ndarray, lines: dict[int, tuple[float, float]], direction: np.ndarray) -> np.ndarray:
    """(N, R) across-row distance [m] of each (N, 2) position from each of the R row lines
    (`row_lines`, in the order of its keys)."""
    along, across = xy @ direction, xy @ np.array([-direction[1], direction[0]])
    if not lines:
        return np.zeros((len(xy), 0))
    return np.column_stack([np.abs(across - (b + s * along)) for b, s in lines.values()])
