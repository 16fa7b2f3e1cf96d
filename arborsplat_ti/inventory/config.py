"""Parameters of the per-tree inventory (`--set inventory.KEY=VALUE`); metres, world frame z-up.

Heights are above the local ground, which is estimated from the cloud's ground voxels. The
defaults are set from the generator's orchards (trunks 0.6-0.95 m to the first branch, posts
3.0-3.3 m, trees 0.9-1.5 m apart in rows 3.2-3.8 m apart, fruit 7-8 cm) and a 10 cm voxel cloud;
the trunk and row rules were tuned on three presets (apple dormancy and flowering, pear
flowering) and checked on the other three and on another seed (README, inventory). The spacing
of the trees along the rows is not a setting: it is measured from the detections.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class InventoryConfig:
    enabled: bool = True                # written by every run that fused
    # Ground model: the median height of the nearest ground voxels.
    ground_neighbours: int = 16
    ground_radius_m: float = 2.0        # farther ground voxels do not count; none: the lowest point nearby
    # Trunks: vertical columns of trunk points on a ground-plane grid, the highest column within
    # a radius is a trunk axis (build._trunk_candidates).
    trunk_max_height_m: float = 1.4     # trunk voxels above this are not searched (crown, noise)
    trunk_grid_m: float = 0.05          # ground-plane cells the columns are counted on (half a voxel)
    trunk_radius_m: float = 0.15        # a trunk's points lie this close to its axis (radius <= 0.1 m + stereo noise)
    trunk_min_levels: int = 3           # distinct height levels (voxel size) in the column: a streak crosses 1-2
    trunk_nms_radius_m: float = 0.3     # one axis within this radius (fruit trees stand >= 0.5 m apart in a row)
    trunk_min_voxels: int = 3
    trunk_min_fine_points: int = 15     # or this many of the map's trunk Gaussians
    trunk_max_foot_m: float = 0.4       # its lowest point at most this high: a trunk stands on the ground
    trunk_min_observations: int = 2     # voxels seen from fewer keyframes are left out (stray matches)
    trunk_silhouette_percentile: float = 75.0   # depth of the sides among the surface points (stereo bleed lies behind)
    view_range_m: float = 8.0           # keyframes within this distance say which side a trunk was seen from;
    #                                     a trunk farther from every keyframe is not reported
    # Posts: trellis voxels in columns that reach high above the trunks (wires are thin rows).
    post_min_levels: int = 8            # distinct 10 cm levels in the column (3x3 cells) of trellis voxels
    post_min_top_m: float = 1.5         # the column must reach this high (trunks mislabelled trellis do not)
    post_cluster_eps_m: float = 0.2
    post_min_points: int = 5            # voxels and fine points of a post's cluster
    post_min_spacing_m: float = 1.0     # posts stand 8-12 m apart along a row
    post_exclusion_m: float = 0.3       # a trunk and a post this close are one object: which?
    column_radius_m: float = 0.15       # the column above a trunk cluster that says tree or post
    column_top_m: float = 2.5
    # Crowns: canopy and fruit voxels go to the nearest trunk within reach.
    crown_reach_m: float = 1.2
    crown_top_radius_m: float = 0.6     # the top is searched within this radius of the trunk axis
    first_branch_radius_m: float = 0.3  # the first branch: lowest canopy voxel this close to the axis
    # Fruit: fruit-labelled points clustered in 3-D; lower than this above ground: fallen.
    fruit_cluster_eps_m: float = 0.05   # Gaussian centres (at least 1.5 voxels for the cloud)
    fruit_fallen_max_height_m: float = 0.3
    # Rows (build._row_rules): trees stand on straight rows at a regular spacing.
    row_gap_m: float = 1.0              # trunks farther apart across the row direction: another row
    row_max_offset_m: float = 0.3       # from the row's line: planting tolerance (~0.1 m) + mapping error
    # of two trunks of a row closer than this x the median spacing, the weaker goes (a split trunk, a
    # streak between two trees: planted rows keep their spacing within about +-20 %)
    trunk_merge_fraction: float = 0.6
    # gaps of a row (build, "Gaps"): a trunk whose voxels this many keyframes saw is a tree where the
    # rows expect one (on a row line, a merge distance from the row's trees); = trunk_min_observations: off
    row_fill_min_observations: int = 1

    def to_dict(self) -> dict:
        return asdict(self)
