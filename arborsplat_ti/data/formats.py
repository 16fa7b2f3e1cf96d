"""File contracts of the orchard dataset layout (shared/ARCHITECTURE.md, "Dataset layout").

Each reader raises `DatasetError` naming the file and what is wrong; each writer writes to a
temporary name in the same folder and renames, so an interrupted run never leaves a half file.
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import yaml
from plyfile import PlyData, PlyElement

_STAMP_RE = re.compile(r"^(\d+)-(\d{9})$")


class DatasetError(RuntimeError):
    """A sequence file or folder is missing or malformed; the message names it."""

    def __init__(self, path: os.PathLike | str, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):       # pickled by its two arguments: it travels from worker processes
        return DatasetError, (self.path, self.problem)


# --------------------------------------------------------------------------------------------
# Stamps: nanoseconds split as in ROS, "<sec>-<nsec>" with nsec zero-padded to 9 digits.
# --------------------------------------------------------------------------------------------
def stamp_name(stamp_ns: int) -> str:
    """1700000000000500000 -> '1700000000-000500000'."""
    if stamp_ns < 0:
        raise ValueError(f"negative stamp {stamp_ns}")
    return f"{stamp_ns // 1_000_000_000}-{stamp_ns % 1_000_000_000:09d}"


def parse_stamp(name: str) -> int:
    """'1700000000-000500000' (file stem) -> nanoseconds; ValueError if malformed."""
    m = _STAMP_RE.match(name)
    if not m:
        raise ValueError(f"not a <sec>-<nsec> stamp: {name!r}")
    return int(m.group(1)) * 1_000_000_000 + int(m.group(2))


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_writer(path: os.PathLike | str) -> Iterator[BinaryIO]:
    """A binary file that becomes `path` only when the block ends without an error: written
    through a temporary file in the same folder and a rename. A full disk or a folder that cannot
    be written is a DatasetError naming the file; the old file, if any, stays as it was."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            yield f
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise DatasetError(path, f"cannot be written ({exc.strerror or exc})") from None
        raise


def atomic_write_bytes(path: os.PathLike | str, data: bytes) -> None:
    """Write `data` to `path` at once (see atomic_writer)."""
    with atomic_writer(path) as f:
        f.write(data)


def atomic_write_text(path: os.PathLike | str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _encode_png(path: Path, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise DatasetError(path, "PNG encoding failed")
    return buf.tobytes()


def _read_image(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise DatasetError(path, "unreadable or truncated image")
    if data[:2].tobytes() == b"\xff\xd8":     # libjpeg decodes damaged data with only a warning
        damage = jpeg_damage(data)
        if damage:
            raise DatasetError(path, f"corrupt JPEG data ({damage})")
    return image


# Markers that may follow the entropy-coded data of a scan: tables, frame headers, the next scan,
# restart interval, comments and application data, the end of the image.
_JPEG_NEXT_MARKERS = frozenset([*range(0xC0, 0xC8), *range(0xC9, 0xD0), 0xD9, 0xDA, 0xDB, 0xDC, 0xDD,
                                *range(0xE0, 0xF0), 0xFE])


def jpeg_damage(data: np.ndarray) -> str | None:
    """What is wrong with a JPEG's marker structure, or None: the checks libjpeg only warns about
    ("Corrupt JPEG data"). In entropy-coded data every 0xFF byte is stuffing (0xFF 0x00), a
    restart marker (0xD0-0xD7, in sequence) or fill, up to the marker that ends the scan; foreign
    bytes in the middle of a file break this almost surely. (N,) uint8 file bytes."""
    n, i, scans = len(data), 2, 0
    while i + 1 < n:
        if data[i] != 0xFF:
            return f"no marker at byte {i}"
        marker = int(data[i + 1])
        if marker == 0xFF:                        # fill byte before a marker
            i += 1
            continue
        if marker == 0xD9:
            return None if scans else "end of image before any scan"
        if i + 3 >= n:
            return "premature end of file"
        length = int(data[i + 2]) << 8 | int(data[i + 3])
        i += 2 + length
        if marker != 0xDA:
            continue
        scans += 1                                # entropy-coded data follows the scan header
        seg = data[i:]
        ff = np.flatnonzero(seg[:-1] == 0xFF)
        follower = seg[ff + 1]
        ends = np.flatnonzero((follower != 0x00) & (follower != 0xFF) & ((follower < 0xD0) | (follower > 0xD7)))
        if not len(ends):
            return "premature end of data segment"
        restarts = follower[:ends[0]][(follower[:ends[0]] >= 0xD0) & (follower[:ends[0]] <= 0xD7)].astype(int)
        if len(restarts) and np.any(np.diff(restarts) % 8 != 1):
            return "restart markers out of sequence"
        end = int(ff[ends[0]])
        if int(seg[end + 1]) not in _JPEG_NEXT_MARKERS:
            return f"invalid marker 0x{int(seg[end + 1]):02X} in the data of scan {scans}"
        i += end
    return "premature end of file"


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------
def write_rgb(path, rgb: np.ndarray, quality: int = 95) -> None:
    """(H, W, 3) uint8 RGB -> JPEG (or lossless PNG when the path ends in .png)."""
    path = Path(path)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if path.suffix.lower() == ".png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise DatasetError(path, "image encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def read_rgb(path) -> np.ndarray:
    """JPEG/PNG -> (H, W, 3) uint8 RGB."""
    path = Path(path)
    image = _read_image(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_depth(path, depth_m: np.ndarray, depth_scale_m: float) -> None:
    """(H, W) float metres (0 or non-finite = invalid) -> uint16 PNG in `depth_scale_m` units."""
    path = Path(path)
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0.0) / depth_scale_m
    d = np.where(d > 65535, 0, np.round(d)).astype(np.uint16)  # beyond the range: invalid
    atomic_write_bytes(path, _encode_png(path, d))


def read_depth(path, depth_scale_m: float) -> np.ndarray:
    """uint16 PNG -> (H, W) float32 metres, 0 = invalid."""
    path = Path(path)
    d = _read_image(path, cv2.IMREAD_UNCHANGED)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(path, f"expected a single-channel uint16 PNG, got {d.dtype} with shape {d.shape}")
    return d.astype(np.float32) * np.float32(depth_scale_m)


def encode_mono_inverse_depth(inv_depth: np.ndarray) -> np.ndarray:
    """(H, W) relative inverse depth, >= 0, 0 = no value (sky) -> (H, W) uint16 scaled to the full
    range: the frame's largest value -> 65535, values -> 1..65535, 0 stays 0 (the PNG's content)."""
    v = np.where(np.isfinite(inv_depth) & (inv_depth > 0), inv_depth, 0.0)
    top = float(v.max()) if v.size else 0.0
    q = np.zeros(v.shape, np.uint16)
    if top > 0:
        # 1..65535 for values, 0 reserved for "no value"; the affine is unknown anyway.
        q = np.where(v > 0, np.clip(np.round(v / top * 65534.0) + 1, 1, 65535), 0).astype(np.uint16)
    return q


def write_mono_inverse_depth(path, inv_depth: np.ndarray) -> None:
    """(H, W) relative inverse depth, >= 0, 0 = no value (sky) -> uint16 PNG (`encode_mono_inverse_depth`)."""
    path = Path(path)
    atomic_write_bytes(path, _encode_png(path, encode_mono_inverse_depth(inv_depth)))


def read_mono_inverse_depth(path) -> np.ndarray:
    """uint16 PNG -> (H, W) float32 relative inverse depth (larger = nearer), 0 = no value."""
    path = Path(path)
    d = _read_image(path, cv2.IMREAD_UNCHANGED)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise DatasetError(path, f"expected a single-channel uint16 PNG, got {d.dtype} with shape {d.shape}")
    return d.astype(np.float32)


def write_labels(path, labels: np.ndarray) -> None:
    """(H, W) uint8 class ids (0-5, 255 ignore) -> PNG."""
    path = Path(path)
    atomic_write_bytes(path, _encode_png(path, labels.astype(np.uint8)))


def read_labels(path) -> np.ndarray:
    path = Path(path)
    lab = _read_image(path, cv2.IMREAD_UNCHANGED)
    if lab.dtype != np.uint8 or lab.ndim != 2:
        raise DatasetError(path, f"expected a single-channel uint8 PNG, got {lab.dtype} with shape {lab.shape}")
    bad = (lab > 5) & (lab != 255)
    if bad.any():
        raise DatasetError(path, f"label values outside 0-5/255: {np.unique(lab[bad])[:5].tolist()}")
    return lab


def write_segmenter_scores(path, scores: np.ndarray) -> None:
    """(5, h, w) scores in [0, 1] for classes 1-5 (ground, canopy, trunk, trellis, fruit) -> .npz."""
    path = Path(path)
    if scores.ndim != 3 or scores.shape[0] != 5:
        raise ValueError(f"segmenter scores must be (5, h, w), got {scores.shape}")
    buf = io.BytesIO()
    np.savez_compressed(buf, scores=np.clip(scores, 0, 1).astype(np.float16))
    atomic_write_bytes(path, buf.getvalue())


def read_segmenter_scores(path) -> np.ndarray:
    """.npz -> (5, h, w) float32 scores in [0, 1]."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        with np.load(path) as z:
            scores = z["scores"].astype(np.float32)
    except Exception as exc:  # zipfile/pickle/key errors all mean the same to the user
        raise DatasetError(path, f"unreadable segmenter scores ({exc})") from exc
    if scores.ndim != 3 or scores.shape[0] != 5:
        raise DatasetError(path, f"'scores' must be (5, h, w), got {scores.shape}")
    if not np.isfinite(scores).all():
        raise DatasetError(path, "'scores' contains NaN or inf")
    # float16 storage rounds values near 1 by up to 1e-3 (docs/dataset.md: scores lie in [0, 1])
    if scores.min() < 0.0 or scores.max() > 1.0 + 1e-3:
        raise DatasetError(path, f"'scores' must lie in [0, 1], got {scores.min():g} to {scores.max():g}")
    return scores


# --------------------------------------------------------------------------------------------
# Point clouds (binary little-endian PLY)
# --------------------------------------------------------------------------------------------
def write_ply(path, columns: dict[str, np.ndarray], element: str = "vertex") -> None:
    """Write named 1-D columns (equal length) as one PLY element, binary little-endian."""
    path = Path(path)
    n = len(next(iter(columns.values()))) if columns else 0
    arr = np.empty(n, dtype=[(k, v.dtype.str) for k, v in columns.items()])
    for k, v in columns.items():
        if len(v) != n:
            raise ValueError(f"PLY column {k!r} has {len(v)} rows, expected {n}")
        arr[k] = v
    buf = io.BytesIO()
    PlyData([PlyElement.describe(arr, element)], text=False, byte_order="<").write(buf)
    atomic_write_bytes(path, buf.getvalue())


def read_ply(path, required: tuple[str, ...] = ("x", "y", "z"), element: str = "vertex") -> dict[str, np.ndarray]:
    """PLY -> dict of columns; DatasetError if missing, truncated, or lacking `required` properties."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        ply = PlyData.read(str(path))
        data = ply[element].data
    except Exception as exc:
        raise DatasetError(path, f"unreadable or truncated PLY ({exc})") from exc
    names = data.dtype.names or ()
    missing = [r for r in required if r not in names]
    if missing:
        raise DatasetError(path, f"PLY element {element!r} lacks properties {missing}; has {list(names)}")
    return {k: np.asarray(data[k]) for k in names}


def write_lidar_scan(path, points: np.ndarray, intensity: np.ndarray, t: np.ndarray) -> None:
    """LiDAR scan: (N,3) sensor-frame points [m], (N,) intensity, (N,) seconds from sweep start."""
    write_ply(path, {
        "x": points[:, 0].astype(np.float32), "y": points[:, 1].astype(np.float32),
        "z": points[:, 2].astype(np.float32), "intensity": intensity.astype(np.float32),
        "t": t.astype(np.float32),
    })


def write_stereo_points(path, points: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Stereo points (M,3) in the camera frame [m], optional (M,3) uint8 colours."""
    cols = {"x": points[:, 0].astype(np.float32), "y": points[:, 1].astype(np.float32),
            "z": points[:, 2].astype(np.float32)}
    if rgb is not None:
        cols.update(red=rgb[:, 0].astype(np.uint8), green=rgb[:, 1].astype(np.uint8), blue=rgb[:, 2].astype(np.uint8))
    write_ply(path, cols)


# --------------------------------------------------------------------------------------------
# Poses (one header line, then ts,x,y,z,qx,qy,qz,qw; T_world_robot) and YAML
# --------------------------------------------------------------------------------------------
POSE_HEADER = "ts,x,y,z,qx,qy,qz,qw"


def write_pose_csv(path, stamps_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray) -> None:
    rows = [POSE_HEADER]
    for t, p, q in zip(stamps_s, xyz, quat_xyzw):
        rows.append(f"{t:.9f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f},{q[3]:.9f}")
    atomic_write_text(path, "\n".join(rows) + "\n")


def read_pose_csv(path) -> np.ndarray:
    """-> (K, 8) float64 rows ts,x,y,z,qx,qy,qz,qw; DatasetError if malformed or non-finite."""
    path = Path(path)
    try:
        lines = path.read_text().strip().splitlines()
    except OSError as exc:
        raise DatasetError(path, f"unreadable pose file ({exc})") from exc
    if len(lines) < 2:
        raise DatasetError(path, "pose file has no data row (expected a header line, then ts,x,y,z,qx,qy,qz,qw)")
    rows = []
    for k, line in enumerate(lines[1:], start=2):
        parts = line.split(",")
        if len(parts) != 8:
            raise DatasetError(path, f"line {k}: expected 8 comma-separated values, got {len(parts)}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise DatasetError(path, f"line {k}: not a number in {line!r}") from None
    arr = np.array(rows, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise DatasetError(path, "pose contains NaN or inf")
    qn = np.linalg.norm(arr[:, 4:8], axis=1)
    if (np.abs(qn - 1.0) > 1e-3).any():
        raise DatasetError(path, f"quaternion not unit length (norm {qn.min():.4f}..{qn.max():.4f})")
    return arr


def write_yaml(path, data: dict) -> None:
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def read_yaml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DatasetError(path, f"invalid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise DatasetError(path, "expected a YAML mapping at the top level")
    return data
