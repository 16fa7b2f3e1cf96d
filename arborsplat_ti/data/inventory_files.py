"""The orchard inventory's three CSV tables: trees.csv, fruit.csv, posts.csv.

One format for both writers: a run's inventory (`arborsplat_ti.inventory`, in the run folder) and
the generator's ground truth (`<sequence>/ground_truth/`), so the evaluation compares like with
like. World frame, metres; one header line, then one row per object (docs/dataset.md):

- trees.csv: `tree_id, row, trunk_x, trunk_y, trunk_z` (foot of the trunk on the ground),
  `trunk_diameter_m` (at `TRUNK_DIAMETER_HEIGHT_M` above the foot), `trunk_height_m` (foot to
  the first scaffold branch), `tree_height_m` (foot to the top), `canopy_volume_m3` (convex hull
  of the crown's surface), `fruit_count` (fruit hanging on the tree);
- fruit.csv: `x, y, z` (centre), `diameter_m`, `tree_id` (-1: none), `fallen` (1: lying on the ground);
- posts.csv: `post_id, row, x, y, z` (foot on the ground), `height_m` (above the ground).
"""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from .formats import DatasetError, atomic_write_text

GROUND_TRUTH_DIR = "ground_truth"   # the generator's tables, in the sequence folder
TRUNK_DIAMETER_HEIGHT_M = 0.3   # where the trunk diameter is given: above the root flare, below any branch

TABLES = {
    "trees": ("tree_id", "row", "trunk_x", "trunk_y", "trunk_z", "trunk_diameter_m", "trunk_height_m",
              "tree_height_m", "canopy_volume_m3", "fruit_count"),
    "fruit": ("x", "y", "z", "diameter_m", "tree_id", "fallen"),
    "posts": ("post_id", "row", "x", "y", "z", "height_m"),
}
INTEGER_COLUMNS = {"tree_id", "row", "fruit_count", "fallen", "post_id"}
FILE_NAMES = {name: f"{name}.csv" for name in TABLES}

Table = dict[str, np.ndarray]   # column name -> (N,) array: int64 for INTEGER_COLUMNS, float64 otherwise


def empty_table(name: str) -> Table:
    return {c: np.zeros(0, np.int64 if c in INTEGER_COLUMNS else np.float64) for c in TABLES[name]}


def make_table(name: str, **columns) -> Table:
    """A table of `name` from its columns (array-likes of equal length); ValueError on a missing,
    unknown or ragged column."""
    want = TABLES[name]
    if set(columns) != set(want):
        raise ValueError(f"{name} table needs columns {want}, got {tuple(columns)}")
    out = {c: np.asarray(columns[c], np.int64 if c in INTEGER_COLUMNS else np.float64).reshape(-1) for c in want}
    if len({len(v) for v in out.values()}) > 1:
        raise ValueError(f"{name} table: columns of different lengths {[len(v) for v in out.values()]}")
    return out


def table_length(table: Table) -> int:
    return len(next(iter(table.values())))


def write_table(path: os.PathLike | str, name: str, table: Table) -> None:
    """One table as CSV (atomically): integers as integers, lengths to 0.1 mm."""
    cols = TABLES[name]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for i in range(table_length(table)):
        w.writerow([int(table[c][i]) if c in INTEGER_COLUMNS else f"{table[c][i]:.4f}" for c in cols])
    atomic_write_text(path, buf.getvalue())


def read_table(path: os.PathLike | str, name: str) -> Table:
    """A table written by `write_table`; DatasetError naming the file if missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    rows = list(csv.reader(path.read_text().splitlines()))
    cols = TABLES[name]
    if not rows or tuple(rows[0]) != cols:
        raise DatasetError(path, f"expected the header {','.join(cols)}, got {','.join(rows[0]) if rows else 'nothing'}")
    try:
        values = {c: [(int if c in INTEGER_COLUMNS else float)(r[k]) for r in rows[1:]] for k, c in enumerate(cols)}
    except (ValueError, IndexError) as exc:
        raise DatasetError(path, f"malformed row ({exc})") from None
    return make_table(name, **values)


def write_inventory(folder: os.PathLike | str, tables: dict[str, Table]) -> None:
    """trees.csv, fruit.csv and posts.csv into `folder`."""
    for name in TABLES:
        write_table(Path(folder) / FILE_NAMES[name], name, tables[name])


def read_inventory(folder: os.PathLike | str) -> dict[str, Table]:
    return {name: read_table(Path(folder) / FILE_NAMES[name], name) for name in TABLES}
