"""Scoring the run's inventory against the generator's ground truth (<sequence>/ground_truth/).

What counts: the objects the cameras saw. A true tree (post) is seen when `SEEN_MIN_SAMPLES` of
its axis samples (`TREE_SAMPLES_M`, `POST_SAMPLES_M` above the foot: a stretch of the trunk, not
one pixel of it glimpsed through the foliage) each project into at least `SEEN_MIN_VIEWS` keyframes (both traversals, ground-truth camera poses) within `SEEN_RANGE_M`
and is not hidden there: the ground-truth depth at its pixel is no nearer than the sample minus
`OCCLUSION_TOLERANCE_M` (the trunk's own front surface is nearer than its axis). A true fruit is
seen likewise at its centre, its front surface at the fruit's radius.

Matching is one-to-one (scipy's linear_sum_assignment on the horizontal distances, 3-D for
fruit), pairs farther apart than `TREE_MATCH_M` (0.3 m; fruit `FRUIT_MATCH_M`, 0.1 m) unmatched:
- precision: detections matched to any true object / detections (a real tree the
  cameras barely saw is not a false detection); recall: seen true objects matched / seen;
- trunk RMSE: horizontal distance of matched seen trees' feet; tree height MAE over them;
- fruit count MAE: |detected hanging fruit - seen hanging fruit| per matched seen tree;
- fruit F1 from fruit precision and recall as above.
Every figure is None when there is nothing to compute it over.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..data.inventory_files import Table, table_length

TREE_MATCH_M = 0.3
FRUIT_MATCH_M = 0.1
SEEN_RANGE_M = 6.0           # beyond, a camera's labels of a trunk are a few pixels wide
SEEN_MIN_VIEWS = 2           # the fusion's voting wants more than one view
SEEN_MIN_SAMPLES = 2         # of the three axis samples: most of the trunk's (post's) lower part
OCCLUSION_TOLERANCE_M = 0.15
TREE_SAMPLES_M = (0.2, 0.4, 0.6)
POST_SAMPLES_M = (0.5, 1.0, 1.5)

METRIC_KEYS = ("tree_precision", "tree_recall", "trunk_rmse_m", "tree_height_mae_m", "post_precision",
               "post_recall", "fruit_count_mae", "fruit_f1")


def match(pred: np.ndarray, true: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (indices into pred, into true) of (P, d) and (T, d) positions, minimising
    the summed distance over pairs no farther apart than `radius_m`.

    Only pairs within the radius can match, so the assignment splits into the connected groups
    of such pairs, each solved on its own (the same optimum as one P x T problem, whose matrix a
    long route's fruit, tens of thousands each way, would not fit in memory)."""
    if len(pred) == 0 or len(true) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    near = cKDTree(pred).sparse_distance_matrix(cKDTree(true), radius_m, output_type="ndarray")
    if len(near) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n = len(pred) + len(true)
    links = coo_matrix((np.ones(len(near)), (near["i"], len(pred) + near["j"])), shape=(n, n))
    group = connected_components(links, directed=False)[1][near["i"]]
    order = np.argsort(group, kind="stable")
    out_i, out_j = [], []
    for pairs in np.split(near[order], np.flatnonzero(np.diff(group[order])) + 1):
        rows, r = np.unique(pairs["i"], return_inverse=True)
        cols, c = np.unique(pairs["j"], return_inverse=True)
        cost = np.full((len(rows), len(cols)), np.inf)
        cost[r, c] = pairs["v"]
        a, b = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e6))
        keep = np.isfinite(cost[a, b])
        out_i.append(rows[a[keep]])
        out_j.append(cols[b[keep]])
    return np.concatenate(out_i).astype(np.int64), np.concatenate(out_j).astype(np.int64)


def visible_views(points: np.ndarray, front_m: np.ndarray, views: Iterable) -> np.ndarray:
    """(N,) number of views in which each (N, 3) world point is in the image, within SEEN_RANGE_M
    and not hidden: ground-truth depth at its pixel >= its depth - front_m (N,) - tolerance.
    `views`: (K (3, 3), width, height, T_world_cam (4, 4), depth_gt (H, W) metres, 0 = nothing)."""
    count = np.zeros(len(points), np.int64)
    for K, width, height, T_world_cam, depth in views:
        T_cw = np.linalg.inv(T_world_cam)
        pc = points @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        front = (z > 0.1) & (np.linalg.norm(pc, axis=1) <= SEEN_RANGE_M)
        uv = (pc[:, :2] / np.where(front, z, 1.0)[:, None]) * K[[0, 1], [0, 1]] + K[:2, 2]
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        d = np.zeros(len(points))
        d[inside] = depth[v[inside], u[inside]]
        count += inside & ((d == 0) | (d >= z - front_m - OCCLUSION_TOLERANCE_M))
    return count


def _axis_samples(feet: np.ndarray, sample_heights: tuple[float, ...]) -> np.ndarray:
    """(S * N, 3) the samples above each (N, 3) foot, sample-major."""
    return np.concatenate([feet + np.array([0.0, 0.0, h]) for h in sample_heights]) if len(feet) else np.zeros((0, 3))


def _seen_from_counts(counts: np.ndarray, n_samples: int) -> np.ndarray:
    """(N,) from the (S * N,) view counts of S axis samples per object: SEEN_MIN_SAMPLES of them
    each visible in SEEN_MIN_VIEWS views."""
    per_sample = counts.reshape(n_samples, -1) >= SEEN_MIN_VIEWS
    return per_sample.sum(axis=0) >= min(SEEN_MIN_SAMPLES, n_samples)


def seen_mask(feet: np.ndarray, sample_heights: tuple[float, ...], views: Iterable) -> np.ndarray:
    """(N,) whether SEEN_MIN_SAMPLES of the samples above each (N, 3) foot are each visible in
    SEEN_MIN_VIEWS views."""
    samples = _axis_samples(feet, sample_heights)
    return _seen_from_counts(visible_views(samples, np.zeros(len(samples)), views), len(sample_heights))


def seen_objects(truth: dict[str, Table], views: Iterable) -> dict[str, np.ndarray]:
    """Seen masks of the true trees, posts and fruit (see the module docstring), in one pass over
    `views` (a generator is fine: a long route's depth maps need not be held at once)."""
    t, p, f = truth["trees"], truth["posts"], truth["fruit"]
    trees = _axis_samples(np.column_stack([t["trunk_x"], t["trunk_y"], t["trunk_z"]]), TREE_SAMPLES_M)
    posts = _axis_samples(np.column_stack([p["x"], p["y"], p["z"]]), POST_SAMPLES_M)
    fruit = np.column_stack([f["x"], f["y"], f["z"]])
    points = np.concatenate([trees, posts, fruit])
    front = np.concatenate([np.zeros(len(trees) + len(posts)), 0.5 * f["diameter_m"]])
    counts = visible_views(points, front, views)
    n_trees, n_posts = len(trees), len(posts)
    return {"trees": _seen_from_counts(counts[:n_trees], len(TREE_SAMPLES_M)),
            "posts": _seen_from_counts(counts[n_trees:n_trees + n_posts], len(POST_SAMPLES_M)),
            "fruit": counts[n_trees + n_posts:] >= SEEN_MIN_VIEWS}


def _ratio(num: int, den: int) -> float | None:
    return round(num / den, 5) if den else None


def _detection(pred_xy: np.ndarray, true_xy: np.ndarray, seen: np.ndarray, radius_m: float):
    """precision, recall, and the pairs (pred, true) whose true object was seen."""
    i, j = match(pred_xy, true_xy, radius_m)
    on_seen = seen[j]
    return _ratio(len(i), len(pred_xy)), _ratio(int(on_seen.sum()), int(seen.sum())), i[on_seen], j[on_seen]


def score_inventory(pred: dict[str, Table], truth: dict[str, Table], seen: dict[str, np.ndarray]) -> dict:
    """The metrics of METRIC_KEYS (and counts) for predicted and true tables and seen masks."""
    pt, tt = pred["trees"], truth["trees"]
    xy = lambda t, a, b: np.column_stack([t[a], t[b]]).reshape(-1, 2)  # noqa: E731
    tree_p, tree_r, i, j = _detection(xy(pt, "trunk_x", "trunk_y"), xy(tt, "trunk_x", "trunk_y"), seen["trees"],
                                      TREE_MATCH_M)
    err = np.hypot(pt["trunk_x"][i] - tt["trunk_x"][j], pt["trunk_y"][i] - tt["trunk_y"][j])
    dh = np.abs(pt["tree_height_m"][i] - tt["tree_height_m"][j])
    dh = dh[np.isfinite(dh)]
    post_p, post_r, _, _ = _detection(xy(pred["posts"], "x", "y"), xy(truth["posts"], "x", "y"), seen["posts"],
                                      TREE_MATCH_M)
    pf, tf = pred["fruit"], truth["fruit"]
    seen_hanging = seen["fruit"] & (tf["fallen"] == 0)
    true_counts = np.bincount(tf["tree_id"][seen_hanging & (tf["tree_id"] >= 0)], minlength=table_length(tt))
    fruit_p, fruit_r, _, _ = _detection(np.column_stack([pf["x"], pf["y"], pf["z"]]),
                                        np.column_stack([tf["x"], tf["y"], tf["z"]]), seen["fruit"], FRUIT_MATCH_M)
    f1 = (round(2 * fruit_p * fruit_r / (fruit_p + fruit_r), 5) if fruit_p is not None and fruit_r is not None
          and fruit_p + fruit_r > 0 else (0.0 if fruit_p is not None and fruit_r is not None else None))
    has_fruit = bool(seen["fruit"].any())
    return {
        "tree_precision": tree_p, "tree_recall": tree_r,
        "trunk_rmse_m": round(float(np.sqrt(np.mean(err ** 2))), 5) if len(err) else None,
        "tree_height_mae_m": round(float(dh.mean()), 5) if len(dh) else None,
        "post_precision": post_p, "post_recall": post_r,
        "fruit_count_mae": (round(float(np.mean(np.abs(pt["fruit_count"][i] - true_counts[j]))), 5)
                            if len(i) and has_fruit else None),
        "fruit_f1": f1 if has_fruit else None,
        "inventory_counts": {
            "trees": table_length(pt), "trees_true": table_length(tt), "trees_seen": int(seen["trees"].sum()),
            "posts": table_length(pred["posts"]), "posts_true": table_length(truth["posts"]),
            "posts_seen": int(seen["posts"].sum()), "fruit": table_length(pf), "fruit_true": table_length(tf),
            "fruit_seen": int(seen["fruit"].sum()), "fruit_precision": fruit_p, "fruit_recall": fruit_r},
    }
