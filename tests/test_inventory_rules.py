"""The inventory's trunk and row rules on small synthetic point sets: trunks as vertical columns
(a streak of noise neither links two trunks nor makes one), trunks stand on the ground, the rows'
lines and spacing weed out stray and split detections, and what counts as seen."""
from __future__ import annotations

import numpy as np

from arborsplat_ti.classes import GROUND, TRUNK
from arborsplat_ti.evaluation.inventory import seen_mask
from arborsplat_ti.inventory import InventoryConfig, LabelledPoints, build_inventory
from arborsplat_ti.inventory.build import _row_rules
from arborsplat_ti.inventory.geometry import row_direction

VOXEL = 0.1
FINE = 0.02
TREES_X = (0.0, 0.9, 1.8, 2.7)     # one row along +x at y = 0, 0.9 m apart (a dense apple row)


def _ground() -> LabelledPoints:
    gx, gy = np.meshgrid(np.arange(-2, 5, VOXEL) + 0.05, np.arange(-2, 3, VOXEL) + 0.05)
    xyz = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -0.05)])
    return LabelledPoints(xyz, np.full(len(xyz), GROUND, np.uint8), VOXEL, np.full(len(xyz), 3))


def _trunk(x: float, y: float, z0: float = 0.0, z1: float = 0.9, radius: float = 0.05) -> np.ndarray:
    """(M, 3) surface points of a vertical trunk: rings every 5 cm from z0 to z1."""
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    return np.concatenate([np.column_stack([x + radius * np.cos(a), y + radius * np.sin(a), np.full(12, z)])
                           for z in np.arange(z0, z1, 0.05)])


def _fine(*parts: np.ndarray) -> LabelledPoints:
    xyz = np.concatenate(parts)
    return LabelledPoints(xyz, np.full(len(xyz), TRUNK, np.uint8), FINE)


def _feet(fine: LabelledPoints) -> np.ndarray:
    trees = build_inventory(_ground(), fine=fine)["trees"]
    return np.column_stack([trees["trunk_x"], trees["trunk_y"]])


def test_trunks_linked_by_a_streak_are_found_apart():
    """A horizontal streak of trunk-labelled points at 0.5 m runs through all four trunks (2 cm
    apart: one chain for a clustering by distance); each trunk is found once, on its axis, and
    the streak makes none between them."""
    streak = np.column_stack([np.arange(-0.3, 3.0, FINE), np.zeros(165), np.full(165, 0.5)])
    feet = _feet(_fine(*[_trunk(x, 0.0) for x in TREES_X], streak))
    assert len(feet) == len(TREES_X)
    np.testing.assert_allclose(feet[np.argsort(feet[:, 0])], [[x, 0.0] for x in TREES_X], atol=0.03)


def test_a_column_in_the_crown_is_not_a_trunk():
    """A branch labelled trunk, 0.7-1.3 m above the ground in the row, does not reach the ground."""
    feet = _feet(_fine(*[_trunk(x, 0.0) for x in TREES_X[:2]], _trunk(TREES_X[3], 0.0, 0.7, 1.3)))
    assert len(feet) == 2 and np.abs(feet[:, 0] - TREES_X[3]).min() > 0.5
    assert len(_feet(_fine(*[_trunk(x, 0.0) for x in TREES_X[:2]], _trunk(TREES_X[3], 0.0, 0.3, 0.9)))) == 3


def test_voxels_and_gaussians_add_up_to_a_trunk():
    """Two trunk voxels and ten trunk Gaussians: neither enough alone (3 voxels or 15 Gaussians),
    together a trunk."""
    cloud = _ground()
    vox = np.array([[2.05, 0.05, 0.15], [2.05, 0.05, 0.45]])
    cloud = LabelledPoints(np.concatenate([cloud.xyz, vox]),
                           np.concatenate([cloud.labels, np.full(2, TRUNK, np.uint8)]), VOXEL,
                           np.concatenate([cloud.observations, np.full(2, 3)]))
    fine = _fine(np.column_stack([np.full(10, 2.03), np.full(10, 0.03), np.linspace(0.05, 0.8, 10)]))
    trees = build_inventory(cloud, fine=fine)["trees"]
    assert len(trees["trunk_x"]) == 1
    assert build_inventory(cloud, fine=_fine(fine.xyz[:4]))["trees"]["trunk_x"].size == 0


def test_row_rules_drop_stray_split_and_far_detections():
    """Two rows of six trees 1 m apart: a detection 0.6 m off its row's line, a weaker second
    detection 0.35 m from a trunk (split by occlusion), a weak one midway between two trees and
    one beyond the keyframes' range go; the trees stay."""
    rows = [(x, y) for y in (0.0, 3.5) for x in np.arange(6.0)]
    stray, split, midway, far = (2.5, 0.6), (3.3, 0.1), (1.5, 3.5), (5.0, 12.0)
    feet = np.array(rows + [stray, split, midway, far])
    strength = np.array([9.0] * len(rows) + [9.0, 4.0, 5.0, 9.0])
    viewpoints = np.column_stack([np.arange(6.0), np.full(6, 1.75)])
    keep = _row_rules(feet, strength, np.zeros(len(feet), bool), viewpoints, InventoryConfig())
    assert keep[: len(rows)].all() and not keep[len(rows):].any()
    # without the spacing rule the split and midway detections would stay: it is the rule that drops them
    loose = _row_rules(feet, strength, np.zeros(len(feet), bool), viewpoints, InventoryConfig(trunk_merge_fraction=0.0))
    assert loose[len(rows) + 1] and loose[len(rows) + 2]


def test_weak_trunks_fill_the_gaps_of_the_rows_the_strong_ones_draw():
    """Two rows of trees 1 m apart with a gap (x = 3) and a third 'row' made of weak candidates
    only: the weak one in the gap and the one extending a row stay; weak ones off the lines, half
    a spacing from a tree, or lined up on their own (they draw no row) go."""
    rows = [(x, y) for y in (0.0, 3.5) for x in (0.0, 1.0, 2.0, 4.0, 5.0)]
    in_gap, row_end, off_line, half, own_row = (3.0, 0.05), (6.0, 3.5), (3.0, 1.0), (4.5, 0.0), [(x, 7.0) for x in range(4)]
    feet = np.array(rows + [in_gap, row_end, off_line, half, *own_row])
    weak = np.arange(len(feet)) >= len(rows)
    strength = np.where(weak, 9.5, 3.0)            # even stronger columns: weak ones never win a merge
    viewpoints = np.column_stack([np.arange(7.0), np.full(7, 1.75)])
    keep = _row_rules(feet, strength, weak, viewpoints, InventoryConfig())
    assert keep[: len(rows)].all() and keep[len(rows)] and keep[len(rows) + 1]
    assert not keep[len(rows) + 2:].any()
    # as strong trunks the row of four would be a row, and the one at half a spacing would win
    strong = _row_rules(feet, strength, np.zeros(len(feet), bool), viewpoints, InventoryConfig())
    assert strong[-4:].all() and strong[len(rows) + 3]


def test_a_trunk_one_keyframe_saw_is_a_tree_in_a_gap_of_its_row():
    """A row of trunk voxel columns 1 m apart whose middle one only one keyframe saw: found as the
    row's gap with gap filling on (the default), not with it off; alone it is no tree."""
    cloud = _ground()
    columns = [np.column_stack([np.full(9, x + 0.05), np.full(9, 0.05), np.arange(9) * VOXEL + 0.05])
               for x in (-1.0, 0.0, 1.0, 2.0, 3.0)]
    seen_by = [3, 3, 1, 3, 3]
    with_row = LabelledPoints(np.concatenate([cloud.xyz, *columns]),
                              np.concatenate([cloud.labels, np.full(45, TRUNK, np.uint8)]), VOXEL,
                              np.concatenate([cloud.observations, np.repeat(seen_by, 9)]))
    viewpoints = np.column_stack([np.arange(-1.0, 4.0), np.full(5, 1.75)])
    found = build_inventory(with_row, viewpoints=viewpoints)["trees"]["trunk_x"]
    assert len(found) == 5 and np.abs(np.sort(found) - np.arange(-1.0, 4.0) - 0.05).max() < 0.1
    off = InventoryConfig(row_fill_min_observations=InventoryConfig().trunk_min_observations)
    assert len(build_inventory(with_row, off, viewpoints=viewpoints)["trees"]["trunk_x"]) == 4
    alone = LabelledPoints(np.concatenate([cloud.xyz, columns[2]]),
                           np.concatenate([cloud.labels, np.full(9, TRUNK, np.uint8)]), VOXEL,
                           np.concatenate([cloud.observations, np.full(9, 1)]))
    assert len(build_inventory(alone, viewpoints=viewpoints)["trees"]["trunk_x"]) == 0


def test_row_direction_ignores_split_detections():
    rng = np.random.default_rng(3)
    heading = np.deg2rad(30.0)
    d, n = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
    trees = np.array([k * 0.9 * d + r * 3.2 * n for r in range(3) for k in range(10)])
    splits = trees[::2] + rng.uniform(-0.45, 0.45, (15, 2))    # every second trunk split at random
    est = row_direction(np.concatenate([trees, splits]))
    assert np.degrees(np.arccos(abs(est @ d))) < 1.5


def test_a_tree_is_seen_along_a_stretch_of_its_trunk():
    """A camera 1 m above the ground looking along +x at a trunk 3 m away; a wall in front hides
    the image below a row: hiding the 0.2 and 0.4 m samples leaves the trunk unseen, hiding only
    the 0.2 m one leaves it seen (samples at 0.2/0.4/0.6 m project to rows 76.7/70/63.3)."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]     # optical axis +x, image down = -z
    T_world_cam[:3, 3] = [0.0, 0.0, 1.0]
    foot = np.array([[3.0, 0.0, 0.0]])

    def seen_behind_a_wall_from_row(v0: int) -> bool:
        depth = np.full((100, 100), 10.0)
        depth[v0:] = 1.0
        return bool(seen_mask(foot, (0.2, 0.4, 0.6), [(K, 100, 100, T_world_cam, depth)] * 2)[0])

    assert not seen_behind_a_wall_from_row(68) and seen_behind_a_wall_from_row(73)
