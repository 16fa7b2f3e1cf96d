"""The multi-view ceilings: what a majority vote over the training keyframes' supervision labels
reaches at each training keyframe (issue 15, item 1) and at each held-out keyframe.

Each training keyframe's pixel (at the label resolution) is lifted with the ground-truth depth at
its centre into the world at the ground-truth camera pose and projected into every other
training keyframe within `MAX_BASELINE_M` of it; where it lands inside that image and that keyframe's ground-truth depth there
agrees with the point's depth (within max(`rel_tol` z, `abs_tol_m`): the surface is seen, not
occluded), that keyframe's supervision label there is one vote. Pixels without ground-truth depth
(sky) are directions: they vote where the direction lands on another keyframe's sky. The pixel's
own label is a vote too and wins ties; a pixel with no vote keeps its own label (ignore included,
which counts as wrong, as in every score here). The vote labels and the supervision itself are
scored against the ground-truth labels with the pooled confusion matrix of `evaluation.semantic`.

A held-out keyframe has no vote of its own: its pixels get the training keyframes' majority where
one sees them, and no label elsewhere, so the held-out vote also measures how much of the
held-out views the training traversal saw at all (`HeldOutVoteScore.coverage`).

This uses ground truth twice (depth and poses), so it is a ceiling for a map that learns from
these labels, not a method: it says how much of the supervision's per-frame error several views
of the same surface can correct.

Keyframes farther apart than `MAX_BASELINE_M` (the mapper's far plane) share at most surfaces
beyond the range anything is mapped from; leaving those pairs out keeps the vote linear in the
route's keyframes instead of quadratic (a 500 m route has ~500 keyframes: 250k pairs). Of the
rest, each keyframe's probe pixels (every `PROBE_STRIDE`th) are projected first, and only the
`MAX_VOTERS` keyframes that see most of them vote on the whole image: on a serpentine the
neighbouring alleys are within the baseline and see a little through the rows, and without the
cap each keyframe's cost grew with how many alleys lie within 20 m (a 500 m route: > 12 min).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..classes import IGNORE, NUM_CLASSES
from ..data.formats import read_labels, stamp_name
from ..imaging import resize_labels
from .semantic import ConfusionMatrix
from .trajectory import read_tum

MAX_BASELINE_M = 20.0
PROBE_STRIDE = 37      # every 37th pixel (~1000 at 240x150) first: they rank the candidate voters
MAX_VOTERS = 16        # keyframes voting on a keyframe besides itself: those that see most probes


@dataclass
class VoteView:
    """One training keyframe at the label resolution, with ground truth."""

    K: np.ndarray              # (3, 3) intrinsics at the label size
    T_world_cam: np.ndarray    # (4, 4) ground-truth camera pose
    depth_m: np.ndarray        # (h, w) float32 ground-truth depth along z [m], 0 = none (sky)
    labels: np.ndarray         # (h, w) uint8 supervision labels (255 = ignore)
    gt_labels: np.ndarray      # (h, w) uint8 ground-truth labels (255 = ignore)
    stamp_ns: int = 0


@dataclass
class VoteScore:
    supervision: ConfusionMatrix
    vote: ConfusionMatrix
    mean_views: float          # mean number of keyframes (itself included) voting on a pixel


def _rays(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """(h*w, 3) camera-frame rays through the pixel centres with z = 1."""
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([(u.ravel() + 0.5 - K[0, 2]) / K[0, 0], (v.ravel() + 0.5 - K[1, 2]) / K[1, 1],
                     np.ones(h * w)], axis=1)


def _votes_from(src: VoteView, dst: VoteView, rays: np.ndarray, depth: np.ndarray, rel_tol: float,
                abs_tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The labels `dst` gives to src's pixels with (n, 3) camera rays (z = 1) and (n,) ground-truth
    depths [m] (0: sky): (m,) indices into them that dst sees and their (m,) labels (ignore votes
    dropped)."""
    h, w = dst.labels.shape
    surface = depth > 0
    T = np.linalg.inv(dst.T_world_cam) @ src.T_world_cam            # src camera -> dst camera
    # surface pixels are points; sky pixels are directions (rotation only)
    pc = np.where(surface[:, None], rays * depth[:, None], rays) @ T[:3, :3].T
    pc[surface] += T[:3, 3]
    z = pc[:, 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    u = np.floor(pc[:, 0] / zs * dst.K[0, 0] + dst.K[0, 2])
    v = np.floor(pc[:, 1] / zs * dst.K[1, 1] + dst.K[1, 2])
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = np.nonzero(ok)[0]
    ui, vi = u[idx].astype(np.int64), v[idx].astype(np.int64)
    d_dst = dst.depth_m[vi, ui].astype(np.float64)
    seen = np.where(surface[idx], (d_dst > 0) & (np.abs(z[idx] - d_dst) <= np.maximum(rel_tol * z[idx], abs_tol_m)),
                    d_dst <= 0)
    idx, lab = idx[seen], dst.labels[vi[seen], ui[seen]]
    keep = lab != IGNORE
    return idx[keep], lab[keep]


def _vote(src: VoteView, voters: list[VoteView], own: np.ndarray | None, rel_tol: float, abs_tol_m: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Majority vote of `voters` on src's pixels: ((h, w) uint8 labels, (h, w) int voting views).

    own: (h, w) src's own labels, a vote that wins ties and stays where no voter sees the pixel;
    None (a held-out view): a pixel no voter sees gets IGNORE (wrong in every score)."""
    h, w = src.gt_labels.shape
    rays = _rays(src.K, h, w)
    counts = np.zeros((h * w, NUM_CLASSES), np.float64)
    n_views = np.zeros(h * w, np.int64)
    fallback = np.full(h * w, IGNORE, np.uint8)
    if own is not None:
        fallback = own.reshape(-1)
        has_own = fallback != IGNORE
        counts[np.nonzero(has_own)[0], fallback[has_own]] = 1.5    # itself: one vote, and it wins ties
        n_views += has_own
    depth = src.depth_m.reshape(-1).astype(np.float64)
    probe = slice(None, None, PROBE_STRIDE)
    shared = []                                     # (probe pixels seen, j) of the candidate voters
    for j, dst in enumerate(voters):
        if np.linalg.norm(dst.T_world_cam[:3, 3] - src.T_world_cam[:3, 3]) > MAX_BASELINE_M:
            continue
        n_seen = len(_votes_from(src, dst, rays[probe], depth[probe], rel_tol, abs_tol_m)[0])
        if n_seen:                     # none: another stretch of the route, or facing away
            shared.append((n_seen, j))
    for _, j in sorted(shared, key=lambda s: (-s[0], s[1]))[:MAX_VOTERS]:
        idx, lab = _votes_from(src, voters[j], rays, depth, rel_tol, abs_tol_m)
        counts += np.bincount(idx * NUM_CLASSES + lab, minlength=counts.size).reshape(counts.shape)
        n_views[idx] += 1
    voted = np.where(counts.max(axis=1) > 0, counts.argmax(axis=1), fallback).astype(np.uint8)
    return voted.reshape(h, w), n_views.reshape(h, w)


def vote_labels(views: list[VoteView], i: int, rel_tol: float = 0.05, abs_tol_m: float = 0.1
                ) -> tuple[np.ndarray, np.ndarray]:
    """Majority-vote labels of training view i by the others and itself: ((h, w) uint8 labels,
    (h, w) int number of voting views)."""
    return _vote(views[i], views[:i] + views[i + 1:], views[i].labels, rel_tol, abs_tol_m)


def score_vote(views: list[VoteView], rel_tol: float = 0.05, abs_tol_m: float = 0.1) -> VoteScore:
    """The supervision and its multi-view vote against ground truth, pooled over the views."""
    sup, vote, n_total, px = ConfusionMatrix(), ConfusionMatrix(), 0, 0
    for i, view in enumerate(views):
        voted, n = vote_labels(views, i, rel_tol, abs_tol_m)
        sup.update(view.gt_labels, view.labels)
        vote.update(view.gt_labels, voted)
        n_total, px = n_total + int(n.sum()), px + n.size
    return VoteScore(sup, vote, n_total / max(px, 1))


@dataclass
class HeldOutVoteScore:
    vote: ConfusionMatrix      # the training keyframes' vote on the held-out pixels (unseen: wrong)
    seen_vote: ConfusionMatrix # the vote on the pixels some training keyframe sees, alone
    coverage: float            # share of the held-out pixels some training keyframe sees
    seen_masks: dict[int, np.ndarray]   # by stamp: (h, w) bool pixels some training keyframe sees


def score_held_out_vote(train: list[VoteView], held_out: list[VoteView], rel_tol: float = 0.05,
                        abs_tol_m: float = 0.1) -> HeldOutVoteScore:
    """The ceiling of the held-out views: each held-out pixel gets the majority of the training
    keyframes' supervision labels where they see its surface (ground-truth depth and poses, as for
    the training views), and no label where none does; the pixels no training keyframe sees hold
    nothing a map learnt from these labels could know there (it can only extrapolate)."""
    vote, seen_vote, masks = ConfusionMatrix(), ConfusionMatrix(), {}
    for view in held_out:
        voted, n = _vote(view, train, None, rel_tol, abs_tol_m)
        vote.update(view.gt_labels, voted)
        seen_vote.update(view.gt_labels[n > 0], voted[n > 0])
        masks[view.stamp_ns] = n > 0
    px = sum(m.size for m in masks.values())
    return HeldOutVoteScore(vote, seen_vote, sum(int(m.sum()) for m in masks.values()) / max(px, 1), masks)


def training_vote_views(run: Path, trav, label_size: tuple[int, int]) -> list[VoteView]:
    """The run's training keyframes with what the vote needs: supervision labels (the run's
    labels/train/<stamp>.png), ground-truth pose (gt_train.tum), depth and labels; keyframes
    missing any of them are left out. label_size: (w, h)."""
    return _vote_views(run, trav, "train", label_size, supervised=True)


def held_out_vote_views(run: Path, trav, name: str, label_size: tuple[int, int]) -> list[VoteView]:
    """A held-out traversal's keyframes (gt_<name>.tum) with ground-truth pose, depth and labels
    (their supervision is not needed: `labels` holds IGNORE)."""
    return _vote_views(run, trav, name, label_size, supervised=False)


def _vote_views(run: Path, trav, name: str, label_size: tuple[int, int], supervised: bool) -> list[VoteView]:
    gt_path = run / f"gt_{name}.tum"
    if not gt_path.is_file():
        return []
    stamps, T_world_robot = read_tum(gt_path)
    by_stamp = {f.stamp_ns: f for f in trav.inline_frames}
    w, h = label_size
    views = []
    for stamp, T_wr in zip(stamps, T_world_robot):
        frame = by_stamp.get(int(stamp))
        path = run / "labels" / name / f"{stamp_name(int(stamp))}.png"
        if frame is None or (supervised and not path.is_file()):
            continue
        depth, gt = frame.depth_gt_m, frame.labels_gt
        if depth is not None and gt is not None:
            # nearest sampling at the label pixels' centres: depths are never blended across edges
            gt_small = resize_labels(gt, w, h)
            labels = read_labels(path) if supervised else np.full_like(gt_small, IGNORE)
            views.append(VoteView(frame.camera.scaled(w, h).K, T_wr @ frame.camera.T_robot_cam,
                                  resize_labels(depth, w, h), labels, gt_small, int(stamp)))
        frame.release()
    return views
