"""Paired bootstrap intervals of differences between runs (paper Sec. IV: 95 % paired bootstrap
over the evaluated frames, 10,000 resamples).

Two sets of runs scored on the same frames (the same sequence, the same keyframes) are compared
on a metric: the difference is mean over runs B of the metric minus mean over runs A (one run
each for `tools/compare.py`; the repeats of a variant and of the full system in the experiment
tables). A resample draws N frames with replacement from the N shared frames and applies the
same draw to every run of both sets (frames resampled jointly, so what the frames have in common
cancels); a pooled metric (mIoU) is re-pooled from the resampled frames' confusion matrices, a
mean (PSNR) re-averaged. The interval is the percentile interval of the resampled differences;
resamples where the metric is undefined (a class absent from every drawn frame) are left out and
counted. Draws come from `numpy.random.default_rng(seed)`: the same seed gives the same interval.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .frames import GROUP_NAMES, FrameGroup, FrameRecords, frame_metric

RESAMPLES = 10_000
LEVEL = 0.95


class FramesDoNotPair(ValueError):
    """Runs whose evaluated frames differ, so a paired comparison is undefined."""


@dataclass(frozen=True)
class Interval:
    difference: float      # the statistic on the runs as scored
    low: float
    high: float
    frames: int            # N, the frames resampled
    resamples: int
    undefined: int         # resamples where the statistic is NaN (left out of the interval)
    level: float = LEVEL

    def excludes_zero(self) -> bool:
        return self.low > 0 or self.high < 0


def resample_counts(n: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(resamples, n) int64: how often each of n frames is drawn in each resample of n draws."""
    draws = rng.integers(0, n, size=(resamples, n))
    rows = np.repeat(np.arange(resamples, dtype=np.int64) * n, n).reshape(resamples, n)
    return np.bincount((draws + rows).ravel(), minlength=resamples * n).reshape(resamples, n)


def bootstrap_interval(statistic: Callable[[np.ndarray], np.ndarray], n: int, resamples: int = RESAMPLES,
                       seed: int = 0, level: float = LEVEL) -> Interval:
    """Percentile interval of `statistic`, which maps frame weights (R, n) to (R,) values."""
    if n < 1:
        raise ValueError("a bootstrap needs at least one frame")
    point = float(statistic(np.ones((1, n), np.int64))[0])
    values = statistic(resample_counts(n, resamples, np.random.default_rng(seed)))
    finite = values[np.isfinite(values)]
    tail = 50.0 * (1.0 - level)
    low, high = np.percentile(finite, [tail, 100.0 - tail]) if len(finite) else (np.nan, np.nan)
    return Interval(point, float(low), float(high), n, resamples, int(len(values) - len(finite)), level)


def _paired_groups(runs: Sequence[FrameRecords], group: str, first: FrameRecords,
                   frames: np.ndarray) -> list[FrameGroup]:
    """The group of every run in the order of `frames` (those of `first`); FramesDoNotPair if a
    run's sequence or frames differ."""
    out = []
    for r in runs:
        if r.sequence != first.sequence:
            raise FramesDoNotPair(f"{first.source} and {r.source} do not pair: sequences {first.sequence} "
                                  f"and {r.sequence} differ")
        g = r.group(group)
        mine, theirs = set(g.frames.tolist()), set(frames.tolist())
        if mine != theirs:
            raise FramesDoNotPair(f"{first.source} and {r.source} do not pair: {len(theirs)} and {len(mine)} "
                                  f"{GROUP_NAMES.get(group, group)}, {len(mine & theirs)} in common")
        out.append(g.reordered(frames))
    return out


def compare(runs_a: Sequence[FrameRecords], runs_b: Sequence[FrameRecords], metric: str,
            metric_b: str | None = None, resamples: int = RESAMPLES, seed: int = 0) -> Interval:
    """Interval of mean(metric_b over runs B) - mean(metric over runs A); metric_b defaults to
    `metric`. Two metrics pair when they are scored on the same frames (the fused against the naive
    cloud: `cloud_struct_miou_naive` against `cloud_struct_miou_fused`)."""
    m_a, m_b = frame_metric(metric), frame_metric(metric_b or metric)
    if not runs_a or not runs_b:
        raise ValueError("compare needs at least one run on each side")
    first = runs_a[0]
    frames = first.group(m_a.group).frames
    groups_a = _paired_groups(runs_a, m_a.group, first, frames)
    groups_b = _paired_groups(runs_b, m_b.group, first, frames)

    def difference(weights: np.ndarray) -> np.ndarray:
        b = np.mean([m_b.evaluate(g, weights) for g in groups_b], axis=0)
        a = np.mean([m_a.evaluate(g, weights) for g in groups_a], axis=0)
        return b - a

    return bootstrap_interval(difference, len(frames), resamples, seed)
