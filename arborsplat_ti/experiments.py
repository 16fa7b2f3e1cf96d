"""The paper's experiments on generated sequences (tools/experiments.py): Table IV ablations and the
six presets (Table II columns), with repeats, written as markdown tables.

    run_experiments(out, "ablations", cfg, opts, repeats=3)   # pear harvesting: full and each variant
    run_experiments(out, "ablations", cfg, opts, repeats=3, variant_repeats=1)  # only the full system 3x
    run_experiments(out, "presets", cfg, opts, repeats=1)     # the six species x stage sequences

Sequences are generated once per preset under `data_root` (`frames`, `val_frames`, `width`,
`height`) and cached (a complete sequence folder with the same size is reused); runs read them by
path. Every run is an ordinary run folder out/<study>/<preset>/<variant>/seed<k> (deterministic
schedule, mapper seed k); a finished one (metrics.json present) is not run again, so an
interrupted study continues where it stopped. Repeats differ by the mapper seed. The runs go one
after another in this process, or as Ray tasks (`ray_address`, `arborsplat_ti.study`); a failed
run is reported and the others go on; the tables are the same either way.

Tables: means over repeats. Ablations (as Table IV): the full system with the sample standard
deviation (sd) of its repeats, and each variant as its difference to the full system with the 95 %
paired bootstrap interval over the evaluated frames (`evaluation.bootstrap`: frames resampled
jointly over all runs of both rows, 10,000 resamples, seed 0), marked * where the difference is
beyond 3 sd of the full system's repeats (needs 2 or more). Presets: the fused cloud against the
naive one of the same runs in the same way (paired over the cloud's reference frames). A cell
has no interval where a run lacks per-frame records (frames.npz) or the runs' frames differ.
"""
from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .config import RunConfig
from .data.formats import atomic_write_text, read_yaml
from .evaluation.bootstrap import RESAMPLES, FramesDoNotPair, compare
from .evaluation.frames import FrameRecords, RecordsMissing
from .evaluation.semantic import format_metric
from .run import RunOptions
from .sim.generate import generate
from .sim.presets import PRESETS
from .study import PlannedRun, StudyRunner, StudySummary, require_ray, run_study

ABLATIONS = ("full", "no-height-prior", "no-opacity-norm", "learned-vsem", "no-sem-loss", "ns")
ABLATION_COLUMNS = (("TV struct.", "struct_miou_tv"), ("TV trunk", ("iou_tv", "trunk")),
                    ("HO struct.", "struct_miou_ho"), ("HO canopy", ("iou_ho", "canopy")),
                    ("HO trellis", ("iou_ho", "trellis")), ("PSNR train [dB]", "psnr_train_db"))
PRESET_COLUMNS = (("ATE train [m]", "ate_train_m"), ("ATE val [m]", "ate_val_m"),
                  ("PSNR train [dB]", "psnr_train_db"), ("PSNR val [dB]", "psnr_val_db"),
                  ("TV mIoU", "miou_tv"), ("HO mIoU", "miou_ho"), ("HO struct.", "struct_miou_ho"),
                  ("cloud naive", "cloud_struct_miou_naive"), ("cloud fused", "cloud_struct_miou_fused"),
                  # the multi-view ceilings (evaluation.multiview)
                  ("TV supervision", "miou_tv_supervision"), ("TV vote", "miou_tv_multiview_vote"),
                  ("TV in final map", "miou_tv_final"),
                  ("HO seen share", "ho_multiview_coverage"), ("HO on seen: map", "miou_ho_seen"),
                  ("HO on seen: vote", "miou_ho_seen_vote"))


@dataclass
class RunResult:
    """A finished run of a study: its metrics.json and its per-frame records (None if it has none)."""

    metrics: dict
    records: FrameRecords | None = None


def _metric_name(key) -> str:
    """The frames.py name of a table column's metrics.json key ("iou_tv.trunk" for ("iou_tv", "trunk"))."""
    return ".".join(key) if isinstance(key, tuple) else key


def _value(metrics: dict, key) -> float | None:
    v = metrics.get(key[0], {}).get(key[1]) if isinstance(key, tuple) else metrics.get(key)
    return None if v is None else float(v)


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.fmean(vals) if vals else None


def ensure_sequence(data_root: Path, preset: str, frames: int, val_frames: int, width: int, height: int) -> Path:
    path = Path(data_root) / f"{preset}_{frames}x{val_frames}_{width}x{height}"
    info_path = path / "sequence.yaml"
    if info_path.is_file() and read_yaml(info_path).get("complete") is True:
        return path
    generate(preset, path, frames=frames, val_frames=val_frames, width=width, height=height, overwrite=True,
             progress=False)
    return path


def _interval(runs_a: list[RunResult], runs_b: list[RunResult], metric: str, metric_b: str | None = None) -> str:
    """" [low, high]", the 95 % paired bootstrap interval of the difference of means B - A; "" when a
    run has no records, lacks the group, or the runs' frames differ."""
    if not runs_a or not runs_b or any(r.records is None for r in runs_a + runs_b):
        return ""
    try:
        iv = compare([r.records for r in runs_a], [r.records for r in runs_b], metric, metric_b, RESAMPLES, seed=0)
    except (RecordsMissing, FramesDoNotPair, ValueError):
        return ""
    return f" [{format_metric(iv.low, signed=True)}, {format_metric(iv.high, signed=True)}]"


def _sd(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.stdev(vals) if len(vals) > 1 else None


def _difference_cell(delta: float | None, sd: float | None, interval: str) -> str:
    """"+0.012 [+0.004, +0.020]*": the difference, its interval, * beyond 3 sd of the repeats."""
    if delta is None:
        return "—"
    effect = "*" if sd is not None and abs(delta) > 3 * sd else ""
    return format_metric(delta, signed=True) + interval + effect


LEGEND = (f"Δ: difference of means; [ ]: its 95 % paired bootstrap interval over the evaluated frames "
          f"({RESAMPLES} resamples, frames drawn jointly for all runs compared); *: beyond 3 sd of the "
          "repeats.")


def ablation_table(by_variant: dict[str, list[RunResult]]) -> str:
    head = "| variant | " + " | ".join(c for c, _ in ABLATION_COLUMNS) + " | runs |"
    lines = [head, "|" + "---|" * (len(ABLATION_COLUMNS) + 2)]
    full = by_variant.get("full", [])
    base = {c: _mean([_value(r.metrics, key) for r in full]) for c, key in ABLATION_COLUMNS}
    sd = {c: _sd([_value(r.metrics, key) for r in full]) for c, key in ABLATION_COLUMNS}
    if full:
        lines.append("| full | " + " | ".join(format_metric(base[c]) for c, _ in ABLATION_COLUMNS) + f" | {len(full)} |")
        if len(full) > 1:
            lines.append("| sd | " + " | ".join(format_metric(sd[c]) for c, _ in ABLATION_COLUMNS) + " | |")
    for variant, runs in by_variant.items():
        if variant == "full":
            continue
        cells = []
        for c, key in ABLATION_COLUMNS:
            v = _mean([_value(r.metrics, key) for r in runs])
            delta = None if v is None or base[c] is None else v - base[c]
            interval = "" if delta is None else _interval(full, runs, _metric_name(key))
            cells.append(_difference_cell(delta, sd[c], interval))
        lines.append(f"| {variant} (Δ to full) | " + " | ".join(cells) + f" | {len(runs)} |")
    return "\n".join(lines)


def preset_table(by_preset: dict[str, list[RunResult]]) -> str:
    lines = ["| sequence | " + " | ".join(c for c, _ in PRESET_COLUMNS) + " | fused − naive (Δ) | runs |",
             "|" + "---|" * (len(PRESET_COLUMNS) + 3)]
    naive, fused = "cloud_struct_miou_naive", "cloud_struct_miou_fused"
    for preset, runs in by_preset.items():
        cells = [format_metric(_mean([_value(r.metrics, key) for r in runs])) for _, key in PRESET_COLUMNS]
        gains = [None if r.metrics.get(naive) is None or r.metrics.get(fused) is None
                 else float(r.metrics[fused]) - float(r.metrics[naive]) for r in runs]
        delta = _mean(gains)
        interval = "" if delta is None else _interval(runs, runs, naive, fused)
        cells.append(_difference_cell(delta, _sd(gains), interval))
        lines.append(f"| {preset} | " + " | ".join(cells) + f" | {len(runs)} |")
    return "\n".join(lines)


def plan_study(out: Path, study: str, repeats: int, data_root: Path, frames: int, val_frames: int, width: int,
               height: int, variants: tuple[str, ...], presets: tuple[str, ...],
               variant_repeats: int | None = None) -> list[PlannedRun]:
    """Every run of the study, in table order; generates the sequences it needs (once, shared by path).
    Each row runs `repeats` times, an ablation variant other than the full system `variant_repeats`
    times (default `repeats`)."""
    if study == "ablations":
        rows = [("pear_harvesting", v) for v in variants]
    elif study == "presets":
        rows = [(p, "full") for p in presets]
    else:
        raise ValueError(f"study must be 'ablations' or 'presets', got {study!r}")
    sequences = {p: ensure_sequence(data_root, p, frames, val_frames, width, height) for p in dict.fromkeys(p for p, _ in rows)}
    def runs_of(variant: str) -> int:
        return repeats if variant == "full" or variant_repeats is None else variant_repeats

    return [PlannedRun(v if study == "ablations" else p, p, v, k, sequences[p], out / study / p / v / f"seed{k}")
            for p, v in rows for k in range(runs_of(v))]


def _results(planned: list[PlannedRun]) -> dict[str, list[RunResult]]:
    """The finished runs by table row (in plan order); a run without records keeps its metrics."""
    by_row: dict[str, list[RunResult]] = {r.row: [] for r in planned}
    for r in planned:
        if r.finished:
            try:
                records = FrameRecords.load(r.run_dir)
            except RecordsMissing:
                records = None
            by_row[r.row].append(RunResult(json.loads((r.run_dir / "metrics.json").read_text()), records))
    return by_row


@dataclass
class StudyResult:
    table: str
    summary: StudySummary


def run_experiments(out, study: str, cfg: RunConfig, opts: RunOptions, *, repeats: int = 1,
                    variant_repeats: int | None = None,
                    data_root=Path("data/experiments"), frames: int = 150, val_frames: int = 75,
                    width: int = 480, height: int = 300, variants: tuple[str, ...] = ABLATIONS,
                    presets: tuple[str, ...] = tuple(PRESETS), runner: StudyRunner | None = None,
                    log: Callable[[str], None] | None = None) -> StudyResult:
    """Run a study ("ablations" on pear harvesting, or "presets") with `runner` (default: one run
    after another in this process), write out/<study>.md from the finished runs; returns the table
    and the runs' summary."""
    out = Path(out)
    if opts.steps_per_keyframe is None:
        raise ValueError("experiments compare runs: use the deterministic schedule (steps_per_keyframe)")
    runner = runner or StudyRunner()
    if runner.ray_address is not None:
        require_ray()                  # before any sequence is generated
    planned = plan_study(out, study, repeats, Path(data_root), frames, val_frames, width, height, variants, presets,
                         variant_repeats)
    summary = run_study(planned, cfg, opts, runner, log)
    by_row = _results(planned)
    if study == "ablations":
        table, title = ablation_table(by_row), "Ablations (paper Table IV) on pear harvesting"
    else:
        table, title = preset_table(by_row), "Full-route results per preset (paper Table II columns)"
    runs = f"{repeats} repeat(s) per row (mapper seeds 0..{repeats - 1})"
    if study == "ablations" and variant_repeats is not None and variant_repeats != repeats:
        runs = f"the full system {repeats} time(s), each variant {variant_repeats} (mapper seeds from 0)"
    text = (f"# {title}\n\n{runs}, "
            f"{opts.steps_per_keyframe} steps per keyframe, sequences {frames}+{val_frames} frames at "
            f"{width}x{height}.\n\n{table}\n\n{LEGEND}\n")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{study}.md", text)
    return StudyResult(table, summary)
