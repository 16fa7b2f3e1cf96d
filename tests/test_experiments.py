"""The experiment tables (arborsplat_ti.experiments): Table IV as changes from the full system's
mean with its sd, paired bootstrap intervals and 3-sd marks, variants without a semantic field
shown as — ; the preset table as means with the fused cloud's gain over the naive one. The study
runner (arborsplat_ti.study): failures reported while the others go on, resume, progress and
time left; and a tiny study run in this process and on a local Ray cluster giving the same tables."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from arborsplat_ti import study
from arborsplat_ti.classes import CLASS_NAMES
from arborsplat_ti.cli import main
from arborsplat_ti.evaluation.frames import FrameRecords, frame_group
from arborsplat_ti.experiments import RunResult, ablation_table, plan_study, preset_table
from arborsplat_ti.run import RunError
from arborsplat_ti.study import PlannedRun, StudyRunner
from conftest import TINY

REPO = Path(__file__).resolve().parents[1]


def _metrics(tv, trunk, psnr, ho=0.4):
    return RunResult({"struct_miou_tv": tv, "iou_tv": {"trunk": trunk}, "struct_miou_ho": ho,
                      "iou_ho": {"canopy": 0.5, "trellis": None}, "psnr_train_db": psnr})


def _row(table: str, name: str) -> list[str]:
    (line,) = [ln for ln in table.splitlines() if ln.startswith(f"| {name}")]
    return [c.strip() for c in line.strip("|").split("|")]


def test_ablation_table_rows_are_changes_from_the_full_mean():
    full = [_metrics(0.70, 0.50, 21.0), _metrics(0.72, 0.54, 22.0)]
    table = ablation_table({
        "full": full,
        "no-height-prior": [_metrics(0.66, 0.40, 21.6)],
        "no-sem-loss": [RunResult({"struct_miou_tv": None, "iou_tv": {}, "struct_miou_ho": None, "iou_ho": {},
                                   "psnr_train_db": 22.5})],
    })
    full_row = _row(table, "full")
    assert full_row[1:3] == ["0.710", "0.520"] and full_row[-1] == "2"
    sd = _row(table, "sd")
    assert float(sd[1]) == pytest.approx(0.0141, abs=1e-3) and sd[5] == "—"   # trellis never measured
    nhp = _row(table, "no-height-prior")   # beyond 3 sd of the full system's repeats: marked
    assert nhp[1:3] == ["-0.050*", "-0.120*"] and nhp[6] == "+0.100"   # 0.1 dB < 3 x 0.71 dB
    nsl = _row(table, "no-sem-loss")
    assert nsl[1:6] == ["—"] * 5 and nsl[6] == "+1.000"


def test_an_ablation_plan_repeats_the_full_system_for_its_noise_floor(tiny, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    size = dict(frames=TINY["frames"], val_frames=TINY["val_frames"], width=TINY["width"], height=TINY["height"])
    (data / "pear_harvesting_{frames}x{val_frames}_{width}x{height}".format(**size)).symlink_to(tiny)
    variants = ("full", "no-height-prior", "ns")
    plan = plan_study(tmp_path / "out", "ablations", 3, data, *size.values(), variants, (), variant_repeats=1)
    assert [(r.row, r.seed) for r in plan] == [("full", 0), ("full", 1), ("full", 2), ("no-height-prior", 0),
                                                ("ns", 0)]
    assert plan[1].run_dir == tmp_path / "out/ablations/pear_harvesting/full/seed1"
    every = plan_study(tmp_path / "out", "ablations", 2, data, *size.values(), variants, ())
    assert [r.seed for r in every] == [0, 1] * 3


def test_preset_table_means_over_repeats():
    runs = [RunResult({"ate_train_m": 0.02, "miou_tv": 0.7}), RunResult({"ate_train_m": 0.04, "miou_tv": 0.8})]
    row = _row(preset_table({"pear_harvesting": runs}), "pear_harvesting")
    assert float(row[1]) == pytest.approx(0.03) and float(row[5]) == pytest.approx(0.75)
    assert row[2] == "—" and row[-2] == "—" and row[-1] == "2"


def _with_records(metrics: dict, psnr: list[float]) -> RunResult:
    c = len(CLASS_NAMES)
    group = frame_group([f"train/{i}" for i in range(len(psnr))], [np.zeros((c, c + 1), np.int64)] * len(psnr),
                        psnr_db=psnr, ssim=[0.5] * len(psnr))
    return RunResult(metrics, FrameRecords("seq", {"tv": group}))


def test_ablation_intervals_pair_the_frames_of_all_runs():
    # full: two seeds, 4 frames; the variant adds 1 dB on frames 0-1 and 3 dB on frames 2-3
    full = [_with_records({"psnr_train_db": 20.0}, [19.0, 21.0, 19.0, 21.0]),
            _with_records({"psnr_train_db": 20.2}, [19.2, 21.2, 19.2, 21.2])]
    variant = [_with_records({"psnr_train_db": 22.1}, [20.1, 22.1, 22.1, 24.1])]
    cell = _row(ablation_table({"full": full, "learned-vsem": variant}), "learned-vsem")[6]
    # resampled mean differences lie in [+1.0, +3.0] (all frames 0-1 or all 2-3); the point +2.0
    # is beyond 3 sd (0.14 dB) of the repeats
    assert cell.startswith("+2.000 [+1.") and cell.endswith("]*")
    low, high = (float(x) for x in cell[len("+2.000 ["):-2].split(","))
    assert 1.0 <= low < 2.0 < high <= 3.0
    # a run without records: the difference without an interval
    assert _row(ablation_table({"full": full, "x": [RunResult({"psnr_train_db": 22.1})]}), "x")[6] == "+2.000*"


def _planned(tmp_path, n):
    return [PlannedRun("full", "p", "full", k, tmp_path / "seq", tmp_path / f"seed{k}") for k in range(n)]


def test_a_failed_run_is_reported_the_others_go_on_and_a_study_resumes(tmp_path, monkeypatch):
    attempts = []

    def execute(run, cfg, opts):
        attempts.append(run.seed)
        if run.seed == 1:
            raise RunError(f"{run.sequence}: broken\nsecond line")
        run.run_dir.mkdir()
        (run.run_dir / "metrics.json").write_text("{}")
        return 1.0

    monkeypatch.setattr(study, "execute_run", execute)
    lines: list[str] = []
    summary = study.run_study(_planned(tmp_path, 3), None, None, StudyRunner(), lines.append)
    assert attempts == [0, 1, 2] and summary.done == 2 and summary.skipped == 0
    assert summary.failed == {"p/full/seed1": f"RunError: {tmp_path / 'seq'}: broken"}
    assert lines[-1].startswith("[3/3 (2 done, 0 running, 1 failed), time left ~0m00s] done p/full/seed2")
    assert "failed: p/full/seed1: RunError" in summary.text()
    attempts.clear()
    again = study.run_study(_planned(tmp_path, 3), None, None, StudyRunner(), lines.append)
    assert attempts == [1] and again.skipped == 2 and again.failed
    # once every run is finished, a study on Ray skips them all and starts no cluster
    (tmp_path / "seed1").mkdir(exist_ok=True)
    (tmp_path / "seed1" / "metrics.json").write_text("{}")
    monkeypatch.setattr(study, "_run_on_ray", lambda *a: pytest.fail("a cluster was started"))
    done = study.run_study(_planned(tmp_path, 3), None, None, StudyRunner("local"), lines.append)
    assert done.skipped == 3 and not done.failed


def test_progress_time_left_from_the_runs_done_and_the_runs_at_once():
    summary = study.StudySummary(total=6, skipped=1, concurrency=2)
    now = [0.0]
    lines: list[str] = []
    runs = _planned(Path("/nonexistent"), 5)
    with study.StudyProgress(summary, 5, lines.append, clock=lambda: now[0]) as progress:
        progress.started(2, "2 run(s) on the cluster")
        assert lines[-1] == "[0/5 (0 done, 2 running, 0 failed), time left unknown] started 2 run(s) on the cluster"
        progress.finished(runs[0], 60.0)       # 4 left, 2 at once, 60 s each: 2 minutes
        assert lines[-1] == "[1/5 (1 done, 1 running, 0 failed), time left ~2m00s] done p/full/seed0 in 1m00s"
        progress.failed(runs[1], "RunError: x")
        # 3 left, 2 at once: two more rounds of 60 s
        assert "time left ~2m00s" in lines[-1] and lines[-1].endswith("FAILED p/full/seed1: RunError: x")
        now[0] = 125.0
    assert summary.wall_s == 125.0 and summary.text().startswith("study: 1 run(s) done, 1 finished before, 1 failed")


def test_ray_missing_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)         # import ray raises ImportError
    assert main(["experiments", "presets", "--out", str(tmp_path / "out"), "--data-root", str(tmp_path / "data"),
                 "--ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {study.RAY_MISSING}" and not (tmp_path / "data").exists()


def test_a_tiny_study_gives_the_same_tables_in_sequence_and_on_ray(tiny, tmp_path):
    pytest.importorskip("ray")
    data = tmp_path / "data"
    data.mkdir()
    # the shared tiny sequence under the name the study looks for (a complete one is reused)
    (data / "{preset}_{frames}x{val_frames}_{width}x{height}".format(**TINY)).symlink_to(tiny)
    args = ["presets", "--presets", TINY["preset"], "--data-root", data, "--steps-per-keyframe", "1", "--arch", "cpu",
            "--frames", TINY["frames"], "--val-frames", TINY["val_frames"], "--width", TINY["width"],
            "--height", TINY["height"], *[a for s in SMALL for a in ("--set", s)]]
    tables = {}
    for name, extra in (("sequential", []), ("ray", ["--ray", "--cpus-per-run", "1"])):
        res = _experiments_cli(*args, "--out", tmp_path / name, *extra)
        assert res.returncode == 0, res.stderr[-3000:]
        tables[name] = (tmp_path / name / "presets.md").read_text()
        assert "1 run(s) done, 0 finished before, 0 failed" in res.stderr
    assert tables["sequential"] == tables["ray"]
    (row,) = [ln for ln in tables["ray"].splitlines() if ln.startswith("| apple_dormancy |")]
    assert row.endswith("| 1 |") and "[" in row       # the fused cloud's gain, with its interval


SMALL = ["mapper.render_width=64", "mapper.render_height=40", "mapper.label_width=64", "mapper.label_height=40",
         "mapper.budget=300"]


def _experiments_cli(*args):
    cmd = [sys.executable, str(REPO / "tools" / "experiments.py"), *map(str, args)]
    env = {**os.environ, "TI_CPU_MAX_NUM_THREADS": "1"}
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
