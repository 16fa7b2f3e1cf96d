"""The dormant set: Gaussians out of the optimizer, in blocks kept in host RAM up to a budget and
spilled to files beyond it, so a long route's map does not grow the process.

A block is the dormant Gaussians (rows, Adam moments, ids) whose means lie in one `BLOCK_M` x
`BLOCK_M` ground-plane cell of the voxel grid, with the 0.1 m voxel keys of their means, packed
in two matrices (`rows.PackedRows`), the voxel-index box of the means and the largest scale [m].
The box and the scale stay in RAM for every block (about 100 B a block); the rows of a spilled
block live in SPILL_DIR/<token>-<n>.pt (torch.save, tensors only) and are read back only when a
keyframe or a rendered view meets its box. Blocks are cells, not whole deactivations, because a
deactivation spans a keyframe's view (20 m), so a block of one met every later keyframe in the
neighbouring alleys and was tested row by row at each (a 250 m serpentine's keyframes grew from
2.2 to 6 s); a keyframe's `Region`s (the cells its points touch, its frustum and depth) now pass
only the blocks that can hold what it takes back. Past `ram_budget_bytes` of in-RAM rows, the
blocks a keyframe met longest ago are spilled first, so the region around the robot stays in
RAM: a spilled block a keyframe meets is read back into RAM once and stays there while it is
among the recently met. The blocks the latest keyframe met or made are never spilled, so the
budget may be exceeded by that keyframe's working set (what its view meets, bounded by the
view, not the route): where the budget was smaller than the working set, the blocks met longest
ago were the very ones the next keyframe met again, and a 500 m route read back and rewrote
150-370 MB a keyframe.

Files are immutable, and with a spill folder every block gets one, once: a checkpoint writes the
files of blocks that have none yet and then names files only (so a checkpoint costs the active
set and the blocks new since the last one, not the whole map), and spilling a block that has its
file only drops its rows from RAM. A block that loses returning rows is replaced by a new block
and its file becomes garbage, deleted only by `commit()`, which the run calls after a checkpoint
is on disk (a crash before that resumes from the old checkpoint, whose files are all still
there). File names carry a token drawn per process, so a new run never overwrites a file an
older checkpoint in the same folder names. A resumed run starts with every block on disk.

Spilling changes no value: rows go through torch.save in float32 and come back bit for bit, and
blocks keep their order, so a run with everything spilled maps exactly what an in-RAM run maps.
"""
from __future__ import annotations

import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kernels.voxel_hash import voxel_indices

from ..data.formats import DatasetError, atomic_writer
from .rows import PackedRows, Rows

BLOCK_M = 4.0        # ground-plane cell of a block [m]: a few per keyframe view, ~1000 on a 500 m route

# (name, may_hold): may_hold(lo, hi, max_scale_m) says for blocks whose means' voxel-index boxes
# are [lo, hi] (B, 3) each (both ends inclusive) and whose rows' largest std devs are max_scale_m
# (B,) [m] whether each can hold rows the keyframe takes back, (B,) bool;
# False must be certain. One call for all blocks: a long route has ten thousand
Region = tuple[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]]


def cell_keys(cells):
    """(n, 2) int64 ground cells (numpy or torch) -> (n,) int64 keys that sort as the cells do,
    x first (|y| < 2^31)."""
    return cells[:, 0] * (1 << 32) + cells[:, 1]


@dataclass
class DormantBlock:
    n: int
    lo: np.ndarray                 # (3,) int64 voxel index no larger than any mean's (a bound: rows
                                   # that left the block may have set it, which only costs a test)
    hi: np.ndarray                 # (3,) int64 no smaller than any mean's
    max_scale_m: float             # at least the largest exp(log_scale) of any row: how far one reaches beyond the box
    rows: PackedRows | None        # rows and voxel keys of the means (fixed while dormant) in RAM,
                                   # or None when spilled
    file: str | None = None        # its file in the spill folder, once written
    last_met: int = 0              # activation count when a keyframe last met or made the block

    def nbytes(self) -> int:
        """Host bytes of the rows and keys (0 when spilled)."""
        return 0 if self.rows is None else self.rows.nbytes()


class DormantSet:
    def __init__(self, voxel_size_m: float, spill_dir: Path | None = None, ram_budget_bytes: float = float("inf")):
        self.voxel_size_m = float(voxel_size_m)
        self.spill_dir = Path(spill_dir) if spill_dir is not None else None
        self.ram_budget_bytes = float(ram_budget_bytes) if spill_dir is not None else float("inf")
        self.blocks: list[DormantBlock] = []
        self.activations = 0
        self._token = secrets.token_hex(4)
        self.ram_bytes_peak = 0      # the most in-RAM rows held at once in this process (working sets included)
        self.io = {"files_read": 0, "bytes_read": 0, "files_written": 0, "bytes_written": 0}   # in this process

    def __len__(self) -> int:
        return sum(b.n for b in self.blocks)

    def ram_bytes(self) -> int:
        return sum(b.nbytes() for b in self.blocks)

    def disk_bytes(self) -> int:
        return sum((self.spill_dir / b.file).stat().st_size for b in self.blocks if b.file is not None)

    def summary(self) -> dict:
        """Where the dormant Gaussians are (run.json `dormant`)."""
        n_ram = sum(b.n for b in self.blocks if b.rows is not None)
        return {"blocks": len(self.blocks), "gaussians": len(self), "in_ram": n_ram, "ram_bytes": self.ram_bytes(),
                "ram_bytes_peak": self.ram_bytes_peak, "io": dict(self.io), "on_disk_only": len(self) - n_ram,
                "disk_bytes": self.disk_bytes(),
                "ram_budget_bytes": None if self.ram_budget_bytes == float("inf") else self.ram_budget_bytes}

    # ------------------------------------------------------------------------------------------
    @property
    def cell_voxels(self) -> int:
        """Voxels along a block's cell."""
        return max(1, int(round(BLOCK_M / self.voxel_size_m)))

    def add(self, rows: Rows, keys: torch.Tensor) -> None:
        """Host rows (with their voxel keys) into the block of the BLOCK_M cell each mean falls in:
        appended to the cell's block (a new block replacing it, read back first if spilled), or a
        new block for a cell without one; spills old blocks past the budget. One block per cell
        keeps the blocks as many as the cells the map covers, not cells x deactivations (whose
        small files made every checkpoint and read-back a thousand torch.save / load calls)."""
        if not len(rows):
            return
        cv = self.cell_voxels
        vox = voxel_indices(rows.fields["means"], self.voxel_size_m)
        cells = torch.div(vox[:, :2], cv, rounding_mode="floor")
        _, cell_of = torch.unique(cell_keys(cells), return_inverse=True)     # cells in (x, y) order
        at = {self._cell(b): k for k, b in enumerate(self.blocks)}
        at.pop(None, None)
        packed = PackedRows.pack(rows, keys)
        groups = torch.split(torch.argsort(cell_of, stable=True), torch.bincount(cell_of).tolist())
        for index in groups:
            cell = tuple(cells[index[0]].tolist())
            block = self._block(packed.select(index), vox[index])
            if cell in at:
                self.blocks[at[cell]] = self._joined(self.blocks[at[cell]], block)
            else:
                at[cell] = len(self.blocks)
                self.blocks.append(block)
        self._spill_past_budget()

    def near_voxels(self, voxels: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """The `Region` predicate of (P, 3) int voxel indices (a keyframe's points): blocks in
        their box and in a cell one of them falls in (a block spanning several cells, from a
        checkpoint of before blocks were cells, is asked about each of its cells)."""
        cv = self.cell_voxels
        v_lo, v_hi = voxels.min(axis=0), voxels.max(axis=0)
        cells = np.floor_divide(voxels[:, :2].astype(np.int64), cv)
        _, first = np.unique(cell_keys(cells), return_index=True)
        cells = cells[first]                                                              # (C, 2)

        def near(lo: np.ndarray, hi: np.ndarray, _max_scale_m: np.ndarray) -> np.ndarray:   # means only
            out = (hi >= v_lo).all(axis=1) & (lo <= v_hi).all(axis=1)
            c_lo, c_hi = np.floor_divide(lo[:, :2], cv), np.floor_divide(hi[:, :2], cv)
            one = out & (c_lo == c_hi).all(axis=1)
            out[one] = np.isin(cell_keys(c_lo[one].astype(np.int64)), cell_keys(cells))
            for k in np.flatnonzero(out & ~one):
                out[k] = bool(((cells >= c_lo[k]) & (cells <= c_hi[k])).all(axis=1).any())
            return out
        return near

    def _cell(self, b: DormantBlock) -> tuple[int, int] | None:
        """The BLOCK_M cell (x, y) of a block; None for one spanning several (from a checkpoint
        of before blocks were cells: it is never appended to)."""
        cv = self.cell_voxels
        c_lo, c_hi = (int(b.lo[0]) // cv, int(b.lo[1]) // cv), (int(b.hi[0]) // cv, int(b.hi[1]) // cv)
        return c_lo if c_lo == c_hi else None

    def take_returning(self, regions: list[Region],
                       returns: Callable[[list[Rows], list[torch.Tensor], list[set[str]]], list[torch.Tensor]]
                       ) -> tuple[list[Rows], int]:
        """Remove the rows coming back to the optimizer: for the blocks that one of `regions` may
        hold, `returns(rows, keys, names of the regions met)` (one list entry per block, all in
        one call, so that its tests run once over all of them) gives an (n,) bool mask of each
        block's returning rows. Returns (the returning rows in block order, the number of blocks
        tested)."""
        self.activations += 1
        lo = np.array([b.lo for b in self.blocks]).reshape(-1, 3)
        hi = np.array([b.hi for b in self.blocks]).reshape(-1, 3)
        max_scale_m = np.array([b.max_scale_m for b in self.blocks], np.float64)
        held = [(name, may_hold(lo, hi, max_scale_m)) for name, may_hold in regions]
        met = [{name for name, mask in held if mask[k]} for k in range(len(self.blocks))]
        tested = [b for b, m in zip(self.blocks, met) if m]
        # a block a keyframe meets stays in RAM (read from its file once, not at every keyframe
        # that meets it); the budget spills the blocks met longest ago, and a block that keeps
        # its file is spilled again for free
        for b in tested:
            b.rows = self._rows_of(b)
        backs = iter(returns([b.rows.unpack() for b in tested], [b.rows.keys for b in tested], [m for m in met if m])
                     if tested else [])
        returning, kept = [], []
        for b, m in zip(self.blocks, met):
            back = next(backs) if m else None
            if back is None or not back.any():
                if m:
                    b.last_met = self.activations
                kept.append(b)
                continue
            returning.append(b.rows.select(back).unpack())
            if not back.all():                   # the rest: a new block in RAM (it is near the robot),
                rest = ~back                       # within the old one's box
                kept.append(DormantBlock(int(rest.sum()), b.lo, b.hi, b.max_scale_m, b.rows.select(rest),
                                         last_met=self.activations))
        self.blocks = kept
        self._spill_past_budget()
        return returning, len(tested)

    def rows_near(self, lo_m: np.ndarray, hi_m: np.ndarray, reach_per_scale: float) -> Iterator[Rows]:
        """Rows of every block that may reach into the world box [lo_m, hi_m] (3,) [m]: its means'
        box widened by `reach_per_scale` x its largest scale. Spilled blocks are read, not kept."""
        vs = self.voxel_size_m
        for b in self.blocks:
            reach = reach_per_scale * b.max_scale_m
            if (b.hi * vs + vs + reach >= lo_m).all() and (b.lo * vs - reach <= hi_m).all():
                yield self._rows_of(b).unpack()

    def all_rows(self) -> Iterator[Rows]:
        """Every block's rows in block order (spilled ones read one at a time)."""
        for b in self.blocks:
            yield self._rows_of(b).unpack()

    # ------------------------------------------------------------------------------------------
    def _block(self, rows: PackedRows, vox: torch.Tensor) -> DormantBlock:
        """A new block in RAM of `rows` and their (n, 3) voxel indices."""
        scale = float(torch.exp(rows.unpack().fields["log_scales"].max()))
        return DormantBlock(len(rows), vox.min(0).values.numpy(), vox.max(0).values.numpy(), scale, rows,
                            last_met=self.activations)

    def _joined(self, a: DormantBlock, b: DormantBlock) -> DormantBlock:
        """A new block in RAM of a's rows (read back if spilled) then b's, within the union of
        their boxes (no pass over a's rows to box them again)."""
        return DormantBlock(a.n + b.n, np.minimum(a.lo, b.lo), np.maximum(a.hi, b.hi), max(a.max_scale_m, b.max_scale_m),
                            PackedRows.cat([self._rows_of(a), self._rows_of(b)]), last_met=self.activations)

    def _rows_of(self, b: DormantBlock) -> PackedRows:
        if b.rows is not None:
            return b.rows
        path = self.spill_dir / b.file
        try:
            rows = PackedRows.from_dict(torch.load(path, weights_only=True))
        except (OSError, RuntimeError, EOFError, KeyError) as exc:
            raise DatasetError(path, f"spilled dormant Gaussians unreadable ({exc!r})") from exc
        self.io["files_read"] += 1
        self.io["bytes_read"] += rows.nbytes()
        return rows

    def _spill_past_budget(self) -> None:
        """Spill the in-RAM blocks met longest ago until the rows in RAM fit the budget, except
        those the latest keyframe met or made (see the module's docstring)."""
        ram = self.ram_bytes()
        self.ram_bytes_peak = max(self.ram_bytes_peak, ram)     # before spilling: what was held at once
        excess = ram - self.ram_budget_bytes
        if excess <= 0:
            return
        latest = self.activations if self.activations > 0 else None     # none before the first keyframe
        for b in sorted((b for b in self.blocks if b.rows is not None and b.last_met != latest),
                        key=lambda b: b.last_met):
            if excess <= 0:
                break
            excess -= b.nbytes()
            self._spill(b)

    def _spill(self, b: DormantBlock) -> None:
        self._write(b)
        b.rows = None

    def _write(self, b: DormantBlock) -> None:
        """Give an in-RAM block its file (once; the rows stay in RAM)."""
        if b.file is not None:
            return
        name = f"{self._token}-{self.io['files_written']:07d}.pt"
        with atomic_writer(self.spill_dir / name) as f:
            torch.save(b.rows.to_dict(), f)
        b.file = name
        self.io["files_written"] += 1
        self.io["bytes_written"] += b.rows.nbytes()

    # ------------------------------------------------------------------------------------------
    def commit(self) -> None:
        """Delete spill files no block holds (call once a checkpoint naming the blocks is on disk)."""
        if self.spill_dir is None or not self.spill_dir.is_dir():
            return
        held = {b.file for b in self.blocks if b.file is not None}
        for path in self.spill_dir.glob("*.pt"):
            if path.name not in held:
                path.unlink(missing_ok=True)

    def state_dict(self) -> list[dict]:
        """With a spill folder every block by its file name (written now where missing; the files
        must stay: see commit), else every block as tensors."""
        out = []
        for b in self.blocks:
            d = {"n": b.n, "lo": torch.from_numpy(b.lo), "hi": torch.from_numpy(b.hi),
                 "max_scale_m": b.max_scale_m, "last_met": b.last_met}
            if self.spill_dir is not None:
                self._write(b)
                d["file"] = b.file
            else:
                d["rows"] = b.rows.to_dict()
            out.append(d)
        return out

    def load_state_dict(self, blocks: list[dict], activations: int) -> None:
        self.blocks, self.activations = [], int(activations)
        for d in blocks:
            rows = None
            if "file" in d:
                if self.spill_dir is None or not (self.spill_dir / d["file"]).is_file():
                    where = self.spill_dir / d["file"] if self.spill_dir is not None else Path(d["file"])
                    raise DatasetError(where, "spilled dormant Gaussians the checkpoint names are missing; "
                                              "the run cannot be resumed")
            else:
                rows = PackedRows.from_dict(d["rows"])
            self.blocks.append(DormantBlock(int(d["n"]), d["lo"].numpy(), d["hi"].numpy(), float(d["max_scale_m"]),
                                            rows, d.get("file"), int(d["last_met"])))
