"""A set of Gaussians as host or device tensors: fields, Adam moments of the trainable fields and
persistent ids (row i of every tensor is one Gaussian)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

SIGMA_REACH = 3.5   # std devs beyond which alpha < 1/255 for any opacity <= 1: a Gaussian's footprint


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
        """(n,) [m] how far each Gaussian's footprint reaches from its mean (SIGMA_REACH x its
        largest std dev)."""
        return SIGMA_REACH * torch.exp(self.fields["log_scales"]).max(dim=1).values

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
