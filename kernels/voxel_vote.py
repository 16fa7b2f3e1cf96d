"""Sparse voxel grid for the semantic point cloud (paper Sec. III-D, eq. 5): hashing and voting.

Taichi kernels and their thin wrappers:

- `VoxelHashTable`: open addressing (linear probing) from int64 voxel keys to dense slots
  0..n-1, held in torch tensors (two kernels: lookup and insert). Memory is proportional to the
  occupied voxels: the table keeps its load factor at or below 0.5 and doubles (rehash, one
  kernel launch) when an insertion would pass it; nothing depends on the bounding box of the
  mapped area.
- `accumulate_votes`: scatter-add of per-observation evidence ``w_i * p_i(c)`` (plus the point's
  offset inside its voxel and an observation count) into per-slot tensors, with atomics.

An insertion is a lookup kernel (read-only probing; a key is found before the first empty entry
of its probe sequence, as nothing is ever deleted) and an insert kernel for the keys not found.
Insertion is parallel without compare-and-swap: the keys of one launch are unique (the wrapper
deduplicates them with ``torch.unique``) and absent from the table, so a thread only has to
claim a free entry, and the one whose atomic increment of the entry's claim counter returns 0
owns it. New keys get their slots in key order, so the slot layout (and every output ordered by
slot) does not depend on thread timing.

Voxel keys pack the integer voxel coordinates ``floor(x / s)`` in 21 bits each (offset 2^20, so
keys are non-negative and -1 marks an empty table entry): ±104 km at 10 cm voxels.
"""
# No `from __future__ import annotations`: Taichi reads the kernels' annotations as objects.
import taichi as ti
import torch

from .runtime import ensure_taichi_for

EMPTY_KEY = -1
KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
_KEY_MASK = (1 << KEY_BITS) - 1
MAX_LOAD = 0.5

_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_i64_1 = ti.types.ndarray(dtype=ti.i64, ndim=1)
_f32_1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
_f32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------
def voxel_indices(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N, 3) world points [m] -> (N, 3) int64 voxel coordinates floor(x / voxel_size) (in float64)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    p = points.to(torch.float64)
    if not bool(torch.isfinite(p).all()):
        raise ValueError("points contain NaN or inf: they have no voxel")
    return torch.floor(p / voxel_size).to(torch.int64)


def pack_keys(ijk: torch.Tensor) -> torch.Tensor:
    """(N, 3) int64 voxel coordinates -> (N,) int64 keys; raises outside the ±2^20 range."""
    shifted = ijk + KEY_OFFSET
    if shifted.numel() and (int(shifted.min()) < 0 or int(shifted.max()) > _KEY_MASK):
        raise ValueError(f"voxel coordinates outside ±{KEY_OFFSET} cells: the point is too far "
                         "from the world origin for 21-bit keys")
    return (shifted[:, 0] << (2 * KEY_BITS)) | (shifted[:, 1] << KEY_BITS) | shifted[:, 2]


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    """(N,) int64 keys -> (N, 3) int64 voxel coordinates."""
    i = (keys >> (2 * KEY_BITS)) & _KEY_MASK
    j = (keys >> KEY_BITS) & _KEY_MASK
    k = keys & _KEY_MASK
    return torch.stack([i, j, k], dim=1) - KEY_OFFSET


def voxel_keys(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N, 3) world points -> (N,) int64 keys of their voxels."""
    return pack_keys(voxel_indices(points, voxel_size))


def voxel_centres(keys: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N,) int64 keys -> (N, 3) float64 voxel centres [m]."""
    return (unpack_keys(keys).to(torch.float64) + 0.5) * voxel_size


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------
@ti.func
def _hash(key, mask):
    """splitmix64 finaliser of the key, masked to the (power-of-two) table size."""
    x = ti.cast(key, ti.u64)
    x = (x ^ (x >> ti.u64(30))) * ti.u64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> ti.u64(27))) * ti.u64(0x94D049BB133111EB)
    x = x ^ (x >> ti.u64(31))
    return ti.cast(x & ti.cast(mask, ti.u64), ti.i64)


@ti.kernel
def _lookup_kernel(
    keys: _i64_1,          # (U,)
    table_keys: _i64_1,    # (cap,) EMPTY_KEY where free
    table_slot: _i32_1,    # (cap,)
    slots_out: _i32_1,     # (U,) slot of the key, -1 if absent
):
    mask = ti.cast(table_keys.shape[0] - 1, ti.i64)
    for i in range(keys.shape[0]):
        key = keys[i]
        h = _hash(key, mask)
        slot = -1
        while True:
            k = table_keys[h]
            if k == key:
                slot = table_slot[h]
                break
            if k == EMPTY_KEY:
                break
            h = (h + 1) & mask
        slots_out[i] = slot


@ti.kernel
def _insert_kernel(
    keys: _i64_1,          # (U,) unique keys, none of them in the table yet
    slots: _i32_1,         # (U,) their slots
    table_keys: _i64_1,    # (cap,) EMPTY_KEY where free
    table_claim: _i32_1,   # (cap,) 0 where free
    table_slot: _i32_1,    # (cap,)
    slot_keys: _i64_1,     # (>= max slot + 1,) key of each slot
):
    mask = ti.cast(table_keys.shape[0] - 1, ti.i64)
    for i in range(keys.shape[0]):
        key = keys[i]
        h = _hash(key, mask)
        done = False
        while not done:
            claimed = False
            if table_keys[h] == EMPTY_KEY:
                claimed = ti.atomic_add(table_claim[h], 1) == 0
            if claimed:
                table_slot[h] = slots[i]
                table_keys[h] = key
                slot_keys[slots[i]] = key
                done = True
            else:
                # Taken by a key of an earlier launch, or claimed by another thread of this one
                # (whose key differs from ours: the keys are unique).
                h = (h + 1) & mask


@ti.kernel
def _accumulate_kernel(
    slots: _i32_1,         # (M,) slot of each observation
    weights: _f32_1,       # (M,)
    probs: _f32_2,         # (M, C)
    offsets: _f32_2,       # (M, 3) position inside the voxel [m]
    evidence: _f32_2,      # (cap, C) += w * p
    offset_sum: _f32_2,    # (cap, 3) += offset
    counts: _i32_1,        # (cap,) += 1
):
    for i in range(slots.shape[0]):
        s = slots[i]
        w = weights[i]
        for c in range(probs.shape[1]):
            ti.atomic_add(evidence[s, c], w * probs[i, c])
        for d in ti.static(range(3)):
            ti.atomic_add(offset_sum[s, d], offsets[i, d])
        ti.atomic_add(counts[s], 1)


# --------------------------------------------------------------------------------------------
# Wrappers
# --------------------------------------------------------------------------------------------
def _next_pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


class VoxelHashTable:
    """int64 voxel keys -> dense int32 slots 0..n-1, in order of first insertion (within one
    insertion, in key order), so equal inputs give equal slots.

    All state is torch tensors on `device`; `nbytes` is the memory held, which grows with the
    number of keys (load factor <= 0.5 and power-of-two sizes: at most ~4x the minimum).
    """

    def __init__(self, device: torch.device | str = "cpu", initial_capacity: int = 1024):
        self.device = torch.device(device)
        ensure_taichi_for(self.device)
        self._n = 0
        self._alloc_table(_next_pow2(max(initial_capacity, 16)))
        self._slot_keys = torch.empty(max(initial_capacity // 2, 8), dtype=torch.int64, device=self.device)

    # -- state ------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of keys (= slots in use)."""
        return self._n

    @property
    def capacity(self) -> int:
        return int(self._table_keys.shape[0])

    @property
    def keys(self) -> torch.Tensor:
        """(n,) int64 key of each slot."""
        return self._slot_keys[: self._n]

    @property
    def nbytes(self) -> int:
        tensors = (self._table_keys, self._table_claim, self._table_slot, self._slot_keys)
        return sum(t.numel() * t.element_size() for t in tensors)

    def _alloc_table(self, capacity: int) -> None:
        self._table_keys = torch.full((capacity,), EMPTY_KEY, dtype=torch.int64, device=self.device)
        self._table_claim = torch.zeros(capacity, dtype=torch.int32, device=self.device)
        self._table_slot = torch.full((capacity,), -1, dtype=torch.int32, device=self.device)

    # -- operations -------------------------------------------------------------------------
    def lookup(self, keys: torch.Tensor) -> torch.Tensor:
        """(M,) int32 slots of `keys`, -1 where a key is not in the table."""
        keys = keys.to(device=self.device, dtype=torch.int64).contiguous()
        slots = torch.empty(keys.numel(), dtype=torch.int32, device=self.device)
        if keys.numel():
            _lookup_kernel(keys, self._table_keys, self._table_slot, slots)
        return slots

    def insert(self, keys: torch.Tensor) -> torch.Tensor:
        """Slots of `keys` ((M,) int64, duplicates allowed), inserting the new ones: (M,) int32.

        Keys new to the table get slots n_before..n_after-1 in key order (read `n` before to
        tell them)."""
        keys = keys.to(device=self.device, dtype=torch.int64)
        if keys.numel() == 0:
            return torch.empty(0, dtype=torch.int32, device=self.device)
        if int(keys.min()) < 0:
            raise ValueError("voxel keys must be non-negative (use pack_keys)")
        unique, inverse = torch.unique(keys, return_inverse=True)  # sorted
        slots = self.lookup(unique)
        new = slots < 0
        fresh = unique[new].contiguous()
        if fresh.numel():
            n0 = self._n
            self._reserve(n0 + fresh.numel())
            given = torch.arange(n0, n0 + fresh.numel(), dtype=torch.int32, device=self.device)
            _insert_kernel(fresh, given, self._table_keys, self._table_claim, self._table_slot, self._slot_keys)
            slots[new] = given
            self._n = n0 + fresh.numel()
        return slots[inverse]

    def _reserve(self, n_keys: int) -> None:
        """Room for `n_keys` keys: slot array and table (rehash into a larger one if needed)."""
        if n_keys > self._slot_keys.shape[0]:
            grown = torch.empty(_next_pow2(n_keys), dtype=torch.int64, device=self.device)
            grown[: self._n] = self._slot_keys[: self._n]
            self._slot_keys = grown
        if n_keys <= MAX_LOAD * self.capacity:
            return
        old_keys = self._slot_keys[: self._n].clone()
        self._alloc_table(_next_pow2(int(n_keys / MAX_LOAD) + 1))
        if self._n:
            slots = torch.arange(self._n, dtype=torch.int32, device=self.device)
            _insert_kernel(old_keys, slots, self._table_keys, self._table_claim, self._table_slot, self._slot_keys)


def accumulate_votes(
    evidence: torch.Tensor,
    offset_sum: torch.Tensor,
    counts: torch.Tensor,
    slots: torch.Tensor,
    weights: torch.Tensor,
    probs: torch.Tensor,
    offsets: torch.Tensor,
) -> None:
    """evidence[slots[i]] += weights[i] * probs[i]; offset_sum[slots[i]] += offsets[i]; counts += 1.

    evidence (cap, C) float32, offset_sum (cap, 3) float32, counts (cap,) int32 are updated in
    place; slots (M,) int32 < cap, weights (M,) float32, probs (M, C) float32, offsets (M, 3)
    float32 (the observation's position relative to its voxel's corner). One kernel launch."""
    m = slots.shape[0]
    if m == 0:
        return
    if probs.shape != (m, evidence.shape[1]) or offsets.shape != (m, 3) or weights.shape != (m,):
        raise ValueError(f"observation shapes disagree: slots {tuple(slots.shape)}, weights "
                         f"{tuple(weights.shape)}, probs {tuple(probs.shape)}, offsets {tuple(offsets.shape)}")
    for name, t, dt in (("evidence", evidence, torch.float32), ("offset_sum", offset_sum, torch.float32),
                        ("counts", counts, torch.int32)):
        if t.dtype != dt or not t.is_contiguous():
            raise ValueError(f"{name} must be a contiguous {dt} tensor")
    ensure_taichi_for(evidence.device)
    dev = evidence.device
    _accumulate_kernel(
        slots.to(device=dev, dtype=torch.int32).contiguous(),
        weights.to(device=dev, dtype=torch.float32).contiguous(),
        probs.to(device=dev, dtype=torch.float32).contiguous(),
        offsets.to(device=dev, dtype=torch.float32).contiguous(),
        evidence, offset_sum, counts,
    )
