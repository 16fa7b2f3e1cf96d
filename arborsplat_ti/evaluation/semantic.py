"""Semantic IoU against ground truth: one confusion matrix pooled over all evaluated pixels.

Protocol (shared/NOTES.md, "Conventions the paper leaves implicit"; as mmsegmentation and
Semantic-NeRF):

- every evaluated pixel of a sequence goes into one confusion matrix (no per-frame averaging);
- ground-truth pixels with the ignore id (255) are not evaluated;
- a *predicted* ignore (255) on an evaluated pixel counts as wrong: it is a false negative of the
  ground-truth class and a false positive of no class;
- IoU_c = TP_c / (TP_c + FP_c + FN_c);
- mIoU averages the IoUs of the classes present in the ground truth or the prediction of the
  evaluated pixels (a subset can be asked for: structural or tree classes); classes absent from
  both are left out (NaN in the per-class table).

The same code scores image labels, rendered label maps and (with 1-D arrays) labelled points.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ..classes import CLASS_NAMES, IGNORE, NUM_CLASSES, STRUCTURAL_CLASSES, TREE_CLASSES


class ConfusionMatrix:
    """Pooled confusion counts: rows = ground-truth class, columns = predicted class + 1 extra
    column (index `num_classes`) for predicted ignore."""

    def __init__(self, num_classes: int = NUM_CLASSES, ignore: int = IGNORE):
        self.num_classes = num_classes
        self.ignore = ignore
        self.counts = np.zeros((num_classes, num_classes + 1), np.int64)

    def update(self, gt: np.ndarray, pred: np.ndarray) -> "ConfusionMatrix":
        """Add a pair of equally shaped label arrays (any shape); returns self."""
        gt = np.asarray(gt)
        pred = np.asarray(pred)
        if gt.shape != pred.shape:
            raise ValueError(f"ground truth {gt.shape} and prediction {pred.shape} differ in shape")
        g = gt.reshape(-1).astype(np.int64)
        p = pred.reshape(-1).astype(np.int64)
        evaluated = g != self.ignore
        bad_gt = evaluated & ((g < 0) | (g >= self.num_classes))
        if bad_gt.any():
            raise ValueError(f"ground-truth ids outside 0..{self.num_classes - 1}/{self.ignore}: "
                             f"{np.unique(g[bad_gt])[:5].tolist()}")
        g, p = g[evaluated], p[evaluated]
        unknown = (p != self.ignore) & ((p < 0) | (p >= self.num_classes))
        if unknown.any():
            raise ValueError(f"predicted ids outside 0..{self.num_classes - 1}/{self.ignore}: "
                             f"{np.unique(p[unknown])[:5].tolist()}")
        p = np.where(p == self.ignore, self.num_classes, p)
        cols = self.num_classes + 1
        self.counts += np.bincount(g * cols + p, minlength=self.num_classes * cols).reshape(
            self.num_classes, cols)
        return self

    def merged(self, other: "ConfusionMatrix") -> "ConfusionMatrix":
        out = ConfusionMatrix(self.num_classes, self.ignore)
        out.counts = self.counts + other.counts
        return out

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def iou(self) -> np.ndarray:
        """(C,) IoU per class; NaN for a class absent from both ground truth and prediction."""
        return iou_of_counts(self.counts)

    def miou(self, classes: Iterable[int] | None = None) -> float:
        """Mean IoU over `classes` (default all) that are present; NaN if none is."""
        return float(miou_of_counts(self.counts, classes))

    def accuracy(self) -> float:
        """Pixel accuracy over evaluated pixels (predicted ignore counts as wrong)."""
        total = self.total
        return float(np.trace(self.counts[:, : self.num_classes]) / total) if total else float("nan")

    def summary(self, names: tuple[str, ...] = CLASS_NAMES) -> dict:
        """JSON-ready dict: per-class IoU (None where absent), mIoU, structural/tree mIoU, accuracy."""
        iou = self.iou()
        return {
            "iou": {names[c]: _json_float(iou[c]) for c in range(self.num_classes)},
            "miou": _json_float(self.miou()),
            "miou_structural": _json_float(structural_miou(self)),
            "miou_tree": _json_float(tree_miou(self)),
            "accuracy": _json_float(self.accuracy()),
            "pixels": self.total,
        }


def iou_of_counts(counts: np.ndarray) -> np.ndarray:
    """(..., C) IoU per class of confusion counts (..., C, C + 1) laid out as `ConfusionMatrix.counts`
    (any leading batch axes, e.g. one pooled matrix per bootstrap resample); NaN for a class absent
    from both ground truth and prediction (its union is 0 exactly then)."""
    counts = np.asarray(counts)
    c = counts.shape[-2]
    tp = np.diagonal(counts[..., :c], axis1=-2, axis2=-1).astype(np.float64)
    gt_total = counts.sum(axis=-1)                       # TP + FN (incl. predicted ignore)
    pred_total = counts[..., :c].sum(axis=-2)            # TP + FP
    union = gt_total + pred_total - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / np.maximum(union, 1), np.nan)


def miou_of_counts(counts: np.ndarray, classes: Iterable[int] | None = None) -> np.ndarray:
    """(...) mean IoU over `classes` (default all) present in each matrix of `counts` (..., C, C + 1);
    NaN where none is."""
    iou = iou_of_counts(counts)
    if classes is not None:
        iou = iou[..., sorted(set(classes))]
    present = ~np.isnan(iou)
    n = present.sum(axis=-1)
    total = np.where(present, iou, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def structural_miou(cm: ConfusionMatrix) -> float:
    """mIoU over ground, canopy, trunk and trellis (the paper's structural subset)."""
    return cm.miou(STRUCTURAL_CLASSES)


def tree_miou(cm: ConfusionMatrix) -> float:
    """mIoU over canopy, trunk, trellis and fruit."""
    return cm.miou(TREE_CLASSES)


def confusion(gt: np.ndarray, pred: np.ndarray, num_classes: int = NUM_CLASSES) -> ConfusionMatrix:
    """Confusion matrix of one pair of label arrays."""
    return ConfusionMatrix(num_classes).update(gt, pred)


def _json_float(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def format_metric(v, signed: bool = False) -> str:
    """A metric for tables and the console: floats to 3 decimals (with a sign if `signed`), "—" for
    a missing value (None or NaN), anything else as str (counts)."""
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "—"
    if isinstance(v, float):
        return f"{v:+.3f}" if signed else f"{v:.3f}"
    return str(v)
