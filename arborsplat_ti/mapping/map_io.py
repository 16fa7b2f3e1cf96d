"""Map files: the standard 3DGS PLY with semantic logits, and resumable checkpoints.

PLY (ARCHITECTURE "Map files", INRIA `gaussian_model.py`): one binary little-endian `vertex`
element of float32 properties `x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`
followed by `sem_0..sem_5`: normals zero, `f_dc` the DC SH coefficients (colour = 0.5 + C0 f_dc),
`f_rest` channel-major (all R coefficients, then G, then B), logit opacity, log scales, quaternion
w first, unnormalized. Viewers expect 0 or all 45 `f_rest`, so degrees 1 and 2 are written padded
to 45 with zeros and the true degree is kept in a header comment (`arborsplat sh_degree D`).
A PLY without `sem_*` (from another 3DGS tool) loads with zero logits.

Every Gaussian is written, active and dormant; values go through float32 unchanged, so writing and
reading back is exact. The checkpoint (torch.save, tensors and plain types only, so
`torch.load(weights_only=True)` reads it) holds what the PLY lacks: Adam moments and counters, the
active/dormant partition, ids, loss weights, RNG state and the mapper's progress.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData

from ..classes import NUM_CLASSES
from ..data.formats import DatasetError, atomic_writer
from .gaussians import FIELDS, GaussianStore, Rows, row_shapes
from .sh import num_rest

PLY_REST = 45  # f_rest properties written for any SH degree > 0


def ply_columns(rows: Rows, sh_degree: int) -> dict[str, np.ndarray]:
    """Rows -> the PLY's named float32 columns, in file order."""
    f = {k: v.detach().cpu().to(torch.float32).numpy() for k, v in rows.fields.items()}
    n = f["means"].shape[0]
    cols: dict[str, np.ndarray] = {}
    for i, a in enumerate("xyz"):
        cols[a] = f["means"][:, i]
    for a in ("nx", "ny", "nz"):
        cols[a] = np.zeros(n, np.float32)
    for i in range(3):
        cols[f"f_dc_{i}"] = f["sh_dc"][:, i]
    k = num_rest(sh_degree)
    if k:
        per = PLY_REST // 3
        rest = np.zeros((n, 3, per), np.float32)
        rest[:, :, :k] = f["sh_rest"].transpose(0, 2, 1)
        for j, col in enumerate(rest.reshape(n, PLY_REST).T):
            cols[f"f_rest_{j}"] = col
    cols["opacity"] = f["opacity_logits"]
    for i in range(3):
        cols[f"scale_{i}"] = f["log_scales"][:, i]
    for i in range(4):
        cols[f"rot_{i}"] = f["quats"][:, i]
    for i in range(f["sem_logits"].shape[1]):
        cols[f"sem_{i}"] = f["sem_logits"][:, i]
    return cols


def write_map_ply(path, row_sets: Iterable[Rows], n: int, sh_degree: int) -> None:
    """Write `n` Gaussians given as consecutive row sets (e.g. the store's active set and dormant
    blocks) as a binary little-endian PLY, one set in memory at a time."""
    names = None
    with atomic_writer(path) as f:
        for rows in row_sets:
            cols = ply_columns(rows, sh_degree)
            if names is None:
                names = list(cols)
                f.write(_ply_header(names, n, sh_degree))
            arr = np.empty(len(cols["x"]), dtype=[(k, "<f4") for k in names])
            for k, v in cols.items():
                arr[k] = v
            f.write(arr.tobytes())
            n -= len(arr)
        if n:
            raise ValueError(f"write_map_ply: the row sets do not hold the announced count (off by {n})")


def _ply_header(names: list[str], n: int, sh_degree: int) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment arborsplat sh_degree {sh_degree}",
             "comment 3D Gaussian Splatting map with semantic logits sem_*", f"element vertex {n}",
             *(f"property float {k}" for k in names), "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def read_map_ply(path) -> tuple[Rows, int]:
    """PLY -> (Rows with fields only, SH degree). Raises DatasetError on a malformed file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        ply = PlyData.read(str(path))
        data = ply["vertex"].data
    except Exception as exc:
        raise DatasetError(path, f"unreadable or truncated PLY ({exc})") from exc
    names = data.dtype.names or ()
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + [f"scale_{i}" for i in range(3)] + [
        f"rot_{i}" for i in range(4)]
    missing = [p for p in need if p not in names]
    if missing:
        raise DatasetError(path, f"not a 3DGS PLY: lacks {missing}")
    n_rest = sum(1 for p in names if p.startswith("f_rest_"))
    degree = None
    for c in ply.comments:
        if c.startswith("arborsplat sh_degree "):
            degree = int(c.split()[-1])
    if degree is None:
        by_count = {0: 0, 9: 1, 24: 2, 45: 3}
        if n_rest not in by_count:
            raise DatasetError(path, f"{n_rest} f_rest properties: not an SH layout")
        degree = by_count[n_rest]
    k = num_rest(degree)
    if k and n_rest % 3:
        raise DatasetError(path, f"{n_rest} f_rest properties: not 3 channels")
    col = lambda p: np.asarray(data[p], dtype=np.float32)  # noqa: E731
    n = len(data)
    fields = {
        "means": np.stack([col("x"), col("y"), col("z")], 1),
        "log_scales": np.stack([col(f"scale_{i}") for i in range(3)], 1),
        "quats": np.stack([col(f"rot_{i}") for i in range(4)], 1),
        "opacity_logits": col("opacity"),
        "sh_dc": np.stack([col(f"f_dc_{i}") for i in range(3)], 1),
    }
    if k:
        rest = np.stack([col(f"f_rest_{j}") for j in range(n_rest)], 1).reshape(n, 3, n_rest // 3)
        fields["sh_rest"] = np.ascontiguousarray(rest[:, :, :k].transpose(0, 2, 1))
    else:
        fields["sh_rest"] = np.zeros((n, 0, 3), np.float32)
    sem = sorted((p for p in names if p.startswith("sem_")), key=lambda p: int(p[4:]))
    fields["sem_logits"] = (np.stack([col(p) for p in sem], 1) if sem else np.zeros((n, NUM_CLASSES), np.float32))
    rows = Rows({k2: torch.from_numpy(np.ascontiguousarray(v)) for k2, v in fields.items()}, {}, {},
                torch.arange(n, dtype=torch.int64))
    return rows, degree


def save_map(path, store: GaussianStore) -> int:
    """Write every Gaussian of the store (active, then dormant) as a map PLY; returns the count."""
    write_map_ply(path, store.row_sets(), len(store), store.sh_degree)
    return len(store)


def load_map(path, device="cpu", voxel_size_m: float = 0.1) -> GaussianStore:
    """A store holding the map PLY's Gaussians in its dormant set (no optimizer), for rendering."""
    rows, degree = read_map_ply(path)
    n_cls = rows.fields["sem_logits"].shape[1]
    store = GaussianStore(torch.device(device), sh_degree=degree, num_classes=n_cls, lrs={},
                          voxel_size_m=voxel_size_m)
    shapes = row_shapes(degree, n_cls)
    for name in FIELDS:
        if tuple(rows.fields[name].shape[1:]) != shapes[name]:
            raise DatasetError(path, f"{name} has shape {tuple(rows.fields[name].shape)}")
    store.load_rows(rows)
    return store


def save_checkpoint(path, state: dict) -> None:
    """torch.save through a temporary file and a rename (an interrupted save leaves the old one)."""
    with atomic_writer(path) as f:      # streamed: no second copy of the state in memory
        torch.save(state, f)


def load_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "checkpoint is missing")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several kinds on a truncated or foreign file
        raise DatasetError(path, f"unreadable checkpoint ({type(exc).__name__}); remove it to start "
                                 "afresh") from None
