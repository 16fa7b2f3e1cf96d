"""The per-tree inventory from the semantic cloud (and the Gaussian map's centres, where finer).

1. Ground: the median height of the nearest ground voxels (`GroundModel`); every height below
   is above it.
2. Posts: trellis voxels whose 3x3 column holds at least `post_min_levels` distinct 10 cm levels
   and reaches `post_min_top_m` (wires are rows of one level each, a trunk read as trellis stays
   low), clustered on the ground plane; a post's foot is its cluster's median xy, its height its
   highest voxel above the ground.
3. Trunks: trunk voxels up to `trunk_max_height_m`, seen by `trunk_min_observations` keyframes,
   with the Gaussian map's trunk centres (the map holds trunks beyond the cloud's stereo range
   gate), clustered on the ground plane; a cluster with enough of either, spanning
   `trunk_min_span_m` in height and not at a post, is a tree. Its foot is the axis on the ground:
   at the depth of the trunk's silhouette seen from the keyframes (`trunk_centre`).
4. Rows: the trees' nearest-neighbour heading is the row direction; across it, gaps wider than
   `row_gap_m` separate rows (numbered from the right of the direction).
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

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..classes import CANOPY, FRUIT, GROUND, TRELLIS, TRUNK
from ..data.inventory_files import TRUNK_DIAMETER_HEIGHT_M, Table, empty_table, make_table
from ..geometry import hull_volume
from .config import InventoryConfig
from .geometry import GroundModel, circle_diameter, cluster_members, dbscan, row_direction, rows_of

TRUNK_AXIS_WINDOW_M = 0.25    # trunk points this close to the axis fix its diameter (orchard trunks < 0.5 m)


@dataclass
class LabelledPoints:
    """Points with class ids: the semantic cloud's voxel centres, or the Gaussian map's centres."""

    xyz: np.ndarray                 # (N, 3) float64 world [m]
    labels: np.ndarray              # (N,) uint8 class ids
    spacing_m: float                # typical distance between neighbours (voxel size for the cloud)
    observations: np.ndarray | None = None   # (N,) keyframes that saw each point; None: not known

    def of(self, cls: int, min_observations: int = 0) -> np.ndarray:
        keep = self.labels == cls
        if min_observations and self.observations is not None:
            keep &= self.observations >= min_observations
        return self.xyz[keep]


def _column_levels(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """(N,) number of distinct `cell_m` levels among the points in each point's 3x3 column of cells."""
    ijk = np.floor(xyz / cell_m).astype(np.int64)
    cells = {}
    for (i, j, k) in np.unique(ijk, axis=0):
        cells.setdefault((i, j), set()).add(k)
    out = np.zeros(len(xyz), np.int64)
    for n, (i, j, _) in enumerate(ijk):
        levels = set()
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                levels |= cells.get((i + di, j + dj), set())
        out[n] = len(levels)
    return out


def detect_posts(cloud: LabelledPoints, fine: LabelledPoints | None, ground: GroundModel, cfg: InventoryConfig
                 ) -> Table:
    """Posts from the trellis voxels and the fine trellis points together (module docstring, 2.);
    of two closer than `post_min_spacing_m` (one post smeared by stereo noise) the larger is kept."""
    trellis = np.concatenate([cloud.of(TRELLIS)] + ([fine.of(TRELLIS)] if fine is not None else []))
    if len(trellis) == 0:
        return empty_table("posts")
    h = trellis[:, 2] - np.nan_to_num(ground.height(trellis[:, :2]), nan=trellis[:, 2].min())
    column = _column_levels(trellis, cloud.spacing_m) >= cfg.post_min_levels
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


def _trunk_clusters(cloud: LabelledPoints, fine: LabelledPoints | None, ground: GroundModel,
                    cfg: InventoryConfig) -> list[np.ndarray]:
    """The trunk points (M_k, 3) of each tree: the cloud's trunk voxels and the fine trunk points
    (Gaussian centres) together, clustered on the ground plane; a cluster is a trunk when it holds
    `trunk_min_voxels` voxels or `trunk_min_fine_points` fine points and spans `trunk_min_span_m`
    in height. Each trunk's points are its fine points where it has
    enough of them (finer than the voxel grid), else its voxels."""
    voxels = cloud.of(TRUNK, cfg.trunk_min_observations)
    finer = fine.of(TRUNK) if fine is not None else np.zeros((0, 3))
    trunk = np.concatenate([voxels, finer])
    is_fine = np.arange(len(trunk)) >= len(voxels)
    if len(trunk) == 0:
        return []
    g = ground.height(trunk[:, :2])
    low = ~np.isfinite(g) | (trunk[:, 2] - np.nan_to_num(g) <= cfg.trunk_max_height_m)
    trunk, is_fine = trunk[low], is_fine[low]
    out = []
    for idx in cluster_members(dbscan(trunk[:, :2], cfg.trunk_cluster_eps_m, 1)):
        n_fine = int(is_fine[idx].sum())
        pts = trunk[idx[is_fine[idx]]] if n_fine >= cfg.trunk_min_fine_points else trunk[idx[~is_fine[idx]]]
        enough = n_fine >= cfg.trunk_min_fine_points or len(idx) - n_fine >= cfg.trunk_min_voxels
        if enough and np.ptp(pts[:, 2]) >= cfg.trunk_min_span_m:
            out.append(pts)
    return out


def _column_votes(points: list[LabelledPoints], xy: np.ndarray, ground_z: float, cfg: InventoryConfig
                  ) -> tuple[int, int]:
    """(canopy, trellis) points within `column_radius_m` of the axis at `xy` (2,), between the
    trunk band's top and `column_top_m` above the ground `ground_z`: above a trunk stands the
    leader (canopy), above a post's foot the post (trellis)."""
    canopy = trellis = 0
    for pts in points:
        near = np.linalg.norm(pts.xyz[:, :2] - xy, axis=1) <= cfg.column_radius_m
        h = pts.xyz[:, 2] - ground_z
        band = near & (h > cfg.trunk_max_height_m) & (h <= cfg.column_top_m)
        canopy += int((pts.labels[band] == CANOPY).sum())
        trellis += int((pts.labels[band] == TRELLIS).sum())
    return canopy, trellis


def _separate(trunks: list[np.ndarray], posts: Table, points: list[LabelledPoints], ground: GroundModel,
              cfg: InventoryConfig) -> tuple[list[np.ndarray], Table]:
    """Trunk clusters that are posts' feet (a post's foot labelled trunk) and posts that are
    trees (a leader labelled trellis): a trunk cluster is a tree unless the column above it holds
    more trellis than canopy points (`_column_votes`); a post closer than `post_exclusion_m` to a
    tree is dropped, and a trunk cluster read as a post becomes one where there is none within
    `post_min_spacing_m` (its top: the column's highest trellis point). Returns the trees' trunk points and the posts (renumbered)."""
    post_xy = np.column_stack([posts["x"], posts["y"]])
    keep_post = np.ones(len(post_xy), bool)
    trees, new_posts = [], []
    for pts in trunks:
        xy = np.median(pts[:, :2], axis=0)
        gz = ground.height(xy[None])[0]
        gz = pts[:, 2].min() if not np.isfinite(gz) else gz
        canopy, trellis = _column_votes(points, xy, gz, cfg)
        near = np.linalg.norm(post_xy - xy, axis=1) < cfg.post_exclusion_m if len(post_xy) else np.zeros(0, bool)
        if canopy >= trellis and (canopy > 0 or not near.any()):
            trees.append(pts)
            keep_post &= ~near
        elif not len(post_xy) or np.linalg.norm(post_xy - xy, axis=1).min() >= cfg.post_min_spacing_m:
            top = max(p.xyz[(p.labels == TRELLIS) & (np.linalg.norm(p.xyz[:, :2] - xy, axis=1) <= cfg.column_radius_m),
                            2].max(initial=-np.inf) for p in points)
            new_posts.append([*xy, gz, top - gz + 0.5 * points[0].spacing_m])
    extra = np.array(new_posts).reshape(-1, 4)
    kept = {c: np.concatenate([v[keep_post], extra[:, k]]) if c in ("x", "y", "z", "height_m") else v[keep_post]
            for c, k, v in ((c, {"x": 0, "y": 1, "z": 2, "height_m": 3}.get(c, 0), v) for c, v in posts.items())}
    kept["row"] = np.zeros(len(kept["x"]), np.int64)
    kept["post_id"] = np.arange(len(kept["x"]))
    return trees, make_table("posts", **kept)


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
    trunks, posts = _separate(_trunk_clusters(cloud, fine, ground, cfg), posts,
                              [cloud] + ([fine] if fine is not None else []), ground, cfg)
    posts_xy = np.column_stack([posts["x"], posts["y"]])
    feet_xy = np.array([trunk_centre(p, viewpoints, cfg) for p in trunks]).reshape(-1, 2)
    gz = ground.height(feet_xy)
    lowest = np.array([p[:, 2].min() - 0.5 * cloud.spacing_m for p in trunks])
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
