"""Paired bootstrap intervals (arborsplat_ti.evaluation.bootstrap) against a case computed by hand
and a brute-force reference that pools each resample's frames with ConfusionMatrix; the
per-frame records file (frames.npz) round trip and its one-line errors."""
from __future__ import annotations

import numpy as np
import pytest

from arborsplat_ti.classes import CLASS_NAMES, STRUCTURAL_CLASSES
from arborsplat_ti.evaluation.bootstrap import FramesDoNotPair, compare, resample_counts
from arborsplat_ti.evaluation.frames import FrameRecords, RecordsMissing, frame_group, metric_value
from arborsplat_ti.evaluation.semantic import ConfusionMatrix

C = len(CLASS_NAMES)


def _records(psnr, confusions, sequence="seq", frames=None) -> FrameRecords:
    frames = frames or [f"train/{i}" for i in range(len(psnr))]
    return FrameRecords(sequence, {"tv": frame_group(frames, confusions, psnr_db=psnr, ssim=np.full(len(psnr), 0.5))})


def _random_confusions(rng, n):
    """n per-frame matrices of random labellings with a few classes missing in some frames."""
    out = []
    for _ in range(n):
        gt = rng.choice([0, 1, 2, 3, 4], size=200, p=[0.1, 0.4, 0.3, 0.15, 0.05])
        pred = np.where(rng.random(200) < 0.7, gt, rng.integers(0, C, 200))
        out.append(ConfusionMatrix().update(gt, pred).counts)
    return out


def test_two_frames_by_hand():
    # per-frame differences B - A of +1 and +3 dB: a resample of 2 frames has mean +1 (1/4), +2 (1/2)
    # or +3 (1/4), so the 2.5 % and 97.5 % percentiles are +1 and +3 exactly; the point is +2
    zero = [np.zeros((C, C + 1), np.int64)] * 2
    iv = compare([_records([20.0, 21.0], zero)], [_records([21.0, 24.0], zero)], "psnr_train_db")
    assert (iv.difference, iv.low, iv.high, iv.frames, iv.resamples) == (2.0, 1.0, 3.0, 2, 10_000)
    assert iv.excludes_zero()


def test_resample_counts_are_draws_with_replacement():
    counts = resample_counts(7, 1000, np.random.default_rng(3))
    assert counts.shape == (1000, 7) and (counts.sum(axis=1) == 7).all()
    draws = np.random.default_rng(3).integers(0, 7, size=(1000, 7))
    assert np.array_equal(counts[5], np.bincount(draws[5], minlength=7))


def test_pooled_miou_matches_brute_force_resampling():
    rng = np.random.default_rng(0)
    n, resamples = 9, 400
    conf_a, conf_b = _random_confusions(rng, n), _random_confusions(rng, n)
    a = _records(rng.normal(20, 1, n), conf_a)
    b = _records(rng.normal(21, 1, n), conf_b)
    for metric, classes in (("miou_tv", None), ("struct_miou_tv", STRUCTURAL_CLASSES)):
        iv = compare([a], [b], metric, resamples=resamples, seed=11)
        draws = np.random.default_rng(11).integers(0, n, size=(resamples, n))
        diffs = []
        for row in draws:
            pooled = [ConfusionMatrix(), ConfusionMatrix()]
            for i in row:
                pooled[0].counts += conf_a[i]
                pooled[1].counts += conf_b[i]
            diffs.append(pooled[1].miou(classes) - pooled[0].miou(classes))
        full = [ConfusionMatrix(), ConfusionMatrix()]
        for i in range(n):
            full[0].counts += conf_a[i]
            full[1].counts += conf_b[i]
        assert iv.difference == pytest.approx(full[1].miou(classes) - full[0].miou(classes), abs=1e-12)
        low, high = np.percentile(diffs, [2.5, 97.5])
        assert (iv.low, iv.high) == pytest.approx((low, high), abs=1e-12)
        assert iv.undefined == 0
    # the same seed, the same interval; another seed, another one
    assert compare([a], [b], "miou_tv", resamples=300, seed=5) == compare([a], [b], "miou_tv", resamples=300, seed=5)
    assert compare([a], [b], "miou_tv", resamples=300, seed=6) != compare([a], [b], "miou_tv", resamples=300, seed=5)


def test_several_runs_per_side_difference_of_means():
    rng = np.random.default_rng(1)
    conf = _random_confusions(rng, 5)
    runs_a = [_records(rng.normal(20, 1, 5), conf) for _ in range(3)]
    runs_b = [_records(rng.normal(22, 1, 5), conf)]
    iv = compare(runs_a, runs_b, "psnr_train_db", resamples=200)
    expected = metric_value(runs_b[0], "psnr_train_db") - np.mean([metric_value(r, "psnr_train_db") for r in runs_a])
    assert iv.difference == pytest.approx(expected, abs=1e-12)
    assert iv.low <= iv.difference <= iv.high
    assert compare(runs_a, runs_a, "miou_tv", resamples=50).high == 0.0     # a run against itself: no spread


def test_runs_that_do_not_pair_and_missing_records(tmp_path):
    zero = [np.zeros((C, C + 1), np.int64)] * 3
    a = _records([1.0, 2.0, 3.0], zero)
    with pytest.raises(FramesDoNotPair, match="sequences seq and other differ"):
        compare([a], [_records([1.0, 2.0, 3.0], zero, sequence="other")], "psnr_train_db")
    shifted = _records([1.0, 2.0, 3.0], zero, frames=["train/0", "train/1", "train/9"])
    with pytest.raises(FramesDoNotPair, match="3 and 3 training views, 2 in common"):
        compare([a], [shifted], "psnr_train_db")
    with pytest.raises(RecordsMissing, match="no records of the held-out views"):
        compare([a], [a], "psnr_val_db")
    with pytest.raises(RecordsMissing, match="frames.npz: no per-frame records"):
        FrameRecords.load(tmp_path)
    with pytest.raises(ValueError, match="unknown metric 'psnr'"):
        compare([a], [a], "psnr")


def test_records_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    rec = _records(rng.normal(20, 1, 4), _random_confusions(rng, 4), frames=[f"train/{10 ** 18 + i}" for i in range(4)])
    rec.save(tmp_path)
    back = FrameRecords.load(tmp_path)
    assert back.sequence == "seq" and set(back.groups) == {"tv"}
    g, h = rec.groups["tv"], back.groups["tv"]
    assert np.array_equal(g.frames, h.frames) and np.array_equal(g.confusion, h.confusion)
    assert np.array_equal(g.values["psnr_db"], h.values["psnr_db"])
    assert metric_value(back, "iou_tv.ground") == pytest.approx(float(_pooled(g.confusion).iou()[1]), abs=1e-15)


def _pooled(confusion) -> ConfusionMatrix:
    cm = ConfusionMatrix()
    cm.counts = confusion.sum(axis=0)
    return cm


def test_compare_cli_errors_are_one_line(tmp_path, capsys):
    from arborsplat_ti.cli import main

    zero = [np.zeros((C, C + 1), np.int64)] * 2
    _records([1.0, 2.0], zero).save(tmp_path / "a")
    _records([1.0, 2.0], zero, sequence="other").save(tmp_path / "b")
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "do not pair: sequences seq and other differ" in err and "\n" not in err
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing/frames.npz: no per-frame records" in err and "\n" not in err
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "a"), "--metric", "psnr_train_db"]) == 0
    assert "psnr_train_db" in capsys.readouterr().out
