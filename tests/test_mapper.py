"""The mapper: active/dormant store, optimizer rules, switches, schedules, learning, resume.

The learning and run tests use a small generated pear-harvesting sequence (40 frames, 4 keyframes,
160x100 images, ground-truth poses), rendered and supervised at 160x100 to keep the suite fast on
two busy cores.
"""
import argparse
import dataclasses
import io
import json
import math
import time

import cv2
import numpy as np
import pytest
import torch

from arborsplat_ti.bench import activation as activation_bench
from arborsplat_ti.classes import GROUND
from arborsplat_ti.data.reader import open_sequence
from arborsplat_ti.evaluation.semantic import ConfusionMatrix
from arborsplat_ti.config import RunConfig
from arborsplat_ti.mapping import MapperConfig, Mapper, apply_variant, prepare_view
from arborsplat_ti.mapping.gaussians import FIELDS, GaussianStore
from arborsplat_ti.mapping.losses import (LossBalancer, depth_loss, normalized_logits, photometric_loss, semantic_loss,
                                          sky_opacity_loss)
from arborsplat_ti.mapping.map_io import load_checkpoint, read_map_ply
from arborsplat_ti.mapping.refinement import DensifyStats, refine
from arborsplat_ti.imaging import photometric_target
from arborsplat_ti.mapping.rows import PackedRows, Rows
from arborsplat_ti.mapping.views import VisibleSpace
from arborsplat_ti.run import CheckpointMismatch, OnlineRun, RunOptions
from arborsplat_ti.run.keyframe_source import KeyframeSource
from arborsplat_ti.segmentation import SemanticLabeler
from arborsplat_ti.sim.generate import generate

LRS = {"means": 1e-3, "log_scales": 5e-3, "quats": 1e-3, "opacity_logits": 5e-2, "sh_dc": 2.5e-3,
       "sem_logits": 5e-2}


# --------------------------------------------------------------------------------------------
# Store: active/dormant swap
# --------------------------------------------------------------------------------------------
def _grid_store(spill_dir=None, seed=0, n=6000):
    """spill_dir: dormant blocks go there as soon as no keyframe meets them (a zero RAM budget)."""
    gen = torch.Generator().manual_seed(seed)
    store = GaussianStore(torch.device("cpu"), sh_degree=0, lrs=LRS, voxel_size_m=0.1, spill_dir=spill_dir,
                          dormant_ram_bytes=0)
    store.add({
        "means": torch.rand(n, 3, generator=gen) * 3.0 - 1.5,
        "log_scales": torch.randn(n, 3, generator=gen) - 4,
        "quats": torch.randn(n, 4, generator=gen),
        "opacity_logits": torch.randn(n, generator=gen),
        "sh_dc": torch.randn(n, 3, generator=gen),
        "sh_rest": torch.zeros(n, 0, 3),
        "sem_logits": torch.randn(n, 6, generator=gen),
    })
    for _ in range(3):  # non-zero moments
        store.zero_grad()
        for name in store.trainable:
            store.active[name].grad = torch.randn(store.active[name].shape, generator=gen)
        store.step(torch.ones(store.n_active, dtype=torch.bool))
    return store


def _by_id(rows):
    order = torch.argsort(rows.ids)
    return rows.select(order)


def _voxel_ids(points: np.ndarray) -> set:
    return {tuple(v) for v in np.floor(points.astype(np.float64) * 10.0).astype(np.int64)}


@pytest.mark.parametrize("spilled", [False, True])
def test_active_dormant_swap_is_lossless_and_exact(spilled, tmp_path):
    # spilled: every dormant block goes to a file at once (a zero RAM budget), and must come back
    # bit for bit
    store = _grid_store(tmp_path / "dormant" if spilled else None)
    before = _by_id(store.all_rows())
    steps = store.adam_steps()
    rng = np.random.default_rng(1)
    # A sequence of "keyframes": points over a moving window, with a return to the first region.
    # (the second leaves the x > 0 cells unmet: their blocks are spilled, and the third reads them)
    windows = [(-1.5, 0.0), (-1.5, -0.2), (0.5, 1.5), (-0.5, 1.0), (-1.5, -0.2), (-1.5, 1.5)]
    on_disk_only = []
    for lo, hi in windows:
        pts = np.column_stack([rng.uniform(lo, hi, 4000), rng.uniform(-1.5, 1.5, 4000),
                               rng.uniform(-1.5, 1.5, 4000)]).astype(np.float32)
        stats = store.activate(torch.from_numpy(pts))
        # nothing lost, duplicated or altered (parameters and both Adam moments), ids unique
        after = _by_id(store.all_rows())
        assert torch.equal(after.ids, before.ids)
        for name in FIELDS:
            assert torch.equal(after.fields[name], before.fields[name]), name
        for name in store.trainable:
            assert torch.equal(after.exp_avg[name], before.exp_avg[name])
            assert torch.equal(after.exp_avg_sq[name], before.exp_avg_sq[name])
        assert store.adam_steps() == steps
        # active = exactly the Gaussians sharing a voxel with the points (numpy reference)
        vox = _voxel_ids(pts)
        means = before.fields["means"].numpy()
        want = {int(i) for i, m in zip(before.ids, np.floor(means.astype(np.float64) * 10).astype(np.int64))
                if tuple(m) in vox}
        assert set(store.active_ids.tolist()) == want
        assert stats.kept + stats.reactivated == store.n_active
        assert store.n_active + store.n_dormant == len(before)
        if spilled:   # over the zero budget only the blocks this keyframe met or made stay in RAM
            latest = store.dormant.activations
            assert all(b.rows is None or b.last_met == latest for b in store.dormant.blocks)
            on_disk_only.append(sum(b.n for b in store.dormant.blocks if b.rows is None))
    assert stats.reactivated > 0 and len(store.dormant.blocks) >= 2
    if spilled:
        assert max(on_disk_only) > 0
        held = {b.file for b in store.dormant.blocks if b.file is not None}
        files = {p.name for p in (tmp_path / "dormant").glob("*.pt")}
        assert len(files) > len(held)                             # replaced blocks' files stay ...
        store.dormant.commit()                                    # ... until a checkpoint holds the new ones
        assert {p.name for p in (tmp_path / "dormant").glob("*.pt")} == held


def test_a_spilled_block_keyframes_meet_is_read_once_and_stays_in_ram_while_they_meet_it(tmp_path, monkeypatch):
    from arborsplat_ti.mapping.dormant import DormantSet

    rows = _grid_store(n=500).all_rows()
    rows.fields["means"] = rows.fields["means"].abs()                # all in one 4 m cell: one block
    dormant = DormantSet(0.1, tmp_path / "dormant", ram_budget_bytes=0)
    dormant.add(rows, torch.arange(len(rows)))
    (block,) = dormant.blocks
    assert block.rows is None and block.file is not None             # spilled at once
    reads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: reads.append(1) or real_load(*a, **k))
    everywhere = [("view", lambda lo, hi, max_scale_m: np.ones(len(lo), bool))]
    for _ in range(3):            # three keyframes meet it, none take rows: over the budget, it stays
        back, tested = dormant.take_returning(everywhere, lambda r, k, met: torch.zeros(len(r), dtype=torch.bool))
        assert back == [] and tested == 1
    assert len(reads) == 1 and dormant.blocks[0].rows is not None
    assert torch.equal(dormant.blocks[0].rows.unpack().ids, rows.ids)
    assert dormant.ram_bytes_peak == dormant.blocks[0].nbytes() == 500 * 256   # 3 x 20 floats, id, key
    dormant.take_returning([], lambda r, k, met: None)                # one that does not meet it: dropped, file kept
    assert dormant.blocks[0].rows is None and dormant.blocks[0].file == block.file


def test_packed_rows_hold_every_field_and_moment_bit_for_bit():
    """The dormant form: two matrices, unpacked into views equal to the rows packed, through a
    selection, a join and a torch.save round trip (SH degree 1: a (K, 3) field)."""
    gen = torch.Generator().manual_seed(3)
    shapes = {"means": (3,), "opacity_logits": (), "sh_rest": (3, 3)}
    fields = {k: torch.randn(10, *v, generator=gen) for k, v in shapes.items()}
    rows = Rows(fields, {k: torch.randn_like(v) for k, v in fields.items()},
                {k: torch.rand_like(v) for k, v in fields.items()}, torch.arange(100, 110))
    keys = torch.arange(10) * 7
    packed = PackedRows.pack(rows, keys)
    assert packed.values.shape == (10, 3 * 13) and packed.index.shape == (10, 2)
    pick = torch.tensor([7, 2, 5])
    buffer = io.BytesIO()
    torch.save(PackedRows.cat([packed, packed.select(pick)]).to_dict(), buffer)
    buffer.seek(0)
    back = PackedRows.from_dict(torch.load(buffer, weights_only=True))
    want = Rows.cat([rows, rows.select(pick)])
    got = back.unpack()
    for group in ("fields", "exp_avg", "exp_avg_sq"):
        for name, value in getattr(want, group).items():
            assert torch.equal(getattr(got, group)[name], value), (group, name)
    assert torch.equal(got.ids, want.ids) and torch.equal(back.keys, torch.cat([keys, keys[pick]]))


def test_dormant_rows_join_the_block_of_their_cell_spilled_or_not(tmp_path):
    """Three deactivations over two 4 m cells make two blocks, each holding its cell's rows in
    the order they went dormant, whether the earlier rows were in RAM or only in their file."""
    from arborsplat_ti.mapping.dormant import DormantSet

    rows = _grid_store(n=600).all_rows()
    rows.fields["means"] = rows.fields["means"].abs()                # x, y in [0, 1.5]: cell (0, 0)
    rows.fields["means"][300:, 0] += 4.0                             # the second half one cell over in x
    parts = [torch.arange(0, 100), torch.arange(300, 450), torch.arange(100, 300), torch.arange(450, 600)]
    for budget in (float("inf"), 0):
        dormant = DormantSet(0.1, tmp_path / f"dormant{budget}", ram_budget_bytes=budget)
        for index in parts:
            dormant.add(rows.select(index), index)
        assert len(dormant.blocks) == 2 and len(dormant) == 600
        ids = [dormant._rows_of(b).unpack().ids for b in dormant.blocks]
        assert torch.equal(ids[0], rows.ids[:300]) and torch.equal(ids[1], rows.ids[300:])
        assert torch.equal(dormant._rows_of(dormant.blocks[1]).keys, torch.arange(300, 600))


def test_a_keyframes_points_meet_the_blocks_of_the_cells_they_touch():
    from arborsplat_ti.mapping.dormant import DormantSet

    near = DormantSet(0.1).near_voxels(np.array([[5, 5, 0], [45, 130, 3]]))    # cells (0, 0) and (1, 3)
    lo = np.array([[0, 0, 0], [40, 0, 0], [40, 120, 0], [0, 40, 0], [41, 121, 9]])
    hi = np.array([[39, 39, 2], [79, 39, 2], [79, 159, 2], [79, 159, 2], [42, 122, 9]])
    # cell (0, 0); (1, 0) untouched; (1, 3); a block over six cells, one touched (from an old
    # checkpoint); in cell (1, 3) but above the points' box
    assert near(lo, hi, np.zeros(len(lo))).tolist() == [True, False, True, True, False]


def test_the_warm_up_keyframe_runs_every_stage_of_a_keyframe():
    # warm_up maps views.synthetic_view so that every kernel a keyframe calls has run before the
    # "until next" clock starts: activation, seeding, the render and its gradient with every
    # class, the evaluation and a refinement that densifies
    from arborsplat_ti.classes import NUM_CLASSES
    from arborsplat_ti.mapping.views import synthetic_view
    for cfg in (MapperConfig(), MapperConfig(depth_weight=1.0, render_width=96, render_height=60)):
        r = Mapper(cfg).process_keyframe(synthetic_view(cfg, "cpu"), should_stop=lambda: True)
        assert r.steps == 1 and r.seeded > 1000 and r.pairs > 0 and r.refine.cloned + r.refine.split > 0
        assert np.unique(r.labels).tolist() == list(range(NUM_CLASSES))
        assert r.labels.shape == (cfg.label_height, cfg.label_width)


def test_visible_space_activates_what_the_keyframe_sees():
    """A camera at the origin looking down +z at a wall 4 m away (left half) and sky (right half):
    Gaussians in front of the wall, within its noise margin, or against the sky are seen; those
    behind the wall, outside the image, or where depth is unknown are not; one whose mean is
    outside the image is seen where its footprint reaches in."""
    K = torch.tensor([[20.0, 0, 10], [0, 20.0, 5], [0, 0, 1]])
    surface = torch.zeros(10, 20)
    surface[:, :10] = 4.0                         # wall (left half)
    surface[:, 10:] = float("inf")                # sky (right half) ...
    surface[:5, 15:] = 0.0                        # ... except an unknown corner (top right)
    space = VisibleSpace(torch.eye(4), K, surface, near_m=0.01, far_m=20.0)
    points = torch.tensor([
        [-0.5, 0.0, 2.0],    # in front of the wall: seen
        [-1.0, 0.0, 4.15],   # 0.15 m behind it, within max(0.1, 5 % of 4 m = 0.2 m): seen
        [-1.0, 0.0, 4.5],    # behind the wall: hidden
        [0.5, 0.1, 12.0],    # against the sky, nearer than far: seen
        [0.5, 0.1, 25.0],    # beyond far: not seen
        [1.0, -0.2, 3.0],    # unknown depth: not seen
        [-9.0, 0.0, 2.0],    # outside the image
        [0.0, 0.0, -1.0],    # behind the camera
    ])
    point_like = torch.zeros(len(points))
    assert space.contains(points, point_like).tolist() == [True, True, False, True, False, False, False, False]
    # 5 cm in front of the lens, its mean 2 cm left of the image (x / z = -0.9 against -0.5 at the
    # edge): a 16 cm Gaussian covers the whole view, a 5 mm one misses it
    lens = torch.tensor([[-0.045, 0.0, 0.05]])
    assert space.contains(lens, torch.tensor([0.5])).tolist() == [True]
    assert space.contains(lens, torch.tensor([0.005])).tolist() == [False]
    # 2 m behind the wall, its mean on the wall's last column: hidden, unless its footprint
    # (0.5 m at 6 m: 1.7 px) spreads over the sky beside it
    edge = torch.tensor([[-0.15, 0.0, 6.0]])
    assert space.contains(edge, torch.tensor([0.0])).tolist() == [False]
    assert space.contains(edge, torch.tensor([0.5])).tolist() == [True]
    # activation = voxel rule OR seen; the moves stay lossless (checked above for the voxel rule)
    store = GaussianStore(torch.device("cpu"), sh_degree=0, lrs=LRS, voxel_size_m=0.1)
    n = len(points)
    store.add({"means": points, "log_scales": torch.full((n, 3), -3.0), "quats": torch.tensor([[1.0, 0, 0, 0]] * n),
               "opacity_logits": torch.zeros(n), "sh_dc": torch.zeros(n, 3), "sh_rest": torch.zeros(n, 0, 3),
               "sem_logits": torch.zeros(n, 6)})
    store.activate(torch.tensor([[100.0, 100.0, 100.0]]))             # all dormant
    assert store.n_active == 0
    store.activate(points[[2]], space)                                 # the hidden one by its voxel
    assert sorted(store.active_ids.tolist()) == [0, 1, 2, 3]
    assert store.n_active + store.n_dormant == n
    # the box test is conservative: a box holding a seen point passes; hidden, far, outside, behind fail
    box_seen = space.box_test()
    for p, alone_seen in zip(points.numpy(), [True, True, False, True, False, None, False, False]):
        if alone_seen is not None:
            assert box_seen(p[None] - 0.01, p[None] + 0.01).tolist() == [alone_seen]
    rng = np.random.default_rng(0)
    lo = rng.uniform([-3, -2, -2], [3, 2, 22], (300, 3))
    hi = lo + rng.uniform(0.01, 3.0, (300, 3))
    passed = box_seen(lo, hi)
    for k in range(300):
        inside = torch.from_numpy(rng.uniform(lo[k], hi[k], (200, 3))).float()
        assert passed[k] or not space.contains(inside, torch.zeros(200)).any()
    assert 0 < passed.sum() < 300
    # ... and widened by its rows' largest reach, for rows with a footprint
    reach = rng.uniform(0.0, 1.0, 300)
    passed = box_seen(lo - reach[:, None], hi + reach[:, None])
    for k in range(300):
        inside = torch.from_numpy(rng.uniform(lo[k], hi[k], (200, 3))).float()
        assert passed[k] or not space.contains(inside, torch.full((200,), reach[k])).any()
    # blocks are 4 m ground cells of a deactivation; the one of the point outside the image (x =
    # -9 m, alone in its cell) is not tested, every block holding a seen point is
    store.activate(torch.zeros((0, 3)))                                # all dormant again
    blocks = store.dormant.blocks
    holds_seen = [bool(space.contains(b.rows.unpack().fields["means"], b.rows.unpack().reach_m()).any()) for b in blocks]
    outside = [b.rows.unpack().ids.tolist() == [6] for b in blocks]
    tested = store.activate(torch.zeros((0, 3)), space).blocks_tested
    assert any(outside) and sum(holds_seen) <= tested <= len(blocks) - 1
    shifted = VisibleSpace(torch.tensor([[1.0, 0, 0, -100], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), K,
                           surface, near_m=0.01, far_m=20.0)          # a camera 100 m away
    assert store.activate(torch.zeros((0, 3)), shifted).blocks_tested == 0


def test_a_gaussian_moved_out_and_back_optimizes_as_if_it_never_left():
    a, b = _grid_store(), _grid_store()
    b.activate(b.active["means"].detach()[[3000, 5000]])              # nearly everything goes dormant
    assert b.n_dormant > 0.99 * len(b)
    c = torch.arange(-1.55, 1.6, 0.1)
    b.activate(torch.cartesian_prod(c, c, c))                          # every voxel: all come back, reordered
    assert b.n_active == a.n_active and not torch.equal(b.active_ids, a.active_ids)
    gen = torch.Generator().manual_seed(5)
    grads = {n: torch.randn(a.active[n].shape, generator=gen) for n in a.trainable}  # by id
    for s in (a, b):
        for _ in range(2):
            s.zero_grad()
            for n in s.trainable:
                s.active[n].grad = grads[n][s.active_ids]
            s.step(torch.ones(s.n_active, dtype=torch.bool))
    ra, rb = _by_id(a.all_rows()), _by_id(b.all_rows())
    for n in a.trainable:
        assert torch.equal(ra.fields[n], rb.fields[n]) and torch.equal(ra.exp_avg_sq[n], rb.exp_avg_sq[n])


def test_hidden_rows_are_untouched_by_the_step():
    store = _grid_store(n=200)
    vis = torch.zeros(store.n_active, dtype=torch.bool)
    vis[::2] = True
    before = store.active_rows()
    before = type(before)({k: v.clone() for k, v in before.fields.items()},
                          {k: v.clone() for k, v in before.exp_avg.items()},
                          {k: v.clone() for k, v in before.exp_avg_sq.items()}, before.ids.clone())
    store.zero_grad()
    for name in store.trainable:  # hidden rows have zero gradient, as a render gives them
        g = torch.randn(store.active[name].shape)
        g[~vis] = 0
        store.active[name].grad = g
    store.step(vis)
    after = store.active_rows()
    for name in store.trainable:
        assert torch.equal(after.fields[name][~vis], before.fields[name][~vis])
        assert torch.equal(after.exp_avg[name][~vis], before.exp_avg[name][~vis])
        assert not torch.equal(after.fields[name][vis], before.fields[name][vis])


def test_active_cap_bounds_growth():
    store = GaussianStore(torch.device("cpu"), lrs=LRS, max_active=10)
    f = {"means": torch.zeros(8, 3), "log_scales": torch.zeros(8, 3), "quats": torch.ones(8, 4),
         "opacity_logits": torch.zeros(8), "sh_dc": torch.zeros(8, 3), "sh_rest": torch.zeros(8, 0, 3),
         "sem_logits": torch.zeros(8, 6)}
    store.add(f)
    assert store.room() == 2
    with pytest.raises(ValueError):
        store.add(f)


def test_refine_clones_splits_prunes_within_budget():
    store = GaussianStore(torch.device("cpu"), lrs=LRS)
    n = 8
    means = torch.tensor([[x, 0.0, 3.0] for x in np.linspace(-1, 1, n)], dtype=torch.float32)
    scales = torch.tensor([0.01, 0.01, 0.2, 0.2, 0.01, 0.01, 0.9, 0.01])   # two large, one oversized
    opac = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.001, 0.5, 0.5])        # one transparent
    store.add({"means": means, "log_scales": torch.log(scales)[:, None].repeat(1, 3),
               "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
               "opacity_logits": torch.logit(opac), "sh_dc": torch.zeros(n, 3),
               "sh_rest": torch.zeros(n, 0, 3), "sem_logits": torch.zeros(n, 6)})
    stats = DensifyStats.zeros(n, "cpu")
    stats.grad_sum[:] = torch.tensor([1.0, 0.0, 2.0, 0.5, 3.0, 4.0, 5.0, 0.1])
    stats.count[:] = 1
    labels = np.full((10, 16), GROUND, np.uint8)
    K = torch.tensor([[8.0, 0, 8], [0, 8.0, 5], [0, 0, 1]])
    out = refine(store, stats, budget=3, grad_threshold=0.2, split_scale_m=0.05, split_factor=1.6,
                 prune_min_opacity=0.005, prune_max_scale_m=0.5, prune_max_radius_px=1e9,
                 viewmat=torch.eye(4), K_label=K, labels=labels, caps=None, floors=None,
                 generator=torch.Generator().manual_seed(0))
    # candidates above threshold, not pruned: 0 (1.0), 2 (2.0), 3 (0.5), 4 (3.0); top 3 = 4, 2, 0
    assert out.candidates == 4 and out.selected == 3
    assert out.split == 1 and out.cloned == 2 and out.pruned == 2
    assert out.selected_per_class == {"ground": 3}
    assert store.n_active == n + 3 - 2
    s = torch.exp(store.active["log_scales"].detach()).max(1).values
    # the split parent (id 2) and its child both shrank by 1.6; clones keep the size
    ids = store.active_ids.tolist()
    assert math.isclose(float(s[ids.index(2)]), 0.2 / 1.6, rel_tol=1e-5)
    assert sorted(np.round(s.numpy(), 4).tolist()).count(round(0.2 / 1.6, 4)) == 2
    assert 5 not in ids and 6 not in ids


def test_losses_match_their_definitions():
    torch.manual_seed(0)
    S = torch.randn(4, 5, 6)
    A = torch.rand(4, 5) * 0.5 + 0.01
    y = torch.randint(0, 6, (4, 5))
    y[0, 0] = 255
    # eq. 2: the softmax sees S / max(A, eps); fully opaque pixels are unchanged
    assert torch.allclose(normalized_logits(S, torch.ones(4, 5)), S)
    ce = semantic_loss(S, A, y)
    z = (S / A[..., None]).reshape(-1, 6)
    keep = y.reshape(-1) != 255
    want = -torch.log_softmax(z[keep], 1)[torch.arange(int(keep.sum())), y.reshape(-1)[keep]].mean()
    assert torch.allclose(ce, want)
    assert not torch.allclose(semantic_loss(S, A, y, opacity_norm=False), ce)
    assert float(semantic_loss(S, A, torch.full((4, 5), 255))) == 0.0
    # eq. 4 with the pinned weight 0.5 e^2.5
    bal = LossBalancer()
    total = bal(torch.tensor(0.3), torch.tensor(0.7)).detach()
    assert math.isclose(float(total), 0.5 * 0.3 + 0.5 * math.exp(2.5) * 0.7 - 1.25, rel_tol=1e-6)
    assert list(dict(bal.named_parameters())) == ["v_photo"]
    assert list(dict(LossBalancer(learn_v_sem=True).named_parameters())) == ["v_photo", "v_sem"]
    # L_d: |sum w z - A d| / d over the pixels with a depth; none: zero
    D, d = torch.tensor([[2.0, 0.5], [9.0, 1.0]]), torch.tensor([[4.0, 0.0], [3.0, 2.0]])
    A2 = torch.tensor([[0.5, 0.3], [1.0, 0.25]])
    assert math.isclose(float(depth_loss(D, A2, d)), (0.0 + 6.0 / 3.0 + 0.5 / 2.0) / 3, rel_tol=1e-6)
    assert float(depth_loss(D, A2, torch.zeros(2, 2))) == 0.0
    # L_sky: the mean opacity over the sky pixels; none: zero
    sky = torch.tensor([[True, False], [True, False]])
    assert math.isclose(float(sky_opacity_loss(A2, sky)), (0.5 + 1.0) / 2, rel_tol=1e-6)
    assert float(sky_opacity_loss(A2, torch.zeros(2, 2, dtype=torch.bool))) == 0.0
    # L_c = 0.8 L1 + 0.2 (1 - SSIM); SSIM of an image with itself is 1
    from arborsplat_ti.mapping.losses import gaussian_window, ssim
    img = torch.rand(20, 30, 3)
    w = gaussian_window()
    assert math.isclose(float(ssim(img, img, w)), 1.0, rel_tol=1e-5)
    assert math.isclose(float(photometric_loss(img, img * 0 + 0.5, w)),
                        0.8 * float((img - 0.5).abs().mean()) + 0.2 * (1 - float(ssim(img, img * 0 + 0.5, w))),
                        rel_tol=1e-5)


def _ssim_2d(img, ref, window2d):
    """SSIM with the 2-D window as one k x k convolution per moment (INRIA 3DGS's form)."""
    c, pad = img.shape[-1], window2d.shape[-1] // 2
    x, y = img.permute(2, 0, 1)[None], ref.permute(2, 0, 1)[None]
    w = window2d[None, None].expand(c, 1, *window2d.shape)
    blur = lambda t: torch.nn.functional.conv2d(t, w, padding=pad, groups=c)  # noqa: E731
    mu_x, mu_y = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mu_x ** 2, blur(y * y) - mu_y ** 2, blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return (((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))).mean()


def test_separable_ssim_equals_the_2d_window_with_its_gradient():
    from arborsplat_ti.mapping.losses import gaussian_window, ssim
    g = torch.Generator().manual_seed(3)
    img = torch.rand(37, 53, 3, generator=g, requires_grad=True)
    ref = (img.detach() + 0.2 * torch.rand(37, 53, 3, generator=g)).clamp(0, 1)
    k = gaussian_window(11, 1.5)
    assert k.shape == (11,) and math.isclose(float(k.sum()), 1.0, rel_tol=1e-6)
    fast = ssim(img, ref, k)
    (grad_fast,) = torch.autograd.grad(fast, img)
    slow = _ssim_2d(img, ref, k[:, None] * k[None, :])
    (grad_slow,) = torch.autograd.grad(slow, img)
    assert 0.3 < float(slow) < 0.99
    assert math.isclose(float(fast), float(slow), rel_tol=1e-6)
    assert float((grad_fast - grad_slow).abs().max()) <= 1e-4 * float(grad_slow.abs().max())


# --------------------------------------------------------------------------------------------
# Generated sequence
# --------------------------------------------------------------------------------------------
TEST_CFG = dict(render_width=160, render_height=100, label_width=160, label_height=100, far_m=20.0,
                max_point_depth_m=20.0, budget=2000, steps_per_keyframe=5)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "pear"
    generate("pear_harvesting", out, frames=40, val_frames=2, seed=0, width=160, height=100, progress=False)
    return open_sequence(out)


def _labeler(seq, cfg):
    return SemanticLabeler(RunConfig(mapper=cfg).height_prior_config("pear"), seq.calibration.inline_camera)


def _keyframes(seq, n):
    source = KeyframeSource(seq.train, "ground-truth", RunConfig().odometry, 1.0, 15.0)
    keyframes = list(source)[:n]
    assert len(keyframes) == n
    return source, keyframes


def _views(seq, cfg, n):
    """The first n training keyframes on ground-truth poses, prepared as the run prepares them."""
    targets = _labeler(seq, cfg) if cfg.semantics else None
    source, keyframes = _keyframes(seq, n)
    for kf in keyframes:
        yield prepare_view(kf.frame, kf.T_world_cam, targets(kf.frame) if targets else None, cfg, "cpu",
                           source.lidar_world(kf.stamp_ns) if cfg.lidar_points else None)


def _map(seq, cfg, n_keyframes):
    mapper = Mapper(cfg)
    results = [mapper.process_keyframe(v) for v in _views(seq, cfg, n_keyframes)]
    return mapper, results


def test_view_blackens_sky_and_drops_sky_points(sequence):
    cfg = MapperConfig(**TEST_CFG)
    f = _keyframes(sequence, 1)[1][0].frame
    v = next(_views(sequence, cfg, 1))
    sky = f.mono_inv_depth <= 0
    assert sky.any() and not sky.all()
    u, px = v.point_pixel[:, 0], v.point_pixel[:, 1]
    assert not sky[px, u].any()                             # no stereo or LiDAR point in the sky
    assert (v.point_depth <= cfg.max_point_depth_m).all()
    H, W = sky.shape
    assert float(photometric_target(f.rgb, sky, W, H)[sky].max()) == 0.0
    # at the render size, pixels whose whole footprint is sky are black
    all_sky = cv2.resize(sky.astype(np.float32), (v.width, v.height), interpolation=cv2.INTER_AREA) >= 1.0
    assert all_sky.sum() > 100 and float(v.image.numpy()[all_sky].max()) == 0.0
    # LiDAR adds points (e.g. in the stereo matcher's blind left band)
    stereo_only = next(_views(sequence, dataclasses.replace(cfg, lidar_points=False), 1))
    assert len(v.point_depth) > len(stereo_only.point_depth)


def test_a_view_whose_depth_covers_half_the_image_gets_a_background_shell(sequence):
    from arborsplat_ti.mapping.views import background_shell
    cfg = MapperConfig(**{**TEST_CFG, "lidar_points": False})
    full = next(_views(sequence, cfg, 1))
    cam = _keyframes(sequence, 1)[1][0].camera
    mono = _keyframes(sequence, 1)[1][0].frame.mono_inv_depth
    u, v = full.point_pixel[:, 0], full.point_pixel[:, 1]
    assert len(background_shell(u, v, cam, mono, cfg)[0]) == 0           # stereo covers the view
    lower = v >= cam.height // 2                                        # a sensor that sees the lower half
    shell, su, sv = background_shell(u[lower], v[lower], cam, mono, cfg)
    assert len(shell) > 100 and np.all(shell[:, 2] == cfg.background_depth_m)
    assert np.all(sv < cam.height // 2 + cfg.background_block_px * cam.height // cfg.render_height)
    assert np.all(mono[sv, su] > 0)                                     # never on the sky
    # the projection of each shell point is its pixel
    K = cam.K
    np.testing.assert_array_equal(np.floor(shell[:, 0] / shell[:, 2] * K[0, 0] + K[0, 2]), su)


def test_map_learns_colour_and_semantics(sequence):
    """Training-view PSNR and mIoU (pooled over 3 keyframes, vs ground truth) rise well above their
    first-step values (the render the first step optimizes: seeded Gaussians at opacity 0.1 with
    zero logits, which label everything class 0). Measured on this sequence at 160x100, 30 steps
    per keyframe: PSNR 8.7 -> 14.8 dB (these first keyframes look at the hedge beyond the 6 m
    stereo limit, which only LiDAR returns seed), mIoU 0.08 -> 0.97 (sky and ground only); the
    thresholds (+5 dB and 13.5 dB, 0.47) leave ~1.3 dB and ~0.5 of margin. Per frame (no replay,
    no label confidence): every step is on the keyframe scored; replay has its own tests."""
    from arborsplat_ti.mapping.seeding import seed_gaussians
    cfg = apply_variant(MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 30, "seed_semantics": "zero"}), "full")
    views = list(_views(sequence, cfg, 3))
    start = Mapper(cfg)
    start.store.activate(views[0].points_world)
    seed_gaussians(start.store, views[0], cfg)
    psnr0, labels0, _ = start.evaluate(views[0])
    cm0 = ConfusionMatrix().update(views[0].gt_labels, labels0)
    mapper = Mapper(cfg)
    results = [mapper.process_keyframe(v) for v in views]
    cm = ConfusionMatrix()
    for v, r in zip(views, results):
        cm.update(v.gt_labels, r.labels)
    psnr = float(np.mean([r.psnr_db for r in results]))
    print(f"first step: PSNR {psnr0:.2f} dB, mIoU {cm0.miou():.3f}; after: PSNR {psnr:.2f} dB, "
          f"mIoU {cm.miou():.3f} {cm.summary()['iou']}")
    assert psnr > psnr0 + 5.0 and psnr > 13.5
    assert cm.miou() > cm0.miou() + 0.4 and cm.miou() > 0.47
    assert results[-1].loss_last["total"] < results[0].loss_first["total"]
    assert results[-1].n_dormant > 0 and results[-1].n_dormant + results[-1].n_active == len(mapper.store)


def test_semantic_logits_learn_only_from_l_sem_while_visible(sequence):
    cfg = MapperConfig(**TEST_CFG)
    mapper = Mapper(cfg)
    view = next(_views(sequence, cfg, 1))
    mapper.process_keyframe(view)
    store = mapper.store
    # an active Gaussian behind the camera: never visible, so its logits must not move
    behind = view.T_world_cam[:3, 3] - view.T_world_cam[:3, 2] * 1.0
    store.add({"means": torch.tensor(behind[None], dtype=torch.float32), "log_scales": torch.full((1, 3), -3.0),
               "quats": torch.tensor([[1.0, 0, 0, 0]]), "opacity_logits": torch.zeros(1),
               "sh_dc": torch.zeros(1, 3), "sh_rest": torch.zeros(1, 0, 3), "sem_logits": torch.ones(1, 6)})
    # the photometric loss alone gives the logits no gradient
    store.zero_grad()
    out, _ = mapper.render(view)
    photometric_loss(out.color, view.image, mapper.window).backward()
    g = store.active["sem_logits"].grad
    assert g is None or float(g.abs().max()) == 0.0
    before = store.active["sem_logits"].detach().clone()
    ids_before = store.active_ids.clone()
    stats = DensifyStats.zeros(store.n_active, "cpu")
    for _ in range(3):
        mapper.optimize_step(view, stats)
    after = store.active["sem_logits"].detach()
    assert torch.equal(store.active_ids, ids_before)
    assert torch.equal(after[-1], before[-1])              # invisible: unchanged
    assert not torch.equal(after[:-1], before[:-1])        # visible ones learn
    # with the semantic loss switched off the logits never change, and no semantic field is
    # rendered or scored (Table IV: "no semantic field is learned")
    cfg_off = apply_variant(MapperConfig(**TEST_CFG), "no-sem-loss")
    m2, res = _map(sequence, cfg_off, 1)
    assert "sem_logits" not in m2.store.trainable
    assert float(m2.store.active["sem_logits"].abs().max()) == 0.0
    assert math.isnan(res[0].loss_last["sem"]) and res[0].labels is None


def test_switches_change_what_they_claim(sequence):
    base = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 3, "sky_opacity_weight": 0.0})   # the paper's losses
    # Ours-NS: no segmentation targets, no logits rendered, no labels
    ns = apply_variant(base, "ns")
    m, r = _map(sequence, ns, 1)
    assert r[0].labels is None and "sem_logits" not in m.store.trainable
    assert math.isnan(r[0].loss_last["sem"])
    # learned v_sem moves from 0; pinned stays at -2.5
    m, _ = _map(sequence, apply_variant(base, "learned-vsem"), 1)
    assert m.balancer.learn_v_sem and float(m.balancer.v_sem.detach()) != 0.0
    m, _ = _map(sequence, base, 1)
    assert float(m.balancer.v_sem) == -2.5 and float(m.balancer.v_photo.detach()) != 0.0
    # no height prior: the raw labels supervise; they differ from the corrected ones here
    v_raw = next(_views(sequence, apply_variant(base, "no-height-prior"), 1))
    v_cor = next(_views(sequence, base, 1))
    assert (v_raw.labels_np != v_cor.labels_np).any()
    t = _labeler(sequence, apply_variant(base, "no-height-prior"))(_keyframes(sequence, 1)[1][0].frame)
    assert np.array_equal(v_raw.labels_np, t.raw_labels)
    # no opacity normalization: the loss the mapper optimizes is softmax(S)
    m = Mapper(apply_variant(base, "no-opacity-norm"))
    m.store.activate(v_cor.points_world)
    from arborsplat_ti.mapping.seeding import seed_gaussians
    seed_gaussians(m.store, v_cor, m.cfg)
    m.store.active["sem_logits"].data.normal_()
    out, sem = m.render(v_cor)
    l_plain = semantic_loss(sem.logits, sem.alpha, v_cor.labels, opacity_norm=False)
    l_norm = semantic_loss(sem.logits, sem.alpha, v_cor.labels, opacity_norm=True)
    want = float(m.balancer(photometric_loss(out.color, v_cor.image, m.window), l_plain))
    got = m.optimize_step(v_cor, DensifyStats.zeros(m.store.n_active, "cpu"))["total"]
    assert math.isclose(got, want, rel_tol=1e-5) and not math.isclose(float(l_plain), float(l_norm), rel_tol=1e-3)
    # the depth term: the view carries the stereo depth at the render size, and the step adds L_d
    deep = apply_variant(base, "depth")
    v_deep = next(_views(sequence, deep, 1))
    assert v_cor.depth_m is None and v_deep.depth_m.shape == (deep.render_height, deep.render_width)
    assert (v_deep.depth_m > 0).float().mean() > 0.3 and float(v_deep.depth_m.max()) <= deep.max_stereo_depth_m
    m = Mapper(deep)
    m.store.activate(v_deep.points_world)
    seed_gaussians(m.store, v_deep, m.cfg)
    out, sem = m.render(v_deep)
    want = float(m.balancer(photometric_loss(out.color, v_deep.image, m.window),
                            semantic_loss(sem.logits, sem.alpha, v_deep.labels))
                 + deep.depth_weight * depth_loss(out.depth, out.alpha, v_deep.depth_m))
    got = m.optimize_step(v_deep, DensifyStats.zeros(m.store.n_active, "cpu"))["total"]
    assert math.isclose(got, want, rel_tol=1e-5)
    # the sky term: the view carries the depth model's sky at the render size, and the step adds L_sky
    skyed = dataclasses.replace(base, sky_opacity_weight=1.0)
    v_sky = next(_views(sequence, skyed, 1))
    assert v_cor.sky is None and v_sky.sky.shape == (skyed.render_height, skyed.render_width)
    assert 0.05 < float(v_sky.sky.float().mean()) < 0.9
    m = Mapper(skyed)
    m.store.activate(v_sky.points_world)
    seed_gaussians(m.store, v_sky, m.cfg)
    out, sem = m.render(v_sky)
    want = float(m.balancer(photometric_loss(out.color, v_sky.image, m.window),
                            semantic_loss(sem.logits, sem.alpha, v_sky.labels)) + sky_opacity_loss(out.alpha, v_sky.sky))
    got = m.optimize_step(v_sky, DensifyStats.zeros(m.store.n_active, "cpu"))["total"]
    assert math.isclose(got, want, rel_tol=1e-5)
    # L_sem moves the geometry (the paper), or with "sem-logits-only" the logits alone
    for variant, moves in (("full", True), ("sem-logits-only", False)):
        m = Mapper(apply_variant(base, variant))
        assert m.cfg.single_pass == moves               # the logits-only semantic pass is a render of its own
        m.store.activate(v_cor.points_world)
        seed_gaussians(m.store, v_cor, m.cfg)
        m.store.active["sem_logits"].data.normal_()
        m.store.zero_grad()
        _, sem = m.render(v_cor)
        semantic_loss(sem.logits, sem.alpha, v_cor.labels).backward()
        assert float(m.store.active["sem_logits"].grad.abs().max()) > 0
        for name in ("means", "log_scales", "opacity_logits"):    # (seeds are isotropic: no rotation gradient)
            g = m.store.active[name].grad
            assert (g is not None and float(g.abs().max()) > 0) == moves, (variant, name)
    # a zero cap on sky: no sky candidate is densified
    capped = dataclasses.replace(base, class_caps={"sky": 0.0, "ground": 0.0})
    _, r = _map(sequence, capped, 2)
    assert all("sky" not in x.refine.selected_per_class and "ground" not in x.refine.selected_per_class for x in r)
    _, r = _map(sequence, base, 2)
    assert any("ground" in x.refine.selected_per_class for x in r)


def test_schedules_fixed_and_until_next(sequence):
    cfg = MapperConfig(**TEST_CFG)
    view = next(_views(sequence, cfg, 1))
    calls = []

    def after_four():
        calls.append(1)
        return len(calls) >= 4
    four = Mapper(cfg).process_keyframe(view, should_stop=after_four)
    assert four.steps == 4
    # a keyframe that is already due still gets one step
    one = Mapper(cfg).process_keyframe(view, should_stop=lambda: True)
    assert one.steps == 1
    # the work its steps did: composited pairs, forward and backward, growing with the steps
    assert 0 < one.pairs < four.pairs <= 5 * one.pairs
    m = Mapper(cfg)
    t0 = time.perf_counter()
    r = m.process_keyframe(view, should_stop=lambda: time.perf_counter() >= t0 + 1.0)
    assert r.steps > 1 and time.perf_counter() - t0 >= 1.0
    assert Mapper(cfg).process_keyframe(view).steps == cfg.steps_per_keyframe
    # refined before the last two steps: its Gaussians (clones included) take those two steps
    late = dataclasses.replace(cfg, steps_after_refine=2)
    m = Mapper(late)
    steps_seen = []
    real_step = m.optimize_step
    m.optimize_step = lambda *a, **k: steps_seen.append(m.store.n_active) or real_step(*a, **k)
    r = m.process_keyframe(view)
    assert r.steps == cfg.steps_per_keyframe and r.refine.selected > 0
    assert steps_seen[-2:] == [m.store.n_active] * 2 and steps_seen[-3] != m.store.n_active
    with pytest.raises(ValueError, match="steps_after_refine"):
        dataclasses.replace(cfg, steps_after_refine=cfg.steps_per_keyframe).validate()


def _assert_same_rows(ra, rb):
    assert torch.equal(ra.ids, rb.ids)
    for name in FIELDS:
        assert torch.equal(ra.fields[name], rb.fields[name]), name


def test_same_inputs_and_seed_give_the_same_map_and_a_restored_mapper_continues_identically(sequence):
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 4})
    views = list(_views(sequence, cfg, 3))
    a, b = Mapper(cfg), Mapper(cfg)
    for v in views[:2]:
        ra, rb = a.process_keyframe(v), b.process_keyframe(v)
        assert ra.refine.selected == rb.refine.selected and ra.psnr_db == rb.psnr_db
    _assert_same_rows(a.store.all_rows(), b.store.all_rows())
    # a mapper restored from a's state (through the checkpoint format) continues exactly like a
    c = Mapper(cfg)
    c.load_state_dict(torch.load(_save(a.state_dict()), weights_only=True))
    ra, rc = a.process_keyframe(views[2]), c.process_keyframe(views[2])
    assert ra.psnr_db == rc.psnr_db and ra.refine.split == rc.refine.split
    _assert_same_rows(a.store.all_rows(), c.store.all_rows())
    assert a.store.adam_steps() == c.store.adam_steps()
    assert float(a.balancer.v_photo.detach()) == float(c.balancer.v_photo.detach())


def _save(state):
    import io
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return buf


def _run(seq, out, cfg: MapperConfig, variant="full", max_keyframes=3, resume=False) -> dict:
    opts = RunOptions(stages=("track", "label", "map"), poses="ground-truth", variant=variant,
                      steps_per_keyframe=cfg.steps_per_keyframe, max_keyframes=max_keyframes, resume=resume)
    return OnlineRun(seq, out, RunConfig(mapper=cfg), opts).run()


def test_a_run_on_ground_truth_poses_writes_the_map_and_resume_equals_uninterrupted(sequence, tmp_path):
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 4})
    a = _run(sequence, tmp_path / "a", cfg, "ns")
    # the resumed run keeps no dormant Gaussian in RAM: its checkpoint names spilled files
    spilled = dataclasses.replace(cfg, dormant_ram_mb=0)
    _run(sequence, tmp_path / "c", spilled, "ns", max_keyframes=2)    # "interrupted" after 2
    files = {p.name for p in (tmp_path / "c" / "dormant").glob("*.pt")}
    assert files and files == {b["file"] for b in load_checkpoint(tmp_path / "c" / "checkpoint.pt")
                               ["mapper"]["store"]["blocks"]}
    c = _run(sequence, tmp_path / "c", spilled, "ns", resume=True)
    _assert_same_rows(read_map_ply(tmp_path / "a" / "map.ply")[0], read_map_ply(tmp_path / "c" / "map.ply")[0])
    # within the default budget every block stays in RAM, and checkpoints name each block's file
    ck = load_checkpoint(tmp_path / "a" / "checkpoint.pt")["mapper"]["store"]["blocks"]
    assert {p.name for p in (tmp_path / "a" / "dormant").glob("*.pt")} == {b["file"] for b in ck}
    assert a["n_keyframes_train"] == 3 and a["psnr_train_db"] == c["psnr_train_db"]
    assert a["psnr_val_db"] is not None and a["psnr_val_db"] == c["psnr_val_db"]   # held-out renders read the files
    assert a["miou_tv"] is None and a["cloud_struct_miou_fused"] is None     # Ours-NS: no labels, no fusion
    # the activation benchmark replays the last keyframes on the spilled run's checkpoint, reading
    # its blocks from a copy of its spill folder (the run's folder stays as it is)
    spill_files = sorted(p.name for p in (tmp_path / "c" / "dormant").iterdir())
    replay = activation_bench.run(argparse.Namespace(run=tmp_path / "c", keyframes=3))
    assert replay["keyframes"] == 3 and replay["n_gaussians"] == c["n_gaussians"]
    assert replay["first_activation_io"]["files_read"] > 0 and replay["reactivated_median"] > 0
    assert replay["ram_bytes_peak"] > 0
    assert sorted(p.name for p in (tmp_path / "c" / "dormant").iterdir()) == spill_files
    # the full configuration writes every metric tools/map.py promises, and the labels
    full = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 3})
    m = _run(sequence, tmp_path / "f", full, max_keyframes=2)
    saved = json.loads((tmp_path / "f" / "metrics.json").read_text())
    for key in ("psnr_train_db", "miou_tv", "struct_miou_tv", "iou_tv", "n_gaussians", "max_active_gaussians",
                "steps_per_keyframe_median", "wall_s"):
        assert saved[key] == m[key] and saved[key] is not None
    assert set(saved["iou_tv"]) == {"sky", "ground", "canopy", "trunk", "trellis", "fruit"}
    assert saved["n_gaussians"] == len(read_map_ply(tmp_path / "f" / "map.ply")[0])
    assert saved["steps_per_keyframe_median"] == 3
    labels = json.loads((tmp_path / "f" / "labels.json").read_text())["traversals"]
    assert labels["train"]["keyframes"] == len(list((tmp_path / "f" / "labels" / "train").glob("*.png")))
    # a checkpoint of another configuration is refused
    with pytest.raises(CheckpointMismatch):
        _run(sequence, tmp_path / "f", dataclasses.replace(full, budget=7), max_keyframes=2, resume=True)


# --------------------------------------------------------------------------------------------
# Multi-view consistency (issue 15): replay and label confidence
# --------------------------------------------------------------------------------------------
def test_replay_turns_spread_the_share_and_start_on_the_new_keyframe():
    turns = [Mapper(MapperConfig(**{**TEST_CFG, "replay_share_current": 0.25})).replay_turn(k) for k in range(8)]
    assert turns == [False, True, True, True, False, True, True, True]
    assert not any(Mapper(MapperConfig(**{**TEST_CFG, "replay_share_current": 1.0})).replay_turn(k) for k in range(8))


def test_replay_revisits_covisible_keyframes_least_used_first_and_only_their_semantics(sequence):
    # refine_steps only keeps the keyframes' images (for the replay_geometry step below); no final pass runs
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 6, "refine_steps": 1, "replay": True,
                          "replay_share_current": 0.5})
    views = list(_views(sequence, cfg, 3))
    mapper = Mapper(cfg)
    results = [mapper.process_keyframe(v) for v in views]
    assert [r.replayed for r in results] == [0, 3, 3]          # half of the steps, none before a past exists
    # keyframe 1 replays keyframe 0 three times; keyframe 2 starts with the unused keyframe 1
    assert [k.uses for k in mapper.memory.keyframes] == [4, 2, 0]
    assert mapper.memory.covisible(views[0].points_world + 100.0) == []   # nothing shares a voxel there
    # a replay step moves the semantic logits of what the replayed view sees, nothing else
    replay = mapper.replay_set(views[2])[0]
    before = {n: mapper.store.active[n].detach().clone() for n in FIELDS}
    v_photo = float(mapper.balancer.v_photo.detach())
    mapper.replay_step(replay)
    for name in FIELDS:
        same = torch.equal(before[name], mapper.store.active[name].detach())
        assert same != (name == "sem_logits"), name
    assert float(mapper.balancer.v_photo.detach()) == v_photo
    # with replay_geometry the replayed view moves the geometry too
    mapper.cfg = dataclasses.replace(cfg, replay_geometry=True)
    mapper.replay_step(replay)
    assert not torch.equal(before["means"], mapper.store.active["means"].detach())
    # without replay ("full"): no memory is kept and every step is on the new keyframe
    m, r = _map(sequence, apply_variant(dataclasses.replace(cfg, refine_steps=0, replay=False), "full"), 2)
    assert len(m.memory) == 0 and [x.replayed for x in r] == [0, 0]


def test_label_confidence_follows_the_posterior_the_veto_and_the_map(sequence):
    cfg = apply_variant(MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 20}), "confidence")
    view = next(_views(sequence, cfg, 1))
    vetoed = np.zeros(view.labels_np.shape, bool)
    vetoed[::3] = True                                  # the first keyframe has no plane yet, so no veto
    view = dataclasses.replace(view, vetoed=vetoed)
    mapper = Mapper(cfg)
    assert mapper.label_confidence(view) is not None
    peak = torch.from_numpy(view.posterior).max(0).values
    mapper.process_keyframe(view)
    conf = mapper.label_confidence(view)
    _, sem = mapper.render(view)
    labels = view.labels
    covered = (sem.alpha >= 0.5) & (labels != 255) & (labels != 0)
    agrees = torch.argmax(sem.logits, -1) == labels
    vetoed = torch.from_numpy(vetoed)
    expect = torch.where(peak > 0, peak, torch.ones_like(peak)) * torch.where(vetoed, 0.5, 1.0)
    own = covered & agrees
    assert own.sum() > 1000
    assert torch.allclose(conf[own], expect[own], atol=1e-5)            # the map agrees: weight 1
    assert torch.allclose(conf[~covered], expect[~covered])              # the map does not cover it
    # labels the map contradicts weigh at most 1 - 0.8 + 0.8 p(label) / max p
    wrong = dataclasses.replace(view, labels=torch.where(covered, (labels % 5) + 1, labels))
    conf_wrong = mapper.label_confidence(wrong)
    assert float(conf_wrong[covered].mean()) < 0.5 * float(conf[covered].mean())
    assert mapper.__class__(dataclasses.replace(cfg, label_confidence=False)).label_confidence(view) is None


def test_final_pass_steps_over_every_keyframe_once(sequence):
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 3, "refine_steps": 5, "replay": False})
    mapper, _ = _map(sequence, cfg, 2)
    assert len(mapper.memory) == 2                      # kept for the final pass without replay
    adam = mapper.store.adam_steps()["means"]
    assert mapper.final_pass()["steps"] == 5
    assert mapper.store.adam_steps()["means"] == adam + 5
    assert mapper.final_pass()["steps"] == 0            # once
    assert Mapper(dataclasses.replace(cfg, refine_steps=0)).final_pass()["steps"] == 0


def test_consolidation_fits_the_labels_of_all_keyframes_together_on_frozen_geometry(sequence):
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 6, "consolidate_epochs": 15})
    mapper, _ = _map(sequence, cfg, 3)
    assert len(mapper.memory) == 3 and mapper.memory.keyframes[0].image is None   # labels kept, not images
    # two keyframes call everything they label trunk, the last one ground, and the last one's own
    # steps wrote ground: consolidation moves every view toward the two-to-one majority (a
    # Gaussian's share follows its pixels in each view, so the last view, nearest its surface,
    # keeps the most ground)
    for i, kf in enumerate(mapper.memory.keyframes):
        kf.labels = np.where(kf.labels == 255, 255, 3 if i < 2 else GROUND).astype(np.uint8)
    views = [mapper.memory.materialise(i, "cpu", cfg.render_width, cfg.render_height, cfg.near_m, cfg.far_m).view
             for i in range(3)]
    for _ in range(10):
        mapper.optimize_step(views[2], None, geometry=False)

    def trunk_shares():
        shares = []
        for v in views:
            mapper.store.activate(v.points_world, v.visible)
            _, sem = mapper.render(v)
            shares.append(float((torch.argmax(sem.logits, -1)[(v.labels != 255) & (sem.alpha > 0.5)] == 3)
                                .float().mean()))
        return np.array(shares)

    assert trunk_shares().max() < 0.05
    before = _by_id(mapper.store.all_rows())
    out = mapper.final_pass()
    assert out["consolidation_steps"] == 15 * 3 and out["steps"] == 0
    trunk = trunk_shares()
    assert trunk.min() > 0.05 and trunk.mean() > 0.25 and trunk[0] > 0.25, trunk
    after = _by_id(mapper.store.all_rows())
    assert torch.equal(after.ids, before.ids)            # nothing seeded or pruned
    for name in FIELDS:                                  # only the logits moved
        assert torch.equal(after.fields[name], before.fields[name]) == (name != "sem_logits"), name
    assert mapper.final_pass()["consolidation_steps"] == 0                     # once


def test_consolidation_windows_cover_every_keyframe_half_overlapping(sequence):
    cfg = MapperConfig(**{**TEST_CFG, "steps_per_keyframe": 2, "consolidate_epochs": 2, "consolidate_window": 4})
    mapper, _ = _map(sequence, cfg, 5)
    seen = []
    mapper.optimize_step = lambda view, stats, confidence=None, geometry=True: seen.append((view.stamp_ns, geometry))
    assert mapper.consolidate_labels() == 2 * (4 + 4)   # windows [0, 4) and [1, 5): the last ends at the last
    stamps = [k.stamp_ns for k in mapper.memory.keyframes]
    assert {s for s, _ in seen[:8]} == set(stamps[:4]) and {s for s, _ in seen[8:]} == set(stamps[1:])
    assert not any(g for _, g in seen)
    assert Mapper(dataclasses.replace(cfg, consolidate_epochs=0)).consolidate_labels() == 0


