"""Class-budgeted allocation (paper eq. 3) against hand-computed cases."""
import numpy as np
import pytest

from arborsplat_ti.classes import CANOPY, FRUIT, GROUND, IGNORE, SKY, TRELLIS, TRUNK
from arborsplat_ti.mapping.refinement import allocate_budget

# Six candidates, best score first: three class 1, two class 2, one class 3.
CLASSES = np.array([1, 1, 1, 2, 2, 3])
SCORES = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])


def alloc(*args, **kw):
    return allocate_budget(*args, **kw).tolist()


def test_unconstrained_is_top_b_by_score():
    assert alloc(CLASSES, SCORES, 3) == [0, 1, 2]
    # order of the input does not matter: results are returned best first
    perm = np.array([5, 3, 0, 4, 2, 1])
    assert alloc(CLASSES[perm], SCORES[perm], 4) == [2, 5, 4, 1]  # = original 0, 1, 2, 3
    assert alloc(CLASSES, SCORES, 100) == [0, 1, 2, 3, 4, 5]        # demand below budget
    assert alloc(CLASSES, SCORES, 0) == []
    assert alloc([], [], 10) == []


def test_cap_bounds_a_class_and_keeps_its_best():
    # a_1 = min(3, floor(0.34 * 3)) = 1: only candidate 0 of class 1 stays eligible;
    # the other slots go by global rank to 3 and 4.
    assert alloc(CLASSES, SCORES, 3, caps={1: 0.34}) == [0, 3, 4]
    # floor(0.5 * 4) = 2 of class 1 (0, 1), then 3, 4
    assert alloc(CLASSES, SCORES, 4, caps={1: 0.5}) == [0, 1, 3, 4]


def test_cap_may_leave_the_refinement_below_budget():
    # class 1 capped at 0: only the two class-2 and one class-3 candidates exist -> 3 < B = 5
    assert alloc(CLASSES, SCORES, 5, caps={1: 0.0}) == [3, 4, 5]


def test_floors_reserve_and_unused_reservations_return_to_the_pool():
    # phi_bar = 1/2 for classes 2 and 3; B = 4: q_2 = min(2, 2) = 2, q_3 = min(2, 1) = 1
    # reserved 3, 4, 5; B - 3 = 1 slot left (class 3's unused reservation) -> best other: 0
    assert alloc(CLASSES, SCORES, 4, floors={2: 1.0, 3: 1.0}) == [0, 3, 4, 5]
    # without floors the same budget takes the four best
    assert alloc(CLASSES, SCORES, 4) == [0, 1, 2, 3]


def test_rounding_remainder_goes_to_the_global_pool():
    classes = np.array([1] * 5 + [2] * 5 + [3] * 5)
    scores = np.linspace(1.0, 0.0, 15)          # class 1 best, class 3 worst
    # B = 10, three equal floors: floor(10/3) = 3 each (9 reserved), 1 slot by global rank -> idx 3
    got = alloc(classes, scores, 10, floors={1: 1, 2: 1, 3: 1})
    assert got == [0, 1, 2, 3, 5, 6, 7, 10, 11, 12]


def test_cap_and_floor_on_the_same_class():
    classes = np.array([1, 1, 1, 1, 2, 2])
    scores = np.array([6, 5, 4, 3, 2, 1], dtype=float)
    # a_1 = min(4, floor(0.5 * 4)) = 2; q_1 = min(floor(4 * 1.0), 2) = 2; 2 left -> class 2's two
    assert alloc(classes, scores, 4, caps={1: 0.5}, floors={1: 1.0}) == [0, 1, 4, 5]


def test_floors_are_scale_invariant_and_independent_of_units():
    rng = np.random.default_rng(3)
    classes = rng.integers(0, 6, 500)
    scores = rng.random(500)
    floors = {GROUND: 0.17, CANOPY: 0.35, TRUNK: 0.25, TRELLIS: 0.17, FRUIT: 0.06}
    base = alloc(classes, scores, 120, caps={SKY: 0.02}, floors=floors)
    for k in (1e-3, 7.0, 1e4):
        assert alloc(classes, scores, 120, caps={SKY: 0.02}, floors={c: k * f for c, f in floors.items()}) == base
    assert len(base) == 120


def test_paper_floor_shares_at_12k():
    # Ample demand in every class: the five floors (summing to 1) reserve the whole budget,
    # q_c = floor(12000 phi_c) = 2040, 4200, 3000, 2040, 720; sky (capped at 2 %) gets nothing.
    rng = np.random.default_rng(0)
    classes = np.repeat(np.arange(6), 5000)
    scores = rng.random(classes.size)
    scores[classes == SKY] += 10.0                     # sky has the largest gradients
    floors = {GROUND: 0.17, CANOPY: 0.35, TRUNK: 0.25, TRELLIS: 0.17, FRUIT: 0.06}
    got = allocate_budget(classes, scores, 12000, caps={SKY: 0.02}, floors=floors)
    counts = np.bincount(classes[got], minlength=6).tolist()
    assert counts == [0, 2040, 4200, 3000, 2040, 720]
    # Reservations that exceed demand return to the pool, where sky's cap (240) still binds.
    few_trunk = classes.copy()
    few_trunk[(classes == TRUNK)] = IGNORE             # no trunk candidates
    few_trunk[np.nonzero(classes == TRUNK)[0][:100]] = TRUNK
    got = allocate_budget(few_trunk, scores, 12000, caps={SKY: 0.02}, floors=floors)
    counts = {c: int((few_trunk[got] == c).sum()) for c in (SKY, GROUND, CANOPY, TRUNK, TRELLIS, FRUIT, IGNORE)}
    assert counts[TRUNK] == 100 and counts[SKY] == 240
    assert counts[GROUND] >= 2040 and counts[CANOPY] >= 4200 and counts[TRELLIS] >= 2040
    assert sum(counts.values()) == 12000


def test_unconstrained_with_sky_dominating_gives_sky_everything():
    classes = np.repeat(np.arange(6), 50)
    scores = np.where(classes == SKY, 2.0, 1.0) + np.arange(classes.size) * 1e-6
    got = allocate_budget(classes, scores, 50)
    assert (classes[got] == SKY).all()


def test_ties_prefer_lower_index_and_inputs_are_checked():
    assert alloc([1, 1, 1], [0.5, 0.5, 0.5], 2) == [0, 1]
    with pytest.raises(ValueError):
        allocate_budget([1, 2], [0.1], 1)
    with pytest.raises(ValueError):
        allocate_budget([1], [0.1], 1, caps={1: 1.5})
    with pytest.raises(ValueError):
        allocate_budget([1], [0.1], 1, floors={1: -1.0})
