"""Voxel hashing for the active/dormant split of the Gaussian map (paper Sec. III-B, fixed 0.1 m voxels).

Two Taichi kernels and their wrappers:

- `voxel_keys(points, voxel_size)`: one int64 key per point, ``floor(p / voxel_size)`` per axis,
  offset by 2**20 and packed 21 bits per axis (x in the high bits). Keys are >= 0 and identify a
  voxel uniquely within +-2**20 voxels of the origin (+-104.8 km at 0.1 m).
- `VoxelTable(keys)`: an open-addressing hash set (linear probing, load factor <= 1/2) of voxel keys
  in a torch int64 tensor, built in parallel; ``table.contains(query_keys)`` is the membership test
  "which of these keys' voxels are in the set".

The floor is taken in float64 of ``p * (1 / voxel_size)`` (a multiplication, which fast-math leaves
exact), so a numpy reference ``np.floor(p.astype(np.float64) * (1.0 / voxel_size))`` gives the same
keys bit for bit.

Parallel insertion without compare-and-swap, in rounds of two kernels. Claim: every pending key
looks at its current slot; if the slot is empty it claims it with ``atomic_max`` on a separate claim
array (so among keys racing for the same empty slot the largest wins). Commit: the winner writes
its key into the table and is placed; every other claimant, and every key whose slot was already
taken, moves to the next slot. The table changes only in commit kernels, so what a claim sees does
not depend on thread timing: the layout depends only on the set of keys, deterministically. Slots
never become empty again, so every slot between a key's home and its final slot is occupied, which
is what a linear-probing lookup needs. Equal keys move in lockstep and land in the same slot:
duplicates collapse.
"""
import taichi as ti
import torch

from .runtime import ensure_taichi_for

KEY_BITS = 21
"""Bits per axis in a packed voxel key."""

KEY_OFFSET = 1 << (KEY_BITS - 1)
"""Added to the signed voxel index of each axis so that it is stored non-negative."""

EMPTY = -1
"""An unused hash-table slot (every packed key is >= 0)."""

_f32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
_i64_1 = ti.types.ndarray(dtype=ti.i64, ndim=1)
_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_u8_1 = ti.types.ndarray(dtype=ti.u8, ndim=1)


@ti.func
def _mix(key: ti.i64) -> ti.i64:
    """64-bit finaliser (xor-shift-multiply) spreading packed keys over the table."""
    x = ti.cast(key, ti.u64)
    x ^= x >> ti.u64(33)
    x *= ti.u64(0x62A9D9ED799705F5)
    x ^= x >> ti.u64(28)
    x *= ti.u64(0x5851F42D4C957F2D)
    x ^= x >> ti.u64(32)
    return ti.cast(x >> ti.u64(1), ti.i64)  # non-negative


@ti.kernel
def _keys_kernel(points: _f32_2, inv_voxel: ti.f64, keys: _i64_1):
    for i in range(points.shape[0]):
        packed = ti.i64(0)
        for a in ti.static(range(3)):
            idx = ti.cast(ti.floor(ti.cast(points[i, a], ti.f64) * inv_voxel), ti.i64) + KEY_OFFSET
            packed = (packed << KEY_BITS) | idx
        keys[i] = packed


@ti.kernel
def _claim_round(keys: _i64_1, slots: _i64_1, pending: _u8_1, table: _i64_1, claim: _i64_1):
    for i in range(keys.shape[0]):
        if pending[i] != 0:
            s = slots[i]
            if table[s] == EMPTY:
                ti.atomic_max(claim[s], keys[i])


@ti.kernel
def _commit_round(keys: _i64_1, slots: _i64_1, pending: _u8_1, table: _i64_1, claim: _i64_1,
                  mask: ti.i64, n_pending: _i32_1):
    for i in range(keys.shape[0]):
        if pending[i] != 0:
            s = slots[i]
            if claim[s] == keys[i]:
                table[s] = keys[i]      # won the slot (equal keys all write the same value)
                pending[i] = ti.u8(0)
            else:
                slots[i] = (s + 1) & mask  # lost the race, or the slot was taken: probe the next
                ti.atomic_add(n_pending[0], 1)


@ti.kernel
def _home_slots(keys: _i64_1, slots: _i64_1, mask: ti.i64):
    for i in range(keys.shape[0]):
        slots[i] = _mix(keys[i]) & mask


@ti.kernel
def _lookup_kernel(queries: _i64_1, table: _i64_1, mask: ti.i64, found: _u8_1):
    for i in range(queries.shape[0]):
        key = queries[i]
        s = _mix(key) & mask
        hit = 0
        while True:
            v = table[s]
            if v == key:
                hit = 1
                break
            if v == EMPTY:
                break
            s = (s + 1) & mask
        found[i] = ti.u8(hit)


def voxel_keys(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N, 3) float32 points [m] -> (N,) int64 packed voxel keys (same device).

    Raises ValueError for points outside the packable range (+-2**20 voxels from the origin)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    pts = points.detach().to(torch.float32).contiguous()
    n = pts.shape[0]
    keys = torch.empty((n,), dtype=torch.int64, device=pts.device)
    if n == 0:
        return keys
    limit = (KEY_OFFSET - 1) * voxel_size
    if not bool(torch.isfinite(pts).all()) or float(pts.abs().max()) >= limit:
        raise ValueError(f"points must be finite and within +-{limit:.1f} m of the origin for "
                         f"{voxel_size} m voxel keys")
    ensure_taichi_for(pts.device)
    _keys_kernel(pts, 1.0 / float(voxel_size), keys)
    return keys


class VoxelTable:
    """Hash set of voxel keys (torch int64 tensor, open addressing, linear probing)."""

    def __init__(self, keys: torch.Tensor):
        if keys.dtype != torch.int64 or keys.ndim != 1:
            raise ValueError(f"keys must be a 1-D int64 tensor, got {keys.dtype} {tuple(keys.shape)}")
        if keys.numel() and int(keys.min()) < 0:
            raise ValueError("voxel keys must be non-negative (see voxel_keys)")
        self.device = keys.device
        capacity = 16
        while capacity < 2 * keys.numel():
            capacity *= 2
        self.mask = capacity - 1
        self.table = torch.full((capacity,), EMPTY, dtype=torch.int64, device=self.device)
        self.rounds = 0
        n = keys.numel()
        if n == 0:
            return
        ensure_taichi_for(self.device)
        keys = keys.contiguous()
        slots = torch.empty((n,), dtype=torch.int64, device=self.device)
        _home_slots(keys, slots, self.mask)
        claim = torch.full((capacity,), EMPTY, dtype=torch.int64, device=self.device)
        pending = torch.ones((n,), dtype=torch.uint8, device=self.device)
        n_pending = torch.zeros((1,), dtype=torch.int32, device=self.device)
        while True:
            _claim_round(keys, slots, pending, self.table, claim)
            n_pending.zero_()
            _commit_round(keys, slots, pending, self.table, claim, self.mask, n_pending)
            self.rounds += 1
            if int(n_pending.item()) == 0:
                break
            if self.rounds > capacity:
                raise RuntimeError("voxel hash insertion did not terminate (table full?)")

    @property
    def capacity(self) -> int:
        return self.mask + 1

    def __len__(self) -> int:
        """Number of distinct keys stored."""
        return int((self.table != EMPTY).sum())

    def contains(self, queries: torch.Tensor) -> torch.Tensor:
        """(M,) int64 keys -> (M,) bool: whether each key's voxel is in the set (on the table's device).

        Queries on another device (e.g. the dormant set's host keys while the table lives on the
        GPU) are tested in chunks moved to the table's device, and the answer is returned on the
        queries' device."""
        if queries.dtype != torch.int64 or queries.ndim != 1:
            raise ValueError(f"queries must be a 1-D int64 tensor, got {queries.dtype} {tuple(queries.shape)}")
        out = torch.zeros((queries.numel(),), dtype=torch.bool, device=queries.device)
        if queries.numel() == 0:
            return out
        ensure_taichi_for(self.device)
        chunk = queries.numel() if queries.device == self.device else 1 << 24
        for start in range(0, queries.numel(), chunk):
            q = queries[start:start + chunk].to(self.device).contiguous()
            found = torch.empty((q.numel(),), dtype=torch.uint8, device=self.device)
            _lookup_kernel(q, self.table, self.mask, found)
            out[start:start + chunk] = found.bool().to(queries.device)
        return out
