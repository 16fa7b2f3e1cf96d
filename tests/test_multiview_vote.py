"""The multi-view vote ceiling (evaluation.multiview) on a scene small enough to predict by hand:
three cameras 0.2 m apart looking at a wall 5 m ahead, sky above it."""
import numpy as np

from arborsplat_ti.classes import GROUND, SKY, TRUNK, CANOPY
from arborsplat_ti.classes import IGNORE
from arborsplat_ti.evaluation.multiview import VoteView, score_held_out_vote, score_vote, vote_labels

W, H, F = 20, 12, 20.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def _view(x_m: float, labels: np.ndarray, depth: np.ndarray) -> VoteView:
    T = np.eye(4)
    T[0, 3] = x_m
    gt = np.full((H, W), GROUND, np.uint8)
    gt[:3] = SKY
    return VoteView(K, T, depth, labels, gt)


def _wall() -> tuple[np.ndarray, np.ndarray]:
    depth = np.full((H, W), 5.0, np.float32)
    depth[:3] = 0.0                                     # sky: no depth
    labels = np.full((H, W), GROUND, np.uint8)
    labels[:3] = SKY
    return depth, labels


def test_two_views_correct_a_third_and_sky_votes_by_direction():
    depth, right = _wall()
    wrong = right.copy()
    wrong[5:8, 8:12] = TRUNK                            # one frame's segmentation error on the wall
    wrong[0, 8:12] = CANOPY                             # and one in its sky
    views = [_view(0.0, wrong, depth), _view(0.2, right, depth), _view(0.4, right, depth)]
    voted, n = vote_labels(views, 0)
    assert (voted == right).all()                       # 2 votes against its own 1 (+ tie-break)
    assert n[6, 10] == 3 and n[0, 10] == 3
    score = score_vote(views)
    assert score.vote.miou() == 1.0
    assert score.supervision.miou() < 0.9


def test_occluded_views_do_not_vote_and_ties_keep_the_own_label():
    depth, right = _wall()
    wrong = right.copy()
    wrong[5:8, 8:12] = TRUNK
    occluded = depth.copy()
    occluded[4:9, 6:14] = 2.0                           # something at 2 m hides the patch from view 2
    views = [_view(0.0, wrong, depth), _view(0.2, right, depth), _view(0.4, right, occluded)]
    voted, n = vote_labels(views, 0)
    assert n[6, 10] == 2                                # itself and view 1 only
    assert (voted[5:8, 8:12] == TRUNK).all()            # one vote each way: its own label stays
    assert (voted[9:] == GROUND).all()


def test_keyframes_far_apart_or_sharing_nothing_do_not_vote():
    from arborsplat_ti.evaluation.multiview import MAX_BASELINE_M

    depth, right = _wall()
    wrong = right.copy()
    wrong[5:8, 8:12] = TRUNK
    # the sky is seen from anywhere: a view past the baseline limit would vote on it, it is not asked
    far = [_view(0.0, wrong, depth), _view(MAX_BASELINE_M + 1.0, right, depth), _view(MAX_BASELINE_M + 1.2, right, depth)]
    voted, n = vote_labels(far, 0)
    assert (n[right != 255] == 1).all() and (voted[5:8, 8:12] == TRUNK).all()
    # a view turned away (facing -z) sees none of the probed pixels: no votes either
    away = _view(0.2, right, depth)
    away.T_world_cam[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    voted, n = vote_labels([_view(0.0, wrong, depth), away], 0)
    assert (n == 1).all() and (voted[5:8, 8:12] == TRUNK).all()


def test_only_the_keyframes_sharing_most_of_the_view_vote():
    from arborsplat_ti.evaluation.multiview import MAX_VOTERS

    depth, right = _wall()
    wrong = right.copy()
    wrong[5:8, 8:12] = TRUNK
    all_trunk = right.copy()
    all_trunk[3:] = TRUNK
    # MAX_VOTERS views close by that see the wall right, and as many farther along it that read all
    # of it as trunk: the far ones share less of view 0 (it slides out of their image), are left out
    near = [_view(0.05 * (k + 1), right, depth) for k in range(MAX_VOTERS)]
    farther = [_view(1.0 + 0.02 * k, all_trunk, depth) for k in range(MAX_VOTERS)]
    voted, n = vote_labels([_view(0.0, wrong, depth), *farther, *near], 0)
    assert n.max() == MAX_VOTERS + 1
    assert (voted[5:8, 8:12] == GROUND).all()


def test_held_out_pixels_get_the_training_vote_and_unseen_ones_no_label():
    depth, right = _wall()
    wrong = right.copy()
    wrong[5:8, 8:12] = TRUNK
    train = [_view(0.0, wrong, depth), _view(0.2, right, depth), _view(0.4, right, depth)]
    # a held-out camera 2 m to the right: its right-hand columns look past every training image's
    # edge (the wall there is unseen); its own labels are not used
    held_out = _view(2.0, np.full((H, W), IGNORE, np.uint8), depth)
    held_out.stamp_ns = 7
    score = score_held_out_vote(train, [held_out])
    seen = score.seen_masks[7]
    # the wall point of the held-out column u is at x = 2 + (u + 0.5 - 10) / 4 m; the rightmost
    # training camera (x = 0.4) images it at column 10 + 4 (x - 0.4), inside the image for u <= 13
    assert seen[3:, :14].all() and not seen[3:, 14:].any()
    assert seen[:3].all()                               # sky: a direction every training camera sees
    assert score.coverage == seen.mean()
    # where seen, the two right views outvote the wrong one: the vote is perfect there ...
    assert score.seen_vote.miou() == 1.0
    # ... and the unseen wall is counted wrong: ground IoU = seen ground / all ground
    assert abs(score.vote.iou()[GROUND] - 14 / 20) < 1e-12 and score.vote.iou()[SKY] == 1.0
