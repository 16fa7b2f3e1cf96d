"""Per-frame records of a run (RUN/frames.npz) and the metrics they reproduce.

`evaluate_run` writes, beside metrics.json, what each evaluated frame contributed to it, so that
statistics over frames (paired bootstrap intervals, `evaluation.bootstrap`) can be computed after
the fact. The file is a numpy .npz archive (no pickled objects) with one group of arrays per
kind of evaluated frame, its keys `GROUP.FIELD` (docs/architecture.md, "Per-frame records"):

- `tv`: the training keyframes, scored right after their last step (`evaluation.training_views`);
- `ho`: the held-out (validation) keyframes rendered from map.ply;
- `tv_final`: the training keyframes with ground truth rendered again from map.ply (labels only);
- `cloud_naive`, `cloud_fused`, `cloud_naive_point`, `cloud_fused_point`: the reference frames
  (keyframes of both traversals with ground truth) at which the semantic clouds are scored
  (`evaluation.cloud_scoring`; `_point`: one pixel per voxel centre).

Each group holds `frames` (N,) str, "<traversal>/<stamp_ns>", and `confusion` (N, C, C + 1) int64
(rows: ground-truth class, columns: predicted class + predicted ignore, as
`semantic.ConfusionMatrix`; all zeros for a frame without ground truth), plus per-frame scalars:
`psnr_db`, `ssim` (float64) in `tv` and `ho`; `covered_pixels`, `total_pixels` (int64) in the
cloud groups. `meta.sequence` names the sequence, `meta.classes` the C class names.

Every pooled metric of metrics.json is a function of one group (`FrameMetric`): PSNR and SSIM the
mean over its frames, (m)IoU from the sum of its confusion matrices, coverage the ratio of the
summed pixel counts. `FrameMetric.evaluate` computes it under frame weights (R, N), the counts
of each frame in a resample; weights of ones give the run's own value.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..classes import CLASS_NAMES, STRUCTURAL_CLASSES, TREE_CLASSES
from ..data.formats import atomic_write_bytes
from .semantic import iou_of_counts, miou_of_counts

FRAMES_FILE = "frames.npz"
GROUP_NAMES = {"tv": "training views", "ho": "held-out views", "tv_final": "training views rendered from map.ply",
               "cloud_naive": "naive cloud reference frames",
               "cloud_fused": "fused cloud reference frames", "cloud_naive_point": "naive cloud (point) reference frames",
               "cloud_fused_point": "fused cloud (point) reference frames"}


class RecordsMissing(FileNotFoundError):
    """A run folder without the per-frame records a statistic needs."""


@dataclass
class FrameGroup:
    """One kind of evaluated frame of a run."""

    frames: np.ndarray                 # (N,) str "<traversal>/<stamp_ns>"
    confusion: np.ndarray              # (N, C, C + 1) int64
    values: dict[str, np.ndarray]      # name -> (N,) per-frame scalar

    def __len__(self) -> int:
        return len(self.frames)

    def reordered(self, frames: np.ndarray) -> "FrameGroup":
        """The same records in the order of `frames` (which must be a permutation of `self.frames`)."""
        index = {f: i for i, f in enumerate(self.frames.tolist())}
        order = np.array([index[f] for f in frames.tolist()], np.int64)
        return FrameGroup(self.frames[order], self.confusion[order], {k: v[order] for k, v in self.values.items()})


@dataclass
class FrameRecords:
    """All per-frame records of a run folder."""

    sequence: str
    groups: dict[str, FrameGroup]
    source: Path | None = None         # the file they were read from

    def save(self, run_dir: Path) -> Path:
        arrays = {"meta.sequence": np.array(self.sequence), "meta.classes": np.array(CLASS_NAMES)}
        for name, g in self.groups.items():
            arrays[f"{name}.frames"] = np.asarray(g.frames, dtype=str)
            arrays[f"{name}.confusion"] = np.asarray(g.confusion, np.int64)
            arrays.update({f"{name}.{k}": np.asarray(v) for k, v in g.values.items()})
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        path = Path(run_dir) / FRAMES_FILE
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, run_dir: Path) -> "FrameRecords":
        path = Path(run_dir) / FRAMES_FILE
        if not path.is_file():
            raise RecordsMissing(f"{path}: no per-frame records (score the run again: tools/evaluate.py {run_dir})")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise RecordsMissing(f"{path}: unreadable per-frame records ({exc})") from None
        fields: dict[str, dict[str, np.ndarray]] = {}
        for key, value in arrays.items():
            group, _, name = key.partition(".")
            fields.setdefault(group, {})[name] = value
        meta = fields.pop("meta", {})
        groups = {}
        for name, f in fields.items():
            frames, confusion = f.pop("frames"), f.pop("confusion")
            groups[name] = FrameGroup(frames, confusion, f)
        return cls(str(meta.get("sequence", "")), groups, path)

    def group(self, name: str) -> FrameGroup:
        if name not in self.groups:
            raise RecordsMissing(f"{self.source}: no records of the {GROUP_NAMES.get(name, name)} "
                                 "(the run did not make that stage)")
        return self.groups[name]


def frame_group(frames: list[str], confusions: list[np.ndarray], **values: list) -> FrameGroup:
    """A group from per-frame lists (confusions: (C, C + 1) each)."""
    n_cls = len(CLASS_NAMES)
    conf = np.array(confusions, np.int64).reshape(len(frames), n_cls, n_cls + 1)
    return FrameGroup(np.array(frames, dtype=str), conf, {k: np.asarray(v) for k, v in values.items()})


@dataclass(frozen=True)
class FrameMetric:
    """A metric of metrics.json as a function of one group's per-frame records."""

    name: str
    group: str
    kind: str                                 # "mean" of values[field], "miou", "iou", "ratio"
    field: str = ""                           # mean: the value; ratio: "numerator/denominator"
    classes: tuple[int, ...] | None = None    # miou: the classes averaged (None: all); iou: one

    def evaluate(self, group: FrameGroup, weights: np.ndarray) -> np.ndarray:
        """(R,) the metric with frame i counted weights[r, i] times in row r; weights (R, N)."""
        w = np.asarray(weights, np.float64)
        if self.kind == "mean":
            return w @ group.values[self.field].astype(np.float64) / w.sum(axis=1)
        if self.kind == "ratio":
            num, den = self.field.split("/")
            return (w @ group.values[num].astype(np.float64)) / (w @ group.values[den].astype(np.float64))
        # pooled confusion of each resample: integer weights keep the counts exact in float64
        pooled = (w @ group.confusion.reshape(len(group), -1)).reshape(len(w), *group.confusion.shape[1:])
        if self.kind == "iou":
            return iou_of_counts(pooled)[:, self.classes[0]]
        return miou_of_counts(pooled, self.classes)


def _metrics() -> dict[str, FrameMetric]:
    table: dict[str, FrameMetric] = {}

    def add(m: FrameMetric) -> None:
        table[m.name] = m

    subsets = {"miou": None, "struct_miou": STRUCTURAL_CLASSES, "tree_miou": TREE_CLASSES}
    for group, suffix in (("tv", "train"), ("ho", "val")):
        add(FrameMetric(f"psnr_{suffix}_db", group, "mean", "psnr_db"))
        add(FrameMetric(f"ssim_{suffix}", group, "mean", "ssim"))
        for prefix, classes in subsets.items():
            add(FrameMetric(f"{prefix}_{group}", group, "miou", classes=classes))
        for c, cls in enumerate(CLASS_NAMES):
            add(FrameMetric(f"iou_{group}.{cls}", group, "iou", classes=(c,)))
    add(FrameMetric("miou_tv_final", "tv_final", "miou"))
    for c, cls in enumerate(CLASS_NAMES):
        add(FrameMetric(f"iou_tv_final.{cls}", "tv_final", "iou", classes=(c,)))
    for kind in ("naive", "fused", "naive_point", "fused_point"):
        group = f"cloud_{kind}"
        add(FrameMetric(f"cloud_struct_miou_{kind}", group, "miou", classes=STRUCTURAL_CLASSES))
        add(FrameMetric(f"cloud_coverage_{kind}", group, "ratio", "covered_pixels/total_pixels"))
        for c, cls in enumerate(CLASS_NAMES):
            add(FrameMetric(f"cloud_iou_{kind}.{cls}", group, "iou", classes=(c,)))
    return table


METRICS = _metrics()


def frame_metric(name: str) -> FrameMetric:
    """The metric named as in metrics.json (`iou_tv.trunk` for metrics["iou_tv"]["trunk"])."""
    if name not in METRICS:
        raise ValueError(f"unknown metric {name!r}; per-frame metrics: {', '.join(sorted(METRICS))}")
    return METRICS[name]


def metric_value(records: FrameRecords, name: str) -> float:
    """The run's own value of a metric, recomputed from its records."""
    m = frame_metric(name)
    group = records.group(m.group)
    return float(m.evaluate(group, np.ones((1, len(group))))[0])
