"""`bench cuda-check` on its CPU path: the CPU checked against itself, at the tiny size."""
from __future__ import annotations

import json

import torch

from arborsplat_ti.bench import cuda_check
from arborsplat_ti.cli import main

STAGES = ("project", "bin", "composite_tiles", "composite_pixels", "rasterize_tiles",
          "rasterize_pixels", "voxel_hash", "voxel_vote")


def test_cpu_path_checks_every_kernel_and_writes_one_report(tmp_path):
    out = tmp_path / "check.json"
    assert main(["bench", "cuda-check", "--arch", "cpu", "--size", "tiny", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["arch"] == "cpu" and report["taichi_install"] == {"source": "installed"}
    assert report["kernels_ok"] and report["kernels_failed"] == []
    names = report["kernels"]
    for stage in STAGES:
        assert any(n.startswith(stage + "/") for n in names), stage
    for stage in STAGES[:1] + STAGES[2:6]:   # every differentiable stage has its gradients
        assert any(n.startswith(stage + "/grad_") for n in names), stage
    (raster,) = report["raster"]
    assert raster["pairs_forward"] > 0 and raster["forward_backward_ms"]["median"] > 0
    mapper = report["mapper"]
    assert mapper["keyframes"] == 2 and mapper["ms_per_step"] > 0
    assert all(r["steps"] == 2 and r["n_active"] > 0 for r in mapper["records"])


def test_compare_flags_every_kind_of_mismatch():
    ref = {"a/x": torch.tensor([1.0, -2.0]), "a/grad_x": torch.tensor([1.0, 2.0]),
           "a/ids": torch.tensor([1, 2]), "a/shape": torch.zeros(3)}
    got = {"a/x": torch.tensor([1.0, -2.0 + 5e-4]), "a/grad_x": torch.tensor([1.0, 2.0 + 1e-3]),
           "a/ids": torch.tensor([1, 3]), "a/shape": torch.zeros(2)}
    rows = cuda_check.compare(ref, got)
    assert not rows["a/x"]["ok"]                       # 2.5e-4 relative > the forward tolerance
    assert rows["a/grad_x"]["ok"]                      # 5e-4 relative <= the gradient tolerance
    assert not rows["a/ids"]["ok"] and rows["a/ids"]["mismatches"] == 1
    assert not rows["a/shape"]["ok"]
    assert all(r["ok"] for r in cuda_check.compare(ref, ref).values())
    # One threshold flip in 10^4 elements passes; two do not, nor one beyond 100 x the tolerance.
    big = torch.linspace(-1.0, 1.0, 10_000)
    for errors, ok in (((3e-3,), True), ((3e-3, 3e-3), False), ((2e-2,), False)):
        bad = big.clone()
        bad[:len(errors)] += torch.tensor(errors)
        assert cuda_check.compare({"b/x": big}, {"b/x": bad})["b/x"]["ok"] is ok, errors


def test_no_taichi_and_no_wheel_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cuda_check.importlib.util, "find_spec",
                        lambda name: None if name == "taichi" else torch)
    code = cuda_check.main(["--arch", "cpu", "--size", "tiny", "--wheels", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert str(tmp_path) in err and "no taichi wheel" in err
