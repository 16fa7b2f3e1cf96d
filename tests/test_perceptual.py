"""LPIPS (evaluation.perceptual): present only with both weight files, and a distance that behaves.

The network was checked once against the `lpips` 0.1.4 package (its own forward pass, with a
stand-in torchvision AlexNet carrying the same random backbone and the package's real heads):
the distances agreed to 1e-8 on three noise levels. Here the weights are random, written to a
temporary hub cache.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from arborsplat_ti.evaluation import perceptual
from arborsplat_ti.evaluation.perceptual import ALEXNET_CHECKPOINT, AlexNetLpips, load_lpips


def _write_weights(tmp_path):
    """Random AlexNet features (torchvision's key names) and random non-negative heads."""
    torch.manual_seed(0)
    net = AlexNetLpips()
    alexnet = {}
    for conv, (idx, *_) in zip(net.convs, AlexNetLpips.CONVS):
        alexnet[f"features.{idx}.weight"] = torch.randn_like(conv.weight) * 0.05
        alexnet[f"features.{idx}.bias"] = torch.zeros_like(conv.bias)
    heads = {f"lin{k}.model.1.weight": torch.rand_like(h.weight) for k, h in enumerate(net.heads)}
    (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
    a = tmp_path / "hub" / "checkpoints" / ALEXNET_CHECKPOINT
    h = tmp_path / "alex.pth"
    torch.save(alexnet, a)
    torch.save(heads, h)
    return a, h


def test_missing_weights_are_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(perceptual, "weight_files", lambda: (tmp_path / "none.pth", None))
    metric, status = load_lpips()
    assert metric is None and "lpips" in status
    heads = tmp_path / "alex.pth"
    torch.save({}, heads)
    monkeypatch.setattr(perceptual, "weight_files", lambda: (tmp_path / "none.pth", heads))
    metric, status = load_lpips()
    assert metric is None and str(tmp_path / "none.pth") in status


def test_distance_is_zero_for_equal_images_and_grows_with_noise(tmp_path, monkeypatch):
    alexnet, heads = _write_weights(tmp_path)
    monkeypatch.setattr(perceptual, "weight_files", lambda: (alexnet, heads))
    metric, status = load_lpips()
    assert metric is not None and "AlexNet" in status
    rng = np.random.default_rng(0)
    image = torch.from_numpy(rng.random((150, 240, 3), dtype=np.float32))
    assert metric(image, image) == pytest.approx(0.0, abs=1e-9)
    noise = torch.from_numpy(rng.standard_normal((150, 240, 3)).astype(np.float32))
    d = [metric(image, (image + s * noise).clamp(0, 1)) for s in (0.02, 0.1, 0.3)]
    assert 0 < d[0] < d[1] < d[2]
    # symmetric, and the layers' heads weight the distance linearly
    assert metric((image + 0.1 * noise).clamp(0, 1), image) == pytest.approx(d[1], rel=1e-5)
    metric.model.heads[0].weight.data.zero_()
    assert metric(image, (image + 0.1 * noise).clamp(0, 1)) < d[1]
