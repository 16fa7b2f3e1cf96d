"""Voxel keys and the voxel-set membership test (kernels/voxel_hash.py) against numpy."""
import numpy as np
import pytest
import torch

from kernels.voxel_hash import EMPTY, KEY_BITS, KEY_OFFSET, VoxelTable, voxel_keys


def ref_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    idx = np.floor(points.astype(np.float64) * (1.0 / voxel)).astype(np.int64) + KEY_OFFSET
    return (idx[:, 0] << (2 * KEY_BITS)) | (idx[:, 1] << KEY_BITS) | idx[:, 2]


def test_keys_match_numpy_including_negative_and_boundary_coordinates():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-60, 60, (20000, 3)).astype(np.float32)
    # exact voxel boundaries, values just below them, and the origin
    edges = np.array([[0.0, 0.1, -0.1], [0.3, -0.3, 1.0], [-1e-7, 1e-7, 0.0],
                      [np.nextafter(np.float32(0.2), np.float32(0)), 0.2, -0.2]], np.float32)
    pts = np.concatenate([pts, edges])
    got = voxel_keys(torch.from_numpy(pts), 0.1).numpy()
    np.testing.assert_array_equal(got, ref_keys(pts, 0.1))
    # one key per voxel and one voxel per key
    ix = np.floor(pts.astype(np.float64) * 10).astype(np.int64)
    pairs = np.unique(np.column_stack([ix, got]), axis=0)
    assert len(pairs) == len(np.unique(ix, axis=0)) == len(np.unique(got))
    assert (got >= 0).all()


def test_keys_reject_out_of_range_and_bad_shapes():
    with pytest.raises(ValueError):
        voxel_keys(torch.tensor([[2e5, 0.0, 0.0]]), 0.1)
    with pytest.raises(ValueError):
        voxel_keys(torch.tensor([[float("nan"), 0.0, 0.0]]), 0.1)
    with pytest.raises(ValueError):
        voxel_keys(torch.zeros(4, 2), 0.1)
    assert voxel_keys(torch.zeros(0, 3), 0.1).shape == (0,)


@pytest.mark.parametrize("n_set", [0, 1, 7, 5000, 60000])
def test_membership_matches_isin(n_set):
    rng = np.random.default_rng(n_set)
    set_pts = rng.uniform(-5, 5, (n_set, 3)).astype(np.float32)
    query_pts = rng.uniform(-6, 6, (30000, 3)).astype(np.float32)
    set_keys = voxel_keys(torch.from_numpy(set_pts), 0.1)
    table = VoxelTable(set_keys)            # duplicates included on purpose
    q = voxel_keys(torch.from_numpy(query_pts), 0.1)
    got = table.contains(q).numpy()
    want = np.isin(q.numpy(), set_keys.numpy())
    np.testing.assert_array_equal(got, want)
    assert len(table) == len(np.unique(set_keys.numpy()))
    assert table.capacity >= 2 * len(table)
    # every key of the set is found
    assert table.contains(set_keys).all()
    if n_set >= 5000:
        assert 0 < want.mean() < 1      # the test exercises hits and misses


def test_table_layout_is_deterministic_and_order_independent():
    rng = np.random.default_rng(5)
    keys = voxel_keys(torch.from_numpy(rng.uniform(-3, 3, (8000, 3)).astype(np.float32)), 0.1)
    a = VoxelTable(keys)
    b = VoxelTable(keys[torch.from_numpy(rng.permutation(keys.numel()))])
    c = VoxelTable(torch.unique(keys))
    assert torch.equal(a.table, b.table) and torch.equal(a.table, c.table)
    stored = a.table[a.table != EMPTY]
    np.testing.assert_array_equal(np.sort(stored.numpy()), np.unique(keys.numpy()))


def test_bad_key_tensors_are_rejected():
    with pytest.raises(ValueError):
        VoxelTable(torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError):
        VoxelTable(torch.tensor([-5], dtype=torch.int64))
    with pytest.raises(ValueError):
        VoxelTable(torch.tensor([1], dtype=torch.int64)).contains(torch.tensor([1.0]))
