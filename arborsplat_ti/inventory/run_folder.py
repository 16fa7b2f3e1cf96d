"""The inventory of a run folder: RUN/semantic_cloud.ply (+ RUN/map.ply) -> RUN/inventory/*.csv."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.formats import DatasetError
from ..data.inventory_files import Table, read_inventory, write_inventory
from ..fusion.records import SemanticCloudPoints
from ..mapping.map_io import read_map_ply
from .build import LabelledPoints, build_inventory
from .config import InventoryConfig

INVENTORY_DIR = "inventory"       # in the run folder: trees.csv, fruit.csv, posts.csv
CLOUD_VOXEL_M = 0.10              # the semantic cloud's grid (FusionConfig.voxel_size_m)
GAUSSIAN_SPACING_M = 0.02         # typical distance between neighbouring Gaussian centres on a surface
GAUSSIAN_MIN_OPACITY = 0.5        # fainter Gaussians are not taken as surfaces


def gaussian_points(map_path: Path) -> LabelledPoints:
    """The map's opaque Gaussian centres with the argmax of their semantic logits."""
    rows, _ = read_map_ply(map_path)
    f = rows.fields
    if "sem_logits" not in f or f["sem_logits"].shape[1] == 0:
        raise DatasetError(map_path, "the map has no semantic logits (a run without semantics)")
    opaque = 1.0 / (1.0 + np.exp(-np.asarray(f["opacity_logits"], np.float64))) >= GAUSSIAN_MIN_OPACITY
    labels = np.asarray(f["sem_logits"]).argmax(axis=1).astype(np.uint8)
    return LabelledPoints(np.asarray(f["means"], np.float64)[opaque], labels[opaque], GAUSSIAN_SPACING_M)


def run_inventory(run_dir, cfg: InventoryConfig = InventoryConfig(), voxel_size_m: float = CLOUD_VOXEL_M,
                  viewpoints: np.ndarray | None = None) -> dict[str, Table]:
    """Build the run's inventory from its semantic cloud (and map.ply when there is one) and write
    RUN/inventory/{trees,fruit,posts}.csv; DatasetError naming the file when one is missing or
    corrupt. `viewpoints`: (K, 2) xy of the keyframes (robot positions: a few decimetres from the
    cameras, enough to say which side a trunk was seen from)."""
    run = Path(run_dir)
    cloud = SemanticCloudPoints.from_ply(run / "semantic_cloud.ply")
    map_path = run / "map.ply"
    fine = gaussian_points(map_path) if map_path.is_file() else None
    tables = build_inventory(LabelledPoints(cloud.xyz, cloud.labels, voxel_size_m, cloud.observations), cfg, fine,
                             viewpoints)
    write_inventory(run / INVENTORY_DIR, tables)
    return tables


def read_run_inventory(run_dir) -> dict[str, Table] | None:
    """The run's inventory tables; None when the run wrote none."""
    folder = Path(run_dir) / INVENTORY_DIR
    return read_inventory(folder) if folder.is_dir() else None
