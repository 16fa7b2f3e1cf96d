"""Training-view scores, taken while mapping (paper Sec. IV-B).

Each training keyframe is scored right after its last optimisation step, before refinement, on
the render the mapper returns with its result (nothing is rendered again): PSNR (the mapper's)
and SSIM (and LPIPS, when its weights are here) of the colour render against the photometric
target (sky black) at the render size; the rendered labels go into one confusion matrix pooled
over keyframes at the label size against the ground-truth labels (nearest-resampled), ignore
excluded. Two more matrices say where the map's labels come from: its supervision (segmenter +
height prior) against ground truth, and the map against its supervision.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import torch

from ..mapping.losses import ssim
from ..mapping.mapper import KeyframeResult
from ..mapping.views import KeyframeView
from .perceptual import Lpips
from .semantic import ConfusionMatrix


@dataclass
class TrainingViewScore:
    """Training-view scores accumulated over keyframes; `state_dict` goes into the checkpoint."""

    window: torch.Tensor                       # SSIM window (the mapper's)
    lpips: Lpips | None = None
    confusion: ConfusionMatrix = field(default_factory=ConfusionMatrix)
    target_confusion: ConfusionMatrix = field(default_factory=ConfusionMatrix)  # supervision vs GT
    agreement: ConfusionMatrix = field(default_factory=ConfusionMatrix)  # map vs its supervision
    records: list[dict] = field(default_factory=list)   # per keyframe: the mapper's result
    extra: list[dict] = field(default_factory=list)     # per keyframe: SSIM, LPIPS, main-process seconds,
                                                        # its confusion counts (C, C + 1; zeros without GT)

    @torch.no_grad()
    def add(self, result: KeyframeResult, view: KeyframeView, main_s: float) -> float:
        """Score one mapped keyframe; returns its SSIM."""
        gt, target_labels = view.gt_labels, view.labels_np
        frame_confusion = ConfusionMatrix()           # this keyframe's share of `confusion` (frames.npz)
        if gt is not None and result.labels is not None:
            frame_confusion.update(gt, result.labels)
            self.confusion.counts += frame_confusion.counts
        if gt is not None and target_labels is not None:
            self.target_confusion.update(gt, target_labels)
        if target_labels is not None and result.labels is not None:
            self.agreement.update(target_labels, result.labels)
        self.records.append({
            "stamp_ns": result.stamp_ns, "steps": result.steps, "replayed": result.replayed, "psnr_db": round(result.psnr_db, 4),
            "seeded": result.seeded, "kept": result.swap.kept, "deactivated": result.swap.deactivated,
            "reactivated": result.swap.reactivated, "densified": result.refine.selected,
            "split": result.refine.split, "pruned": result.refine.pruned,
            "densified_per_class": result.refine.selected_per_class,
            "n_active_peak": result.n_active_peak, "n_active": result.n_active, "n_dormant": result.n_dormant,
            "loss_first": result.loss_first, "loss_last": result.loss_last, "weights": result.weights,
            "seconds": {k: round(v, 4) for k, v in result.seconds.items()}, "pairs": result.pairs,
        })
        s = float(ssim(result.render, view.image, self.window))
        lp = self.lpips(result.render, view.image) if self.lpips is not None else None
        self.extra.append({"ssim": round(s, 6), "lpips": None if lp is None else round(lp, 6),
                           "main_s": round(main_s, 4), "confusion": frame_confusion.counts.tolist()})
        return s

    @property
    def peak_active(self) -> int:
        return max([r["n_active_peak"] for r in self.records], default=0)

    def to_json(self) -> dict:
        """The run.json block `train_views`, which the evaluation reads."""
        return {"records": self.records, "extra": self.extra, "confusion": self.confusion.counts.tolist(),
                "target_confusion": self.target_confusion.counts.tolist()}

    def state_dict(self) -> dict:
        return {"confusion": torch.from_numpy(self.confusion.counts),
                "target_confusion": torch.from_numpy(self.target_confusion.counts),
                "agreement": torch.from_numpy(self.agreement.counts),
                "records": json.dumps(self.records), "extra": json.dumps(self.extra)}

    def load_state_dict(self, state: dict) -> None:
        for name in ("confusion", "target_confusion", "agreement"):
            getattr(self, name).counts = state[name].numpy().copy()
        self.records = json.loads(state["records"])
        self.extra = json.loads(state["extra"])
