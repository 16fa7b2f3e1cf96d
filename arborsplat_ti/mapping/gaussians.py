"""The Gaussian store: an active set on the device, optimized, and a dormant set in host memory.

Parameters are stored pre-activation (ARCHITECTURE): means (N, 3) [m], log_scales (N, 3),
quats (N, 4) wxyz unnormalized, opacity_logits (N,), sh_dc (N, 3), sh_rest (N, K, 3) with
K = (d+1)^2 - 1 for SH degree d, sem_logits (N, C) with C = 6.

Active/dormant split (paper Sec. III-B, after AgriGS-SLAM, fixed 0.1 m voxels): after each keyframe
arrives, `activate(points_world)` keeps active only the Gaussians whose mean shares a voxel with the
keyframe's stereo points; the others go dormant, and dormant ones in those voxels come back.
Voxel keys and the membership test come from kernels/voxel_hash.py. With a visible
space (`MapperConfig.activate_visible`, views.VisibleSpace) the Gaussians the keyframe sees, in
front of or at its observed surface or against its sky, are active too.

Nothing is lost, duplicated or altered by a move: each Gaussian carries a persistent id, its
parameters and its two Adam moments (exp_avg, exp_avg_sq) travel with it bit for bit, and the
Adam step counter stays with the optimizer: torch's Adam keeps one counter per parameter tensor,
not per row, so a Gaussian that comes back resumes its moments under the running counter (as
rows added by 3DGS densification join with zero moments under it).

The dormant set (dormant.DormantSet) is a list of blocks, one per 4 m ground cell, each with the
voxel-index bounding box of its means. A keyframe tests only blocks that can
hold what it takes back (a cell its points touch; for the visible-space test, a box in its frustum
not hidden everywhere behind its observed surface); a block with returning rows is rewritten
without them, others are not touched. So a swap costs memory and time in proportion to
what moves and what is near (no whole-set copies). With a spill folder, blocks beyond a RAM
budget live in files, so the host holds a bounded part of a long route's map.

The optimizer is torch's Adam with one parameter group per field. `step(visible)` leaves the rows
of Gaussians not visible in the current render unchanged (values and moments): gradients of hidden
rows are zero, and Adam's momentum would otherwise still move them, so this is what makes the
semantic logits change only while their Gaussian is active and visible (paper Sec. III-B).
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from kernels.voxel_hash import VoxelHashTable, pack_keys, voxel_indices, voxel_keys

from ..classes import NUM_CLASSES
from .dormant import DormantSet
from .rows import SIGMA_REACH, Rows, reach_m
from .sh import num_rest

if TYPE_CHECKING:
    from .views import VisibleSpace

DORMANT_FORMAT = 2   # checkpoint form of the dormant blocks: 2 = rows.PackedRows (1: a tensor per field)
FIELDS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest", "sem_logits")


def row_shapes(sh_degree: int, num_classes: int = NUM_CLASSES) -> dict[str, tuple[int, ...]]:
    """Per-Gaussian shape of each field."""
    return {"means": (3,), "log_scales": (3,), "quats": (4,), "opacity_logits": (), "sh_dc": (3,),
            "sh_rest": (num_rest(sh_degree), 3), "sem_logits": (num_classes,)}


@dataclass
class SwapStats:
    kept: int = 0            # active Gaussians that stay active
    deactivated: int = 0     # active -> dormant
    reactivated: int = 0     # dormant -> active
    blocks_tested: int = 0   # dormant blocks whose box met the keyframe's


@dataclass
class GaussianStore:
    device: torch.device
    sh_degree: int = 0
    num_classes: int = NUM_CLASSES
    lrs: dict[str, float] = field(default_factory=dict)  # trainable fields -> Adam lr
    adam_eps: float = 1e-15
    voxel_size_m: float = 0.1
    max_active: int = 3_600_000
    spill_dir: Path | None = None                # where dormant blocks past the RAM budget go
    dormant_ram_bytes: float = float("inf")      # in-RAM dormant rows before spilling

    def __post_init__(self):
        self.device = torch.device(self.device)
        self.shapes = row_shapes(self.sh_degree, self.num_classes)
        unknown = set(self.lrs) - set(FIELDS)
        if unknown:
            raise ValueError(f"learning rates for unknown fields {sorted(unknown)}")
        # Fields with zero columns (sh_rest at degree 0) are not optimized.
        self.trainable = tuple(n for n in FIELDS if n in self.lrs and int(np.prod(self.shapes[n])) > 0)
        empty = self._empty_rows(self.device)
        self.active: dict[str, torch.Tensor] = {}
        self.active_ids = empty.ids
        self._groups: dict[str, dict] = {}
        groups = []
        for name in FIELDS:
            data = empty.fields[name]
            if name in self.trainable:
                data = torch.nn.Parameter(data)
                groups.append({"params": [data], "lr": float(self.lrs[name]), "name": name})
            self.active[name] = data
        self.optimizer = torch.optim.Adam(groups, lr=0.0, eps=self.adam_eps) if groups else None
        if self.optimizer is not None:
            for g in self.optimizer.param_groups:
                self._groups[g["name"]] = g
                p = g["params"][0]
                self.optimizer.state[p] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                                           "exp_avg_sq": torch.zeros_like(p)}
        self.dormant = DormantSet(self.voxel_size_m, self.spill_dir, self.dormant_ram_bytes)
        self.next_id = 0

    # ------------------------------------------------------------------------------------------
    # Sizes
    # ------------------------------------------------------------------------------------------
    @property
    def n_active(self) -> int:
        return int(self.active_ids.shape[0])

    @property
    def n_dormant(self) -> int:
        return len(self.dormant)

    def __len__(self) -> int:
        return self.n_active + self.n_dormant

    def room(self) -> int:
        """How many Gaussians may still be added before the active cap."""
        return max(0, self.max_active - self.n_active)

    # ------------------------------------------------------------------------------------------
    # Row sets
    # ------------------------------------------------------------------------------------------
    def _empty_rows(self, device) -> Rows:
        fields = {n: torch.zeros((0, *self.shapes[n]), dtype=torch.float32, device=device) for n in FIELDS}
        return Rows(fields, {n: fields[n].clone() for n in self.trainable},
                    {n: fields[n].clone() for n in self.trainable},
                    torch.zeros((0,), dtype=torch.int64, device=device))

    def active_rows(self) -> Rows:
        """The active set (detached views of the parameters and moments)."""
        st = self.optimizer.state if self.optimizer is not None else {}
        fields = {n: self.active[n].detach() for n in FIELDS}
        return Rows(fields, {n: st[self.active[n]]["exp_avg"] for n in self.trainable},
                    {n: st[self.active[n]]["exp_avg_sq"] for n in self.trainable}, self.active_ids)

    def row_sets(self) -> Iterator[Rows]:
        """Every Gaussian on the host in sets: active first, then each dormant block (spilled
        ones read one at a time, so a whole map is never held twice)."""
        yield self.active_rows().to("cpu")
        yield from self.dormant.all_rows()

    def all_rows(self) -> Rows:
        """Every Gaussian on the host, active first, then dormant, in one copy (small maps, tests)."""
        return Rows.cat(list(self.row_sets()))

    def set_active(self, rows: Rows) -> None:
        """Replace the active set (parameters, moments and ids) by `rows` (moved to the device)."""
        rows = rows.to(self.device)
        for name in FIELDS:
            data = rows.fields[name].contiguous()
            if name in self.trainable:
                old = self.active[name]
                step = self.optimizer.state.pop(old)["step"]
                p = torch.nn.Parameter(data)
                self._groups[name]["params"][0] = p
                self.optimizer.state[p] = {"step": step, "exp_avg": rows.exp_avg[name].contiguous(),
                                           "exp_avg_sq": rows.exp_avg_sq[name].contiguous()}
                data = p
            self.active[name] = data
        self.active_ids = rows.ids.contiguous()

    def add(self, fields: dict[str, torch.Tensor]) -> torch.Tensor:
        """Append new Gaussians to the active set with zero moments; returns their ids.

        Raises if that would exceed the active cap (callers size additions with `room()`)."""
        n = fields["means"].shape[0]
        if n > self.room():
            raise ValueError(f"adding {n} Gaussians would exceed the active cap {self.max_active} "
                             f"({self.n_active} active)")
        missing = set(FIELDS) - set(fields)
        if missing:
            raise ValueError(f"new Gaussians lack fields {sorted(missing)}")
        for name in FIELDS:
            if tuple(fields[name].shape) != (n, *self.shapes[name]):
                raise ValueError(f"{name} must be {(n, *self.shapes[name])}, got {tuple(fields[name].shape)}")
        ids = torch.arange(self.next_id, self.next_id + n, dtype=torch.int64, device=self.device)
        self.next_id += n
        f = {k: v.to(self.device, torch.float32) for k, v in fields.items() if k in FIELDS}
        new = Rows(f, {k: torch.zeros_like(f[k]) for k in self.trainable},
                   {k: torch.zeros_like(f[k]) for k in self.trainable}, ids)
        self.set_active(Rows.cat([self.active_rows(), new]))
        return ids

    def keep_active(self, keep: torch.Tensor) -> None:
        """Drop active Gaussians where `keep` (n_active,) is False (pruning)."""
        self.set_active(self.active_rows().select(keep))

    def replace_active_rows(self, index: torch.Tensor, fields: dict[str, torch.Tensor]) -> None:
        """Overwrite some fields of active rows `index` in place and zero their moments (split)."""
        rows = self.active_rows()
        for name, values in fields.items():
            rows.fields[name] = rows.fields[name].clone()
            rows.fields[name][index] = values.to(rows.fields[name])
        for name in self.trainable:
            rows.exp_avg[name] = rows.exp_avg[name].clone()
            rows.exp_avg[name][index] = 0
            rows.exp_avg_sq[name] = rows.exp_avg_sq[name].clone()
            rows.exp_avg_sq[name][index] = 0
        self.set_active(rows)

    # ------------------------------------------------------------------------------------------
    # Active / dormant swap
    # ------------------------------------------------------------------------------------------
    def activate(self, points_world: torch.Tensor, visible: VisibleSpace | None = None) -> SwapStats:
        """Keep active exactly the Gaussians sharing a voxel with `points_world` (M, 3) or, when
        `visible` is given, seen by the keyframe (`VisibleSpace.contains`).

        Active ones outside those go dormant (one new host block), dormant ones inside come back
        (appended to the active set, in block order). The active cap does not limit this: it
        bounds growth (seeding and densification), as in the paper ("adds up to B while fewer
        than 3.6 M are active")."""
        vs = self.voxel_size_m
        pts = points_world.to(self.device, torch.float32)
        stats = SwapStats()
        pvox = voxel_indices(pts, vs)                                  # (M, 3) the points' voxels
        table = VoxelHashTable.from_keys(torch.unique(pack_keys(pvox)))
        rows = self.active_rows()
        akeys = voxel_keys(rows.fields["means"], vs)
        keep = table.contains(akeys)
        if visible is not None:
            keep |= visible.contains(rows.fields["means"], rows.reach_m())
        stats.kept = int(keep.sum())
        stats.deactivated = self.n_active - stats.kept
        # what a block must meet to hold returning rows: a cell the points touch (within their
        # box), the view (frustum and depth: `VisibleSpace.box_test` on the means' box widened by
        # the block's largest reach)
        regions = []
        if pts.shape[0]:
            regions.append(("points", self.dormant.near_voxels(pvox.cpu().numpy())))
        if visible is not None:
            seen = visible.box_test()

            def in_view(lo: np.ndarray, hi: np.ndarray, max_scale_m: np.ndarray) -> np.ndarray:
                reach = SIGMA_REACH * max_scale_m[:, None]
                return seen(lo * vs - reach, (hi + 1) * vs + reach)
            regions.append(("view", in_view))

        def returns(block_rows: list[Rows], block_keys: list[torch.Tensor], met: list[set[str]]) -> list[torch.Tensor]:
            # one membership test and one visibility test over the rows of every block met
            # (the rows are views into the blocks' packed matrices: joined first, so that the
            # tests run on contiguous tensors, and only those of the blocks each region met)
            sizes = torch.tensor([len(k) for k in block_keys])
            back = torch.zeros(int(sizes.sum()), dtype=torch.bool)
            by_points = torch.tensor(["points" in m for m in met])
            if by_points.any():
                keys = torch.cat([k for k, b in zip(block_keys, by_points) if b])
                back[torch.repeat_interleave(by_points, sizes)] = table.contains(keys)
            by_view = torch.tensor(["view" in m for m in met])
            if by_view.any():
                seen = [r for r, b in zip(block_rows, by_view) if b]
                means = torch.cat([r.fields["means"] for r in seen])
                reach = reach_m(torch.cat([r.fields["log_scales"] for r in seen]))
                back[torch.repeat_interleave(by_view, sizes)] |= visible.contains(means, reach).cpu()
            return list(torch.split(back, sizes.tolist()))

        returning, stats.blocks_tested = self.dormant.take_returning(regions, returns) if regions else ([], 0)
        stats.reactivated = sum(len(r) for r in returning)
        leaving = rows.select(~keep).to("cpu")
        leaving_keys = akeys[~keep].cpu()
        self.set_active(Rows.cat([rows.select(keep)] + [r.to(self.device) for r in returning]))
        self.dormant.add(leaving, leaving_keys)
        return stats

    # ------------------------------------------------------------------------------------------
    # Optimization
    # ------------------------------------------------------------------------------------------
    def zero_grad(self) -> None:
        if self.optimizer is not None:
            self.optimizer.zero_grad(set_to_none=True)

    def step(self, visible: torch.Tensor, fields: tuple[str, ...] | None = None) -> None:
        """One Adam step on the active set, leaving rows with visible == False untouched, and, when
        `fields` names some, every other field (its gradient is dropped, so Adam skips it, its
        moments and step counter included)."""
        if self.optimizer is None or self.n_active == 0:
            return
        if fields is not None:
            for name in self.trainable:
                if name not in fields:
                    self.active[name].grad = None
        hidden = torch.nonzero(~visible).squeeze(1)
        saved = {}
        if hidden.numel():
            for name in (n for n in self.trainable if self.active[n].grad is not None):
                p = self.active[name]
                st = self.optimizer.state[p]
                saved[name] = (p.data[hidden].clone(), st["exp_avg"][hidden].clone(),
                               st["exp_avg_sq"][hidden].clone())
        self.optimizer.step()
        for name, (val, m, v) in saved.items():
            p = self.active[name]
            st = self.optimizer.state[p]
            p.data[hidden] = val
            st["exp_avg"][hidden] = m
            st["exp_avg_sq"][hidden] = v

    def adam_steps(self) -> dict[str, int]:
        """Adam's step counter of each trainable field."""
        return {n: int(self.optimizer.state[self.active[n]]["step"]) for n in self.trainable}

    # ------------------------------------------------------------------------------------------
    # Checkpoint state
    # ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue: both sets, moments, ids, step counters (host tensors)."""
        return {
            "sh_degree": self.sh_degree, "num_classes": self.num_classes,
            "trainable": list(self.trainable), "next_id": self.next_id,
            "active": self.active_rows().to("cpu").to_dict(),
            "steps": {n: self.optimizer.state[self.active[n]]["step"].clone() for n in self.trainable},
            "blocks": self.dormant.state_dict(), "activations": self.dormant.activations,
            "dormant_format": DORMANT_FORMAT,
        }

    def load_state_dict(self, state: dict) -> None:
        if (state["sh_degree"], state["num_classes"], tuple(state["trainable"])) != (
                self.sh_degree, self.num_classes, self.trainable):
            raise ValueError("checkpoint store layout (SH degree, classes, trainable fields) differs "
                             "from this configuration")
        if state.get("dormant_format") != DORMANT_FORMAT:
            raise ValueError("checkpoint's dormant Gaussians are in an older format (written before they were "
                             "packed); remove the checkpoint to map again")
        self.set_active(Rows.from_dict(state["active"]))
        for n in self.trainable:
            self.optimizer.state[self.active[n]]["step"] = state["steps"][n].clone()
        self.dormant.load_state_dict(state["blocks"], state["activations"])
        self.next_id = int(state["next_id"])

    def load_rows(self, rows: Rows) -> None:
        """Make `rows` (e.g. read from a map PLY) the dormant set of an empty store, ids renumbered
        0..n-1; moments not stored in `rows` start at zero."""
        if len(self):
            raise ValueError("load_rows needs an empty store")
        n = len(rows)
        f = {k: rows.fields[k].to("cpu", torch.float32) for k in FIELDS}
        full = Rows(f, {k: rows.exp_avg.get(k, torch.zeros_like(f[k])) for k in self.trainable},
                    {k: rows.exp_avg_sq.get(k, torch.zeros_like(f[k])) for k in self.trainable},
                    torch.arange(n, dtype=torch.int64))
        self.next_id = n
        self.dormant.add(full, voxel_keys(f["means"], self.voxel_size_m).cpu())

    # ------------------------------------------------------------------------------------------
    # Memory accounting
    # ------------------------------------------------------------------------------------------
    def bytes_per_gaussian(self, densify_bytes: int = 0) -> dict[str, int]:
        """Bytes one Gaussian costs: active = parameters + gradients + two Adam moments + id +
        densification accumulators (`densify_bytes`, from the refiner); dormant = parameters +
        two moments + id + voxel key."""
        params = 4 * sum(int(np.prod(self.shapes[n])) for n in FIELDS)
        trained = 4 * sum(int(np.prod(self.shapes[n])) for n in self.trainable)
        return {"active": params + trained + 2 * trained + 8 + densify_bytes,
                "dormant": params + 2 * trained + 8 + 8}
