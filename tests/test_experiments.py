"""The experiment tables (arborsplat_ti.experiments): Table IV as changes from the full system's
mean with its sd, variants without a semantic field shown as — ; the preset table as means."""
from __future__ import annotations

import pytest

from arborsplat_ti.experiments import ablation_table, preset_table


def _metrics(tv, trunk, psnr, ho=0.4):
    return {"struct_miou_tv": tv, "iou_tv": {"trunk": trunk}, "struct_miou_ho": ho,
            "iou_ho": {"canopy": 0.5, "trellis": None}, "psnr_train_db": psnr}


def _row(table: str, name: str) -> list[str]:
    (line,) = [ln for ln in table.splitlines() if ln.startswith(f"| {name}")]
    return [c.strip() for c in line.strip("|").split("|")]


def test_ablation_table_rows_are_changes_from_the_full_mean():
    full = [_metrics(0.70, 0.50, 21.0), _metrics(0.72, 0.54, 22.0)]
    table = ablation_table({
        "full": full,
        "no-height-prior": [_metrics(0.66, 0.40, 21.6)],
        "no-sem-loss": [{"struct_miou_tv": None, "iou_tv": {}, "struct_miou_ho": None, "iou_ho": {},
                         "psnr_train_db": 22.5}],
    })
    full_row = _row(table, "full")
    assert full_row[1:3] == ["0.710", "0.520"] and full_row[-1] == "2"
    sd = _row(table, "sd")
    assert float(sd[1]) == pytest.approx(0.0141, abs=1e-3) and sd[5] == "—"   # trellis never measured
    nhp = _row(table, "no-height-prior")
    assert nhp[1:3] == ["-0.050", "-0.120"] and float(nhp[6]) == pytest.approx(0.1)
    nsl = _row(table, "no-sem-loss")
    assert nsl[1:6] == ["—"] * 5 and float(nsl[6]) == pytest.approx(1.0)


def test_preset_table_means_over_repeats():
    runs = [{"ate_train_m": 0.02, "miou_tv": 0.7}, {"ate_train_m": 0.04, "miou_tv": 0.8}]
    row = _row(preset_table({"pear_harvesting": runs}), "pear_harvesting")
    assert float(row[1]) == pytest.approx(0.03) and float(row[5]) == pytest.approx(0.75)
    assert row[2] == "—" and row[-1] == "2"
