"""The per-tree inventory: built from a synthetic voxel cloud with known trees, posts and fruit,
the CSV tables, the scoring against ground truth, and bad input (one line naming the file)."""
from __future__ import annotations

import numpy as np
import pytest

from arborsplat_ti.classes import CANOPY, FRUIT, GROUND, TRELLIS, TRUNK
from arborsplat_ti.cli import main
from arborsplat_ti.data.formats import DatasetError
from arborsplat_ti.data.inventory_files import make_table, read_inventory, read_table, write_inventory
from arborsplat_ti.evaluation.inventory import match, score_inventory, visible_views
from arborsplat_ti.fusion.records import SemanticCloudPoints
from arborsplat_ti.inventory import LabelledPoints, build_inventory, run_inventory

VOXEL = 0.1
ROWS_Y = (0.0, 3.5)
TREES_X = (0.0, 1.5, 3.0)
POSTS_X = (-1.0, 4.0)
TRUNK_TOP, TREE_TOP = 0.8, 2.8   # first branch, crown top above the ground (z = 0)


def _centre(v: np.ndarray) -> np.ndarray:
    """Voxel centres of the 10 cm grid nearest to points (N, 3)."""
    return (np.floor(v / VOXEL) + 0.5) * VOXEL


def _orchard() -> tuple[SemanticCloudPoints, dict]:
    """Two rows of three trees (trunk columns, a leader and a canopy shell up to TREE_TOP, two fruit each),
    posts at both row ends with three wires along the row, and a ground plane at z = 0."""
    parts, truth = [], {"trees": [], "posts": [], "fruit": []}
    gx, gy = np.meshgrid(np.arange(-3, 6, VOXEL), np.arange(-2, 6, VOXEL))
    parts.append((np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -0.05)]), GROUND))
    for y in ROWS_Y:
        for x in TREES_X:
            truth["trees"].append((x + 0.1, y + 0.1))   # the axis of the 2x2 trunk voxel column
            z = np.arange(0.0, TRUNK_TOP, VOXEL)
            column = np.array([[x + dx, y + dy, zz] for dx in (0.0, 0.1) for dy in (0.0, 0.1) for zz in z])
            parts.append((column + 0.05, TRUNK))
            a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
            for zz in np.arange(TRUNK_TOP + 0.1, TREE_TOP, 0.2):
                r = 0.5 * np.sin(np.pi * (zz - TRUNK_TOP) / (TREE_TOP - TRUNK_TOP)) + 0.1
                parts.append((np.column_stack([x + r * np.cos(a), y + r * np.sin(a), np.full(40, zz)]), CANOPY))
            leader = np.arange(TRUNK_TOP, TREE_TOP, VOXEL) + 0.05     # the central leader, on the axis
            parts.append((np.column_stack([np.full(len(leader), x + 0.05), np.full(len(leader), y + 0.05), leader]),
                          CANOPY))
            fruit = np.array([[x + 0.45, y + 0.05, 1.55], [x - 0.35, y + 0.05, 1.95]])
            parts.append((fruit, FRUIT))
            truth["fruit"] += fruit.tolist()
        for x in POSTS_X:
            truth["posts"].append((x + 0.05, y + 0.05))
            parts.append((np.column_stack([np.full(30, x + 0.05), np.full(30, y + 0.05), np.arange(30) * VOXEL + 0.05]),
                          TRELLIS))
        for h in (1.0, 1.8, 2.6):   # wires from post to post, past the trunks and through the crowns
            wx = np.arange(POSTS_X[0], POSTS_X[1], VOXEL) + 0.05
            parts.append((np.column_stack([wx, np.full(len(wx), y + 0.05), np.full(len(wx), h + 0.05)]), TRELLIS))
    xyz = np.concatenate([_centre(p) for p, _ in parts])
    labels = np.concatenate([np.full(len(p), c, np.uint8) for p, c in parts])
    xyz, first = np.unique(xyz.round(4), axis=0, return_index=True)
    labels = labels[first]
    cloud = SemanticCloudPoints(xyz, labels, np.ones(len(xyz), np.float32), np.full(len(xyz), 3, np.int32))
    return cloud, {k: np.array(v) for k, v in truth.items()}


def _nearest(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred[:, None] - true[None], axis=2).min(axis=1)


def test_inventory_of_a_synthetic_orchard():
    cloud, truth = _orchard()
    inv = build_inventory(LabelledPoints(cloud.xyz, cloud.labels, VOXEL, cloud.observations))
    trees, posts, fruit = inv["trees"], inv["posts"], inv["fruit"]
    feet = np.column_stack([trees["trunk_x"], trees["trunk_y"]])
    assert len(feet) == 6 and _nearest(feet, truth["trees"]).max() < 0.05
    assert _nearest(truth["trees"], feet).max() < 0.05          # each true tree found once
    assert sorted(np.bincount(trees["row"]).tolist()) == [3, 3]
    assert np.all(trees["row"][np.isclose(trees["trunk_y"], ROWS_Y[0] + 0.05, atol=0.1)] ==
                  trees["row"][np.argmin(trees["trunk_y"])])
    np.testing.assert_allclose(trees["trunk_z"], 0.0, atol=0.06)
    np.testing.assert_allclose(trees["tree_height_m"], TREE_TOP, atol=0.1)
    np.testing.assert_allclose(trees["trunk_height_m"], TRUNK_TOP, atol=0.15)
    assert (trees["canopy_volume_m3"] > 0.3).all() and (trees["canopy_volume_m3"] < 2.0).all()
    assert trees["fruit_count"].tolist() == [2] * 6
    post_xy = np.column_stack([posts["x"], posts["y"]])
    assert len(post_xy) == 4 and _nearest(post_xy, truth["posts"]).max() < 0.05   # wires are not posts
    np.testing.assert_allclose(posts["height_m"], 3.0, atol=0.11)
    assert len(fruit["x"]) == 12 and (fruit["fallen"] == 0).all()
    assert _nearest(np.column_stack([fruit["x"], fruit["y"], fruit["z"]]), truth["fruit"]).max() < 0.06
    assert (fruit["tree_id"] >= 0).all()


def test_trunk_foot_lies_behind_the_surface_seen(tmp_path):
    """Surface points on the side facing the cameras: the foot moves from their median (5 cm in front
    of the axis of a 7 cm radius trunk) most of the way towards the silhouette's depth."""
    cloud, truth = _orchard()
    a = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 25)          # the half of a 7 cm trunk facing -y
    arc = [np.column_stack([2.0 + 0.07 * np.sin(a), 8.0 - 0.07 * np.cos(a), np.full(25, z)])
           for z in np.arange(0.05, 0.8, 0.05)]
    fine = LabelledPoints(np.concatenate(arc), np.full(25 * len(arc), TRUNK, np.uint8), 0.02)
    seen_from = np.array([[2.0 + dx, 6.0] for dx in np.linspace(-3, 3, 7)])
    trees = build_inventory(LabelledPoints(cloud.xyz, cloud.labels, VOXEL, cloud.observations),
                            fine=fine, viewpoints=seen_from)["trees"]
    k = np.argmin(np.hypot(trees["trunk_x"] - 2.0, trees["trunk_y"] - 8.0))
    median_error = abs(np.median(np.concatenate(arc)[:, 1]) - 8.0)
    assert median_error > 0.04 and abs(trees["trunk_y"][k] - 8.0) < 0.6 * median_error
    assert abs(trees["trunk_x"][k] - 2.0) < 0.01


def test_tables_round_trip_and_reject_bad_files(tmp_path):
    posts = make_table("posts", post_id=[0, 1], row=[0, 0], x=[1.0, 2.0], y=[0.5, 0.5], z=[0.0, 0.1],
                       height_m=[3.0, 3.1])
    trees = make_table("trees", tree_id=[0], row=[1], trunk_x=[1.5], trunk_y=[0.5], trunk_z=[0.02],
                       trunk_diameter_m=[np.nan], trunk_height_m=[0.8], tree_height_m=[3.1], canopy_volume_m3=[1.2],
                       fruit_count=[4])
    fruit = make_table("fruit", x=[1.6], y=[0.4], z=[1.5], diameter_m=[0.07], tree_id=[0], fallen=[0])
    write_inventory(tmp_path, {"trees": trees, "posts": posts, "fruit": fruit})
    back = read_inventory(tmp_path)
    assert back["trees"]["fruit_count"].dtype == np.int64 and np.isnan(back["trees"]["trunk_diameter_m"][0])
    np.testing.assert_allclose(back["posts"]["height_m"], [3.0, 3.1])
    assert (tmp_path / "trees.csv").read_text().splitlines()[0].startswith("tree_id,row,trunk_x")
    (tmp_path / "posts.csv").write_text("x,y\n1,2\n")
    with pytest.raises(DatasetError, match="posts.csv: expected the header"):
        read_table(tmp_path / "posts.csv", "posts")
    (tmp_path / "fruit.csv").write_text("x,y,z,diameter_m,tree_id,fallen\n1,2,3,oops,0,0\n")
    with pytest.raises(DatasetError, match="fruit.csv: malformed row"):
        read_table(tmp_path / "fruit.csv", "fruit")


def _trees(xy, heights, counts):
    xy = np.asarray(xy, float)
    n = len(xy)
    return make_table("trees", tree_id=np.arange(n), row=np.zeros(n), trunk_x=xy[:, 0], trunk_y=xy[:, 1],
                      trunk_z=np.zeros(n), trunk_diameter_m=np.full(n, 0.1), trunk_height_m=np.full(n, 0.8),
                      tree_height_m=heights, canopy_volume_m3=np.ones(n), fruit_count=counts)


def _fruit(xyz, tree_id):
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    return make_table("fruit", x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], diameter_m=np.full(len(xyz), 0.07),
                      tree_id=tree_id, fallen=np.zeros(len(xyz)))


def _posts(xy):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return make_table("posts", post_id=np.arange(n), row=np.zeros(n), x=xy[:, 0], y=xy[:, 1], z=np.zeros(n),
                      height_m=np.full(n, 3.0))


def test_scores_of_a_predictable_case():
    true_xy = [[0, 0], [1.5, 0], [3.0, 0], [4.5, 0]]
    truth = {"trees": _trees(true_xy, [3.0] * 4, [2, 1, 0, 0]), "posts": _posts([[-1, 0], [6, 0]]),
             "fruit": _fruit([[0.3, 0, 1.5], [0, 0.3, 2.0], [1.8, 0, 1.4]], [0, 0, 1])}
    # three trees found 0.06 / 0.08 m off (3-4-5: RMSE sqrt((0.06^2 + 0.08^2 + 0^2) / 3)), one false one, the
    # fourth tree unseen and not found; one post of two; two fruit right, one 0.2 m off
    pred = {"trees": _trees([[0.06, 0], [1.5, 0.08], [3.0, 0], [10, 10]], [2.8, 3.2, 3.0, 2.0], [2, 0, 0, 0]),
            "posts": _posts([[-1.1, 0]]),
            "fruit": _fruit([[0.31, 0, 1.5], [0, 0.32, 2.0], [2.0, 0, 1.4]], [0, 0, 1])}
    seen = {"trees": np.array([True, True, True, False]), "posts": np.array([True, True]),
            "fruit": np.array([True, True, True])}
    m = score_inventory(pred, truth, seen)
    assert m["tree_precision"] == 0.75 and m["tree_recall"] == 1.0
    assert m["trunk_rmse_m"] == pytest.approx(np.sqrt((0.06 ** 2 + 0.08 ** 2) / 3), abs=1e-5)
    assert m["tree_height_mae_m"] == pytest.approx(0.4 / 3, abs=1e-5)
    assert (m["post_precision"], m["post_recall"]) == (1.0, 0.5)
    assert m["fruit_count_mae"] == pytest.approx(1 / 3, abs=1e-5)       # |2-2|, |0-1|, |0-0|
    assert m["fruit_f1"] == pytest.approx(2 / 3, abs=1e-5)              # P = R = 2/3
    nothing = {k: np.zeros(len(v["x" if k != "trees" else "trunk_x"]), bool) for k, v in truth.items()}
    assert score_inventory(pred, truth, nothing)["tree_recall"] is None


def test_matching_is_one_to_one():
    i, j = match(np.array([[0.0, 0.0], [0.1, 0.0]]), np.array([[0.05, 0.0]]), 0.3)
    assert len(i) == 1 and j.tolist() == [0]


def test_matching_in_groups_is_the_whole_assignment():
    """Solved per connected group of near pairs, the matching has the one P x T problem's number of
    pairs and summed distance (the dense assignment as reference), on clustered fruit-like points."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(4)
    centres = rng.uniform(0, 20, (40, 3))
    pred = (centres[rng.integers(0, 40, 300)] + rng.normal(0, 0.06, (300, 3)))
    true = (centres[rng.integers(0, 40, 250)] + rng.normal(0, 0.06, (250, 3)))
    i, j = match(pred, true, 0.1)
    d = np.linalg.norm(pred[:, None] - true[None], axis=2)
    a, b = linear_sum_assignment(np.where(d > 0.1, 1e6, d))
    near = d[a, b] <= 0.1
    assert len(np.unique(i)) == len(i) and len(np.unique(j)) == len(j)
    assert len(i) == near.sum() and (d[i, j] <= 0.1).all()
    assert d[i, j].sum() == pytest.approx(d[a, b][near].sum(), rel=1e-9)


def test_visibility_needs_the_view_and_no_occluder():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    T_world_cam = np.eye(4)                      # camera at the origin looking along +z
    depth = np.full((100, 100), 4.0)
    depth[:, :50] = 1.0                          # a wall 1 m away on the left half
    points = np.array([[0.5, 0.0, 3.0], [-0.5, 0.0, 3.0], [0.0, 0.0, -1.0], [0.5, 0.0, 9.0]])
    counts = visible_views(points, np.zeros(4), [(K, 100, 100, T_world_cam, depth)] * 2)
    assert counts.tolist() == [2, 0, 0, 0]       # seen / behind the wall / behind the camera / too far


def test_inventory_command_names_a_missing_or_corrupt_cloud(tmp_path, capsys):
    assert main(["inventory", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'semantic_cloud.ply'}: file is missing"]
    (tmp_path / "semantic_cloud.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\ngarbage")
    assert main(["inventory", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {tmp_path / 'semantic_cloud.ply'}: unreadable")


def test_run_inventory_writes_the_tables(tmp_path):
    cloud, _ = _orchard()
    cloud.to_ply(tmp_path / "semantic_cloud.ply")
    tables = run_inventory(tmp_path)
    back = read_inventory(tmp_path / "inventory")
    assert len(back["trees"]["tree_id"]) == len(tables["trees"]["tree_id"]) == 6


def test_a_post_whose_foot_reads_trunk_stays_a_post():
    cloud, truth = _orchard()
    x, y = truth["posts"][0]
    foot = (np.hypot(cloud.xyz[:, 0] - x, cloud.xyz[:, 1] - y) < 0.01) & (cloud.xyz[:, 2] < 0.8)
    cloud.labels[foot] = TRUNK
    inv = build_inventory(LabelledPoints(cloud.xyz, cloud.labels, VOXEL, cloud.observations))
    assert len(inv["trees"]["tree_id"]) == 6 and len(inv["posts"]["post_id"]) == 4
    assert _nearest(np.column_stack([inv["posts"]["x"], inv["posts"]["y"]]), truth["posts"]).max() < 0.05


def test_inventory_in_the_rerun_recording(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from arborsplat_ti.io.recording import RerunRecorder

    cloud, _ = _orchard()
    rec = RerunRecorder(tmp_path / "run.rrd")
    rec.log_inventory(1_700_000_000_000_000_000, build_inventory(LabelledPoints(cloud.xyz, cloud.labels, VOXEL)))
    rec.close()
    res = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(tmp_path / "run.rrd")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_trunk_diameter_from_a_ring_and_none_from_a_flat_arc():
    from arborsplat_ti.inventory.build import TRUNK_DIAMETER_HEIGHT_M, _trunk_diameter

    foot = np.array([1.0, 2.0, 0.0])
    z = np.full(40, TRUNK_DIAMETER_HEIGHT_M)
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    ring = np.column_stack([foot[0] + 0.06 * np.cos(a), foot[1] + 0.06 * np.sin(a), z])
    trunk = lambda pts: LabelledPoints(pts, np.full(len(pts), TRUNK, np.uint8), 0.02)  # noqa: E731
    assert _trunk_diameter(trunk(ring), foot) == pytest.approx(0.12, abs=1e-6)
    # one side of a trunk seen through noise: points within 0.2 m of a nearly straight line fit a
    # circle metres wide, which no window of 0.25 m around the axis can support
    x = np.linspace(-0.2, 0.2, 40)
    flat = np.column_stack([foot[0] + x, foot[1] + 0.05 + 0.002 * np.cos(x * 40), z])
    assert np.isnan(_trunk_diameter(trunk(flat), foot))


def test_inventory_command_redoes_an_older_run(tmp_path, capsys):
    """A run folder of an older detector: its obsolete inventory keys are dropped, the rest kept."""
    import json

    cloud, _ = _orchard()
    cloud.to_ply(tmp_path / "semantic_cloud.ply")
    (tmp_path / "run.json").write_text(json.dumps({"config": {"inventory": {"trunk_cluster_eps_m": 0.15,
                                                                             "crown_reach_m": 0.2}}}))
    assert main(["inventory", str(tmp_path)]) == 0
    assert "6 trees" in capsys.readouterr().out
    trees = read_inventory(tmp_path / "inventory")["trees"]
    assert trees["fruit_count"].sum() == 0      # the run's own crown reach (0.2 m) holds: no fruit reaches a tree
