"""The per-tree inventory from the semantic cloud (and the Gaussian map's centres, where finer).

1. Ground: the median height of the nearest ground voxels (`GroundModel`); every height below
   is above it.
2. Posts: trellis voxels whose 3x3 column holds at least `post_min_levels` distinct 10 cm levels
   and reaches `post_min_top_m` (wires are rows of one level each, a trunk read as trellis stays
   low), clustered on the ground plane; a post's foot is its cluster's median xy, its height its
   highest voxel above the ground.
3. Trunks: trunk voxels up to `trunk_max_height_m`, seen by `trunk_min_observations` keyframes,
   with the Gaussian map's trunk centres (the map holds trunks beyond the cloud's stereo range
   gate). A trunk is a vertical column: on a fine ground-plane grid, the number of distinct
   height levels within `trunk_radius_m` of each cell; the highest column within
   `trunk_nms_radius_m` with `trunk_min_levels` levels is an axis (a horizontal streak of stereo
   or Gaussian noise fills one or two levels, and cannot link two trunks into one as a clustering
   by distance does), kept with enough points of either source (or both together) reaching down
   to `trunk_max_foot_m` above the ground, and not at a post (`_separate`). Its foot is the axis
   on the ground: at the depth of the trunk's silhouette seen from the keyframes (`trunk_centre`).
4. Rows (`_row_rules`): the heading along which the trunks line up best is the row direction;
   across it, gaps wider than `row_gap_m` separate rows (numbered from the right of the
   direction). A tree is within `view_range_m` of a keyframe and within `row_max_offset_m` of its
   row's robust line; of two closer than `trunk_merge_fraction` of the rows' median spacing (a
   trunk split by occlusion, a streak between two trees) the weaker goes. Posts are kept on the
   rows' lines and away from the trees (`_posts_of_rows`).
   Gaps: a trunk whose voxels only `row_fill_min_observations` keyframes saw (a tree of the next
   row glimpsed between two crowns, the first tree of a row passed at the start) is too weak to
   say where a row is, but where it stands on a row line the strong trunks drew, at least the
   merge distance from every tree of that row (a gap, or the row's end), it is a tree: rows are
   planted, a tree there is expected. Such trunks neither draw rows nor make posts.
5. Crowns: every canopy and fruit voxel goes to the nearest trunk within `crown_reach_m`: tree
   height = its highest such voxel within `crown_top_radius_m` of the axis; trunk height = its
   lowest canopy voxel within `first_branch_radius_m` of the axis (the first branch); canopy
   volume = the convex hull of its canopy voxels.
6. Fruit: fruit points (the Gaussian map's fruit centres when given: finer than the 10 cm
   voxels) clustered in 3-D; a cluster is one fruit, its centre the mean, its diameter twice the
   largest distance from the centre plus one point spacing; below `fruit_fallen_max_height_m`
   above the ground it has fallen. Each hanging fruit counts for the nearest tree within reach.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from ..classes import CANOPY, FRUIT, GROUND, TRELLIS, TRUNK
from ..data.inventory_files import TRUNK_DIAMETER_HEIGHT_M, Table, empty_table, make_table
from ..geometry import hull_volume
from .config import InventoryConfig
from .geometry import (GroundModel, circle_diameter, cluster_members, column_levels, dbscan, peaks,
                       row_direction, row_lines, row_offsets, rows_of)

TRUNK_AXIS_WINDOW_M = 0.25    # trunk points this close to the axis fix its diameter (orchard trunks < 0.5 m)


@dataclass
class LabelledPoints:
    """Points with class ids: the semantic cloud's voxel centres, or the Gaussian map's centres."""

    xyz: np.ndarray                 # (N, 3) float64 world [m]
    labels: np.ndarray              # (N,) uint8 class ids
    spacing_m: float                # typical distance between neighbours (voxel size for the cloud)
    observations: np.ndarray | None = None   # (N,) keyframes that saw each point; None: not known

    _xy_tree: cKDTree | None = field(default=None, repr=False, compare=False)

    def within(self, xy: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices of the points within `radius_m` of the vertical axis at `xy` (2,) (a ground-plane
        tree, built once: a query per candidate does not scan the whole route's points)."""
        if self._xy_tree is None:
            self._xy_tree = cKDTree(self.xyz[:, :2])
        return np.asarray(self._xy_tree.query_ball_point(xy, radius_m), np.int64)

    def of(self, cls: int, min_observations: int = 0) -> np.ndarray:
        keep = self.labels == cls
        if min_observations and self.observations is not None:
            keep &= self.observations >= min_observations
        return self.xyz[keep]


def detect_posts(cloud: LabelledPoints, fine: LabelledPoints | None, ground: GroundModel, cfg: InventoryConfig
                 ) -> Table:
    """Posts from the trellis voxels and the fine trellis points together (module docstring, 2.);
    of two closer than `post_min_spacing_m` (one post smeared by stereo noise) the larger is kept."""
    trellis = np.concatenate([cloud.of(TRELLIS)] + ([fine.of(TRELLIS)] if fine is not None else []))
    if len(trellis) == 0:
        return empty_table("posts")
    h = trellis[:, 2] - np.nan_to_num(ground.height(trellis[:, :2]), nan=trellis[:, 2].min())
    # the 3x3 cells of the voxel grid around each point's cell: centres within 1.5 cells
    _, levels, cell = column_levels(trellis[:, :2], np.floor(h / cloud.spacing_m), cloud.spacing_m,
                                    1.5 * cloud.spacing_m)
    column = levels[cell] >= cfg.post_min_levels
    pts, h = trellis[column], h[column]
    feet, heights, sizes = [], [], []
    for idx in cluster_members(dbscan(pts[:, :2], cfg.post_cluster_eps_m, 1)):
        if len(idx) < cfg.post_min_points or h[idx].max() < cfg.post_min_top_m:
            continue
        sizes.append(len(idx))
        xy = np.median(pts[idx, :2], axis=0)
        feet.append([*xy, pts[idx[np.argmax(h[idx])], 2] - h[idx].max()])   # the ground under the post
        heights.append(h[idx].max() + 0.5 * cloud.spacing_m)   # the top voxel holds the top
    f, heights = np.array(feet).reshape(-1, 3), np.asarray(heights)
    keep = []
    for k in np.argsort(sizes)[::-1]:
        if all(np.linalg.norm(f[k, :2] - f[m, :2]) >= cfg.post_min_spacing_m for m in keep):
            keep.append(k)
    f, heights = f[sorted(keep)], heights[sorted(keep)]
    return make_table("posts", post_id=np.arange(len(f)), row=np.zeros(len(f), np.int64), x=f[:, 0], y=f[:, 1],
                      z=f[:, 2], height_m=heights)


@dataclass
class TrunkCandidate:
    """One trunk found on the ground plane, before the row rules."""

    points: np.ndarray      # (M, 3) its surface points (fine points where it has enough, else voxels)
    levels: int             # distinct height levels of its column: how strong a trunk it is


def _trunk_points(cloud: LabelledPoints, fine: LabelledPoints | None, ground: GroundModel, cfg: InventoryConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trunk voxels seen by `trunk_min_observations` keyframes and the fine trunk points
    together, up to `trunk_max_height_m` above the ground: (N, 3) points, (N,) heights above the
    ground [m] (above the lowest trunk point where no ground is near), (N,) whether each is fine."""
    voxels = cloud.of(TRUNK, cfg.trunk_min_observations)
    finer = fine.of(TRUNK) if fine is not None else np.zeros((0, 3))
    trunk = np.concatenate([voxels, finer])
    is_fine = np.arange(len(trunk)) >= len(voxels)
    if len(trunk) == 0:
        return trunk, np.zeros(0), is_fine
    g = ground.height(trunk[:, :2])
    h = trunk[:, 2] - np.where(np.isfinite(g), g, trunk[:, 2].min())
    low = h <= cfg.trunk_max_height_m
    return trunk[low], h[low], is_fine[low]


def _trunk_candidates(cloud: LabelledPoints, fine: LabelledPoints | None, ground: GroundModel,
                      cfg: InventoryConfig) -> list[TrunkCandidate]:
    """Trunks as vertical columns of trunk points (`_trunk_points`): on a `trunk_grid_m` grid, the
    distinct `cloud.spacing_m` height levels within `trunk_radius_m` of each cell
    (`column_levels`); the columns that are the highest within `trunk_nms_radius_m` and fill
    `trunk_min_levels` levels are trunk axes (`peaks`; ties go to the cell with more points). A
    trunk's points are those within `trunk_radius_m` of its axis (the mean of the points near the
    peak); it is kept when it holds
    `trunk_min_voxels` voxels or `trunk_min_fine_points` fine points (or the same share of both
    together) and reaches down to `trunk_max_foot_m` above the ground (a trunk stands on it; a
    branch or a streak of noise in the crown does not)."""
    trunk, h, is_fine = _trunk_points(cloud, fine, ground, cfg)
    if len(trunk) == 0:
        return []
    centres, levels, cell = column_levels(trunk[:, :2], np.floor(h / cloud.spacing_m), cfg.trunk_grid_m,
                                          cfg.trunk_radius_m)
    counts = np.bincount(cell, minlength=len(centres))
    tie_break = counts / (counts.max() + 1.0)       # < 1: never outweighs one level
    out = []
    points = cKDTree(trunk[:, :2])
    for c in peaks(centres, levels + tie_break, cfg.trunk_min_levels, cfg.trunk_nms_radius_m):
        # one mean-shift step from the peak cell's centre: the axis within the cell, not at its corner
        axis = trunk[points.query_ball_point(centres[c], cfg.trunk_radius_m), :2].mean(axis=0)
        idx = np.asarray(points.query_ball_point(axis, cfg.trunk_radius_m), np.int64)
        n_fine = int(is_fine[idx].sum())
        # the two sources' evidence adds up: 2 of 3 voxels and 10 of 15 Gaussians make a trunk
        enough = n_fine / cfg.trunk_min_fine_points + (len(idx) - n_fine) / cfg.trunk_min_voxels >= 1.0
        # its points: the finer source where it suffices alone, else the voxels, else both together
        own = (idx[is_fine[idx]] if n_fine >= cfg.trunk_min_fine_points else
               idx[~is_fine[idx]] if len(idx) - n_fine >= cfg.trunk_min_voxels else idx)
        if enough and h[idx].min() <= cfg.trunk_max_foot_m:
            out.append(TrunkCandidate(trunk[own], int(levels[c])))
    return out


def _gap_candidates(strong: list[TrunkCandidate], cloud: LabelledPoints, fine: LabelledPoints | None,
                   ground: GroundModel, cfg: InventoryConfig) -> list[TrunkCandidate]:
    """The trunks found when voxels seen by only `row_fill_min_observations` keyframes count,
    farther than `trunk_nms_radius_m` from every `strong` one: candidates for the rows' gaps."""
    if cfg.row_fill_min_observations >= cfg.trunk_min_observations:
        return []
    weaker = replace(cfg, trunk_min_observations=cfg.row_fill_min_observations)
    found = _trunk_candidates(cloud, fine, ground, weaker)
    if not strong or not found:
        return found
    axes = cKDTree(np.array([np.median(t.points[:, :2], axis=0) for t in strong]))
    return [t for t in found if axes.query(np.median(t.points[:, :2], axis=0))[0] > cfg.trunk_nms_radius_m]


def _column_votes(points: list[LabelledPoints], xy: np.ndarray, ground_z: float, cfg: InventoryConfig
                  ) -> tuple[int, int]:
    """(canopy, trellis) points within `column_radius_m` of the axis at `xy` (2,), between the
    trunk band's top and `column_top_m` above the ground `ground_z`: above a trunk stands the
    leader (canopy), above a post's foot the post (trellis)."""
    canopy = trellis = 0
    for pts in points:
        near = pts.within(xy, cfg.column_radius_m)
        h = pts.xyz[near, 2] - ground_z
        labels = pts.labels[near][(h > cfg.trunk_max_height_m) & (h <= cfg.column_top_m)]
        canopy += int((labels == CANOPY).sum())
        trellis += int((labels == TRELLIS).sum())
    return canopy, trellis


def _separate(trunks: list[TrunkCandidate], posts: Table, points: list[LabelledPoints], ground: GroundModel,
              cfg: InventoryConfig) -> tuple[list[TrunkCandidate], Table]:
    """Trunk candidates that are posts' feet (a post's foot labelled trunk): a candidate is a tree
    unless the columns above it and above the posts within `post_exclusion_m` (one object) hold
    more trellis than canopy points (`_column_votes`), or none of either beside a post; a candidate read as a post becomes one
    where there is none within `post_min_spacing_m` (its top: the column's highest trellis
    point). Returns the trees' trunks and the posts (renumbered)."""
    post_xy = np.column_stack([posts["x"], posts["y"]])
    trees, new_posts = [], []
    for trunk in trunks:
        pts = trunk.points
        xy = np.median(pts[:, :2], axis=0)
        gz = ground.height(xy[None])[0]
        gz = pts[:, 2].min() if not np.isfinite(gz) else gz
        near = np.linalg.norm(post_xy - xy, axis=1) < cfg.post_exclusion_m if len(post_xy) else np.zeros(0, bool)
        # one object: the columns above the candidate and above the posts beside it vote together
        votes = [_column_votes(points, c, gz, cfg) for c in [xy, *post_xy[near]]]
        canopy, trellis = (sum(v) for v in zip(*votes))
        if canopy >= trellis and (canopy > 0 or not near.any()):
            trees.append(trunk)
        elif not len(post_xy) or np.linalg.norm(post_xy - xy, axis=1).min() >= cfg.post_min_spacing_m:
            top = max(p.xyz[near_idx[p.labels[near_idx] == TRELLIS], 2].max(initial=-np.inf)
                      for p in points for near_idx in [p.within(xy, cfg.column_radius_m)])
            new_posts.append([*xy, gz, top - gz + 0.5 * points[0].spacing_m])
    extra = np.array(new_posts).reshape(-1, 4)
    kept = {c: np.concatenate([posts[c], extra[:, k]]) for c, k in (("x", 0), ("y", 1), ("z", 2), ("height_m", 3))}
    kept["row"] = np.zeros(len(kept["x"]), np.int64)
    kept["post_id"] = np.arange(len(kept["x"]))
    return trees, make_table("posts", **kept)


def _row_rules(feet_xy: np.ndarray, strength: np.ndarray, weak: np.ndarray, viewpoints: np.ndarray,
               cfg: InventoryConfig) -> np.ndarray:
    """(T,) which of the (T, 2) trunk feet are trees by the row structure (orchard trees are
    planted on straight rows at a regular spacing), given each one's column `strength` (T,) and
    whether it is a `weak` (T,) gap candidate:
    1. seen from a keyframe within `view_range_m` (when viewpoints are given);
    2. within `row_max_offset_m` of the line of its row (`rows_of`) (`row_lines`, a robust fit: one
       stray detection does not move it); the rows are those of the strong trunks, a weak one
       belongs to the row whose line is nearest;
    3. of two in a row closer than `trunk_merge_fraction` of the median spacing of neighbours
       along the rows (one trunk split in two by occlusion or noise), the stronger; a weak one
       is weaker than every strong one."""
    keep = np.ones(len(feet_xy), bool)
    if len(viewpoints) and len(feet_xy):
        keep &= cKDTree(viewpoints).query(feet_xy)[0] <= cfg.view_range_m
    strong = keep & ~weak
    direction = row_direction(feet_xy[strong])
    rows = np.full(len(feet_xy), -1, np.int64)
    rows[strong] = rows_of(feet_xy[strong], direction, cfg.row_gap_m)
    lines = row_lines(feet_xy[strong], rows[strong], direction)
    if not lines:
        return np.zeros(len(feet_xy), bool)
    offsets = row_offsets(feet_xy, lines, direction)     # (T, R); rows_of numbers the rows 0..R-1
    joins = keep & weak
    rows[joins] = offsets[joins].argmin(axis=1)
    own = np.full(len(feet_xy), np.inf)
    own[rows >= 0] = offsets[rows >= 0, rows[rows >= 0]]
    keep &= own <= cfg.row_max_offset_m
    ranked = strength - np.where(weak, strength.max(initial=0.0) + 1.0, 0.0)
    return keep & _merge_close(feet_xy, ranked, rows, keep, direction, cfg.trunk_merge_fraction)


def _merge_close(feet_xy: np.ndarray, strength: np.ndarray, rows: np.ndarray, keep: np.ndarray,
                 direction: np.ndarray, fraction: float) -> np.ndarray:
    """(T,) which of the `keep` trunks survive merging: of two in a row closer than `fraction` of
    the row spacing, the weaker goes (non-maximum suppression, strongest first). The spacing is
    the median distance between neighbours along the rows among the survivors: split trunks pull
    it down, so it is found by fixed-point iteration from the unmerged trunks (each round merges
    from `keep` again with the new spacing; a few rounds)."""
    along = feet_xy @ direction
    survivors = keep.copy()
    for _ in range(len(feet_xy)):
        steps = [np.linalg.norm(np.diff(feet_xy[m][np.argsort(along[m])], axis=0), axis=1)
                 for m in (survivors & (rows == r) for r in np.unique(rows[survivors]))]
        steps = np.concatenate(steps + [np.zeros(0)])
        if not len(steps):
            break
        merge_m = fraction * float(np.median(steps))
        merged = keep.copy()
        for t in np.argsort(-strength, kind="stable"):
            if merged[t]:
                close = merged & (rows == rows[t]) & (np.linalg.norm(feet_xy - feet_xy[t], axis=1) < merge_m)
                close[t] = False
                merged &= ~close
        if (merged == survivors).all():
            break
        survivors = merged
    return survivors


def _posts_of_rows(posts: Table, feet_xy: np.ndarray, cfg: InventoryConfig) -> Table:
    """The posts farther than `post_exclusion_m` from every tree's (T, 2) foot (closer, the post
    is the tree's leader labelled trellis) and within `row_max_offset_m` of a row's line (posts stand in the rows, at their ends and between trees)."""
    post_xy = np.column_stack([posts["x"], posts["y"]])
    if not len(post_xy) or not len(feet_xy):
        return posts
    keep = cKDTree(feet_xy).query(post_xy)[0] >= cfg.post_exclusion_m
    direction = row_direction(feet_xy)
    lines = row_lines(feet_xy, rows_of(feet_xy, direction, cfg.row_gap_m), direction)
    keep &= row_offsets(post_xy, lines, direction).min(axis=1) <= cfg.row_max_offset_m
    kept = {c: v[keep] for c, v in posts.items()}
    kept["post_id"] = np.arange(int(keep.sum()))
    return make_table("posts", **kept)


def trunk_centre(points: np.ndarray, viewpoints: np.ndarray, cfg: InventoryConfig) -> np.ndarray:
    """(2,) trunk axis xy from its (M, 3) surface points seen from the (K, 2) viewpoints' side.

    The points lie on the side facing the cameras, so their median is nearer to the cameras than
    the axis by about a radius (more with stereo noise in front of the surface). The axis lies
    at the depth of the silhouette, the trunk's sides, where the deepest surface points are: the
    `trunk_silhouette_percentile` of the points' depth along the mean viewing direction (from
    viewpoints within `view_range_m`). Across that direction: the median. Without viewpoints in
    range: the median."""
    centre = np.median(points[:, :2], axis=0)
    v = viewpoints - centre
    r = np.linalg.norm(v, axis=1)
    near = (r <= cfg.view_range_m) & (r > 0)
    if not near.any():
        return centre
    towards = (v[near] / r[near, None]).mean(axis=0)
    if np.linalg.norm(towards) < 1e-6:   # seen from all around: the median is unbiased
        return centre
    away = -towards / np.linalg.norm(towards)
    depth = (points[:, :2] - centre) @ away
    return centre + away * np.percentile(depth, cfg.trunk_silhouette_percentile)


def _trunk_diameter(fine: LabelledPoints | None, foot: np.ndarray) -> float:
    """Trunk diameter [m] at TRUNK_DIAMETER_HEIGHT_M: a circle through the fine trunk points within
    0.1 m of that height and TRUNK_AXIS_WINDOW_M of the axis; NaN without fine points there, or
    when the circle is wider than that window (an arc seen from one side, too flat to fix it)."""
    if fine is None:
        return float("nan")
    pts = fine.of(TRUNK)
    near = ((np.abs(pts[:, 2] - foot[2] - TRUNK_DIAMETER_HEIGHT_M) <= 0.1)
            & (np.linalg.norm(pts[:, :2] - foot[:2], axis=1) <= TRUNK_AXIS_WINDOW_M))
    d = circle_diameter(pts[near, :2])
    return d if d <= 2.0 * TRUNK_AXIS_WINDOW_M else float("nan")


def _crowns(cloud: LabelledPoints, feet: np.ndarray, cfg: InventoryConfig) -> dict[str, np.ndarray]:
    """Tree height, trunk height and canopy volume per tree (T,) from its canopy and fruit voxels."""
    n = len(feet)
    height, first_branch, volume = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
    crown = np.concatenate([cloud.of(CANOPY), cloud.of(FRUIT)])
    is_canopy = np.arange(len(crown)) < len(cloud.of(CANOPY))
    if n == 0 or len(crown) == 0:
        return {"tree_height_m": height, "trunk_height_m": first_branch, "canopy_volume_m3": volume}
    d, owner = cKDTree(feet[:, :2]).query(crown[:, :2], distance_upper_bound=cfg.crown_reach_m)
    for t in range(n):
        mine = owner == t
        pts = crown[mine]
        if not len(pts):
            continue
        r = d[mine]
        rel = pts[:, 2] - feet[t, 2]
        top = r <= cfg.crown_top_radius_m
        height[t] = rel[top].max() + 0.5 * cloud.spacing_m if top.any() else np.nan
        low = (r <= cfg.first_branch_radius_m) & is_canopy[mine]
        first_branch[t] = rel[low].min() - 0.5 * cloud.spacing_m if low.any() else np.nan
        volume[t] = hull_volume(pts[is_canopy[mine]])
    return {"tree_height_m": height, "trunk_height_m": first_branch, "canopy_volume_m3": volume}


def detect_fruit(points: LabelledPoints, ground: GroundModel, cfg: InventoryConfig) -> dict[str, np.ndarray]:
    """Fruit centres (F, 3), diameters (F,) and fallen flags (F,) from the fruit-labelled points."""
    fruit = points.of(FRUIT)
    centres, diameters = [], []
    # at least face and edge neighbours of the voxel grid: one fruit fills one or two voxels
    eps = max(cfg.fruit_cluster_eps_m, 1.5 * points.spacing_m)
    for idx in cluster_members(dbscan(fruit, eps, 1)):
        c = fruit[idx].mean(axis=0)
        centres.append(c)
        diameters.append(2.0 * np.linalg.norm(fruit[idx] - c, axis=1).max() + points.spacing_m)
    c = np.array(centres).reshape(-1, 3)
    g = ground.height(c[:, :2])
    fallen = np.isfinite(g) & (c[:, 2] - g <= cfg.fruit_fallen_max_height_m)
    return {"xyz": c, "diameter_m": np.asarray(diameters, np.float64), "fallen": fallen.astype(np.int64)}


def build_inventory(cloud: LabelledPoints, cfg: InventoryConfig = InventoryConfig(),
                    fine: LabelledPoints | None = None, viewpoints: np.ndarray | None = None) -> dict[str, Table]:
    """The trees, fruit and posts tables (data.inventory_files) of a labelled cloud; `fine`: the
    Gaussian map's labelled centres, for trunks, posts, fruit and trunk diameters (NaN diameters
    without it); `viewpoints`: (K, 2) xy of the keyframe cameras, which side the trunks were seen
    from (`trunk_centre`; None: the trunk points' median)."""
    viewpoints = np.zeros((0, 2)) if viewpoints is None else np.asarray(viewpoints, np.float64).reshape(-1, 2)
    ground = GroundModel(cloud.of(GROUND), cfg.ground_neighbours, cfg.ground_radius_m)
    posts = detect_posts(cloud, fine, ground, cfg)
    sources = [cloud] + ([fine] if fine is not None else [])
    strong = _trunk_candidates(cloud, fine, ground, cfg)
    trunks, posts = _separate(strong, posts, sources, ground, cfg)
    gap_trunks, _ = _separate(_gap_candidates(strong, cloud, fine, ground, cfg), posts, sources, ground, cfg)
    weak = np.arange(len(trunks) + len(gap_trunks)) >= len(trunks)
    trunks = trunks + gap_trunks
    feet_xy = np.array([trunk_centre(t.points, viewpoints, cfg) for t in trunks]).reshape(-1, 2)
    sizes = np.array([len(t.points) for t in trunks], np.float64)
    strength = np.array([t.levels for t in trunks], np.float64) + sizes / (sizes.max(initial=0.0) + 1.0)
    trees_here = _row_rules(feet_xy, strength, weak, viewpoints, cfg)
    trunks, feet_xy = [t for t, k in zip(trunks, trees_here) if k], feet_xy[trees_here]
    posts = _posts_of_rows(posts, feet_xy, cfg)
    posts_xy = np.column_stack([posts["x"], posts["y"]])
    gz = ground.height(feet_xy)
    lowest = np.array([t.points[:, 2].min() - 0.5 * cloud.spacing_m for t in trunks])
    feet = np.column_stack([feet_xy, np.where(np.isfinite(gz), gz, lowest) if len(trunks) else np.zeros(0)])
    direction = row_direction(feet_xy)
    rows = rows_of(feet_xy, direction, cfg.row_gap_m)
    if len(posts_xy):   # a post belongs to the row of its nearest tree (posts stand in the rows)
        posts["row"] = rows[cKDTree(feet_xy).query(posts_xy)[1]] if len(feet_xy) else posts["row"]
    fruit = detect_fruit(fine if fine is not None and len(fine.of(FRUIT)) else cloud, ground, cfg)
    fruit_tree = np.full(len(fruit["xyz"]), -1, np.int64)
    if len(feet) and len(fruit_tree):
        d, i = cKDTree(feet_xy).query(fruit["xyz"][:, :2], distance_upper_bound=cfg.crown_reach_m)
        fruit_tree = np.where(np.isfinite(d), i, -1)
    hanging = fruit_tree[(fruit["fallen"] == 0) & (fruit_tree >= 0)]
    trees = make_table("trees", tree_id=np.arange(len(feet)), row=rows, trunk_x=feet[:, 0], trunk_y=feet[:, 1],
                       trunk_z=feet[:, 2], trunk_diameter_m=[_trunk_diameter(fine, f) for f in feet],
                       fruit_count=np.bincount(hanging, minlength=len(feet)), **_crowns(cloud, feet, cfg))
    return {"trees": trees, "posts": posts,
            "fruit": make_table("fruit", x=fruit["xyz"][:, 0], y=fruit["xyz"][:, 1], z=fruit["xyz"][:, 2],
                                diameter_m=fruit["diameter_m"], tree_id=fruit_tree, fallen=fruit["fallen"])}
