"""A set of Gaussians as host or device tensors: fields, Adam moments of the trainable fields and
persistent ids (row i of every tensor is one Gaussian); `PackedRows`, the same in two matrices
(the dormant set's form)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

SIGMA_REACH = 3.5   # std devs beyond which alpha < 1/255 for any opacity <= 1: a Gaussian's footprint


def reach_m(log_scales: torch.Tensor) -> torch.Tensor:
    """(n, 3) log std devs -> (n,) [m] how far each footprint reaches from its mean (SIGMA_REACH x
    the largest std dev)."""
    return SIGMA_REACH * torch.exp(log_scales).max(dim=1).values


@dataclass
class Rows:
    """A set of Gaussians: fields, Adam moments of the trainable fields, persistent ids."""

    fields: dict[str, torch.Tensor]
    exp_avg: dict[str, torch.Tensor]
    exp_avg_sq: dict[str, torch.Tensor]
    ids: torch.Tensor                      # (n,) int64

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def reach_m(self) -> torch.Tensor:
        """(n,) [m] how far each Gaussian's footprint reaches from its mean (`reach_m`)."""
        return reach_m(self.fields["log_scales"])

    def select(self, index: torch.Tensor) -> "Rows":
        """Rows at a bool mask or an index tensor. A mask becomes indices once: a bool mask indexes
        each of the ~20 tensors by finding its True rows again (2.5x the time on the CPU)."""
        if index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        pick = lambda v: v.index_select(0, index)       # noqa: E731
        return Rows({k: pick(v) for k, v in self.fields.items()}, {k: pick(v) for k, v in self.exp_avg.items()},
                    {k: pick(v) for k, v in self.exp_avg_sq.items()}, pick(self.ids))

    def to(self, device) -> "Rows":
        return Rows({k: v.to(device) for k, v in self.fields.items()},
                    {k: v.to(device) for k, v in self.exp_avg.items()},
                    {k: v.to(device) for k, v in self.exp_avg_sq.items()}, self.ids.to(device))

    @staticmethod
    def cat(parts: list["Rows"]) -> "Rows":
        first = parts[0]
        return Rows({k: torch.cat([p.fields[k] for p in parts]) for k in first.fields},
                    {k: torch.cat([p.exp_avg[k] for p in parts]) for k in first.exp_avg},
                    {k: torch.cat([p.exp_avg_sq[k] for p in parts]) for k in first.exp_avg_sq},
                    torch.cat([p.ids for p in parts]))

    def to_dict(self) -> dict:
        """Plain tensors and dicts (for torch.save with weights_only loading)."""
        return {"fields": self.fields, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "ids": self.ids}

    @staticmethod
    def from_dict(d: dict) -> "Rows":
        return Rows(dict(d["fields"]), dict(d["exp_avg"]), dict(d["exp_avg_sq"]), d["ids"])


GROUPS = ("fields", "exp_avg", "exp_avg_sq")
Layout = tuple[tuple[str, str, tuple[int, ...]], ...]   # (group in GROUPS, name, per-row shape), column order


@dataclass
class PackedRows:
    """Rows and their voxel keys as two matrices, the dormant set's form: selecting, joining,
    saving and loading a block is one operation on each matrix instead of one per field and
    moment (~20 tensors, whose per-tensor cost made reading a block back 15 ms on the CPU).

    values (n, C) float32: the fields, then the trainable fields' exp_avg, then their exp_avg_sq,
    each flattened per row, in `layout` order; index (n, 2) int64: persistent id, voxel key."""

    values: torch.Tensor
    index: torch.Tensor
    layout: Layout

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @staticmethod
    def pack(rows: Rows, keys: torch.Tensor) -> "PackedRows":
        """Rows with the (n,) int64 voxel keys of their means."""
        groups = [(g, getattr(rows, g)) for g in GROUPS]
        layout = tuple((g, name, tuple(t.shape[1:])) for g, d in groups for name, t in d.items())
        n = len(rows)
        values = torch.cat([t.reshape(n, -1).to(torch.float32) for _, d in groups for t in d.values()], dim=1)
        return PackedRows(values, torch.stack([rows.ids, keys.to(rows.ids)], dim=1), layout)

    @property
    def keys(self) -> torch.Tensor:
        return self.index[:, 1]

    def unpack(self) -> Rows:
        """The rows as views into the matrices (no copy)."""
        n, col = len(self), 0
        out: dict[str, dict[str, torch.Tensor]] = {g: {} for g in GROUPS}
        for group, name, shape in self.layout:
            width = math.prod(shape)
            out[group][name] = self.values[:, col:col + width].reshape(n, *shape)
            col += width
        return Rows(out["fields"], out["exp_avg"], out["exp_avg_sq"], self.index[:, 0])

    def select(self, index: torch.Tensor) -> "PackedRows":
        """Rows at a bool mask or an index tensor."""
        if index.dtype == torch.bool:
            index = torch.nonzero(index).squeeze(1)
        return PackedRows(self.values.index_select(0, index), self.index.index_select(0, index), self.layout)

    @staticmethod
    def cat(parts: list["PackedRows"]) -> "PackedRows":
        if any(p.layout != parts[0].layout for p in parts):
            raise ValueError("packed rows of different layouts cannot be joined")
        return PackedRows(torch.cat([p.values for p in parts]), torch.cat([p.index for p in parts]), parts[0].layout)

    def nbytes(self) -> int:
        return self.values.numel() * self.values.element_size() + self.index.numel() * self.index.element_size()

    def to_dict(self) -> dict:
        """Two tensors and the layout in lists (for torch.save with weights_only loading)."""
        return {"values": self.values, "index": self.index,
                "layout": [[g, name, list(shape)] for g, name, shape in self.layout]}

    @staticmethod
    def from_dict(d: dict) -> "PackedRows":
        return PackedRows(d["values"], d["index"], tuple((g, name, tuple(shape)) for g, name, shape in d["layout"]))
