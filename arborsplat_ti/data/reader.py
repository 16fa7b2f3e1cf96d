"""Reader for the orchard sequence layout (shared/ARCHITECTURE.md, "Dataset layout").

`open_sequence(path)` checks the folder tree and the calibration up front and indexes every file
by stamp; the sensor data itself loads lazily, one scan or frame at a time, so a route of
thousands of frames costs only its index in memory. Every problem raises `DatasetError` naming the
file; optional parts that are missing are reported once per traversal with what they disable.

    seq = open_sequence("data/pear_harvesting")
    for event in seq.train.events():        # LiDAR scans and camera frames, in time order
        if isinstance(event, LidarScan): ...
        else: frame.rgb, frame.depth_m, frame.mono_inv_depth, ...
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from ..geometry import PoseInterpolator, pose_from_xyz_quat
from .calibration import Calibration, CameraCalibration
from .formats import (
    DatasetError, parse_stamp, read_depth, read_labels, read_mono_inverse_depth, read_ply,
    read_pose_csv, read_rgb, read_segmenter_scores, read_yaml,
)

log = logging.getLogger(__name__)

TRAVERSALS = ("train", "val")
POSES_DIR = Path("fixposition/odometry/poses")
LIDAR_DIR = Path("ouster/points")
CAMERAS_DIR = Path("zed_multi")

# Optional per-camera folders and what their absence disables (reported once per traversal).
OPTIONAL_CAMERA_PARTS = {
    "depth": "stereo depth images (the stereo point folder is used instead when present)",
    "point_cloud": "stereo point clouds (they are back-projected from depth/ when present)",
    "depth_anything": "monocular depth: sky detection and the fusion's overshoot gate",
    "segmenter": "precomputed segmenter scores: a live segmenter (SAM 3) is needed for labels",
    "labels": "ground-truth labels: semantic scores against ground truth",
    "depth_gt": "ground-truth depth: depth error checks",
}
# File suffixes of the optional parts (the first is the one written); the others are PNG.
PART_SUFFIXES = {"point_cloud": (".ply",), "segmenter": (".npz",)}


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LidarScan:
    """One LiDAR sweep. Points in the sensor frame; `t` seconds from the sweep start."""

    stamp_ns: int
    path: Path
    points: np.ndarray      # (N, 3) float32, metres, sensor frame
    intensity: np.ndarray   # (N,) float32
    t: np.ndarray           # (N,) float32 seconds from the start of the sweep (stamp)


@dataclass
class CameraFrame:
    """One camera frame; each image loads on first access and is checked against the calibration."""

    stamp_ns: int
    camera: CameraCalibration
    depth_scale_m: float
    paths: dict[str, Path]  # part name ("rgb", "depth", ...) -> file; absent parts are missing

    def has(self, part: str) -> bool:
        return part in self.paths

    def part_path(self, part: str) -> Path:
        """The file of `part` ("segmenter", "depth_anything", ...) of this frame: the indexed one,
        else where the layout puts it (`<camera>/<part>/<stamp>.<suffix>`, beside rgb/)."""
        if part in self.paths:
            return self.paths[part]
        rgb = self.paths["rgb"]
        return rgb.parent.parent / part / f"{rgb.stem}{PART_SUFFIXES.get(part, ('.png',))[0]}"

    def supply_mono_inv_depth(self, depth: np.ndarray) -> None:
        """Use `depth` ((H, W) uint16 as depth_anything/<stamp>.png holds it, e.g. a live Depth
        Anything) as this frame's monocular depth until `release`, as if read from its file."""
        self.__dict__["mono_inv_depth"] = np.asarray(depth).astype(np.float32)   # cached_property's slot

    def release(self) -> None:
        """Drop the loaded images, so that a long traversal holds only the frames in use."""
        for name in ("rgb", "depth_m", "stereo_points", "mono_inv_depth", "segmenter_scores",
                     "labels_gt", "depth_gt_m"):
            self.__dict__.pop(name, None)  # functools.cached_property stores values here

    def _checked(self, part: str, image: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise DatasetError(self.paths[part], f"image is {w}x{h} but calibration says "
                               f"{self.camera.width}x{self.camera.height} for {self.camera.name}")
        return image

    @cached_property
    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8."""
        return self._checked("rgb", read_rgb(self.paths["rgb"]))

    @cached_property
    def depth_m(self) -> np.ndarray | None:
        """(H, W) float32 stereo depth in metres along camera z, 0 = invalid; None if absent.

        Without a depth/ folder it is splatted from the stereo point cloud."""
        if "depth" in self.paths:
            return self._checked("depth", read_depth(self.paths["depth"], self.depth_scale_m))
        if "point_cloud" in self.paths:
            return _depth_from_points(self.stereo_points, self.camera)
        return None

    @cached_property
    def stereo_points(self) -> np.ndarray | None:
        """(M, 3) float32 stereo points in the camera frame; from point_cloud/ or back-projected from depth/."""
        if "point_cloud" in self.paths:
            cols = read_ply(self.paths["point_cloud"])
            pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
            return pts[np.isfinite(pts).all(axis=1)]
        if "depth" in self.paths:
            return backproject(self.depth_m, self.camera.K)
        return None

    @cached_property
    def mono_inv_depth(self) -> np.ndarray | None:
        """(H, W) float32 relative inverse depth (unknown affine, larger = nearer), 0 = no value (sky)."""
        if "depth_anything" not in self.paths:
            return None
        return self._checked("depth_anything", read_mono_inverse_depth(self.paths["depth_anything"]))

    @cached_property
    def segmenter_scores(self) -> np.ndarray | None:
        """(5, h, w) float32 scores of classes 1-5 in [0, 1]; (h, w) may be smaller than the image."""
        if "segmenter" not in self.paths:
            return None
        scores = read_segmenter_scores(self.paths["segmenter"])
        h, w = scores.shape[1:]
        if abs(w / h - self.camera.width / self.camera.height) > 0.02:
            raise DatasetError(self.paths["segmenter"], f"scores are {w}x{h}, not the aspect of the "
                               f"{self.camera.width}x{self.camera.height} image")
        return scores

    @cached_property
    def labels_gt(self) -> np.ndarray | None:
        """(H, W) uint8 ground-truth class ids, 255 = ignore; None if absent."""
        if "labels" not in self.paths:
            return None
        return self._checked("labels", read_labels(self.paths["labels"]))

    @cached_property
    def depth_gt_m(self) -> np.ndarray | None:
        """(H, W) float32 ground-truth depth along camera z [m], 0 = none (sky); None if absent."""
        if "depth_gt" not in self.paths:
            return None
        return self._checked("depth_gt", read_depth(self.paths["depth_gt"], self.depth_scale_m))


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth [m] -> (M, 3) float32 camera-frame points of the valid pixels (pixel centres)."""
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    x = (u + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (v + 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1).astype(np.float32)


def _depth_from_points(points: np.ndarray, cam: CameraCalibration) -> np.ndarray:
    """Nearest-point z-buffer of camera-frame points into the image: (H, W) float32, 0 = empty."""
    depth = np.zeros((cam.height, cam.width), np.float32)
    z = points[:, 2]
    ok = z > 1e-3
    u = np.floor(points[ok, 0] / z[ok] * cam.K[0, 0] + cam.K[0, 2]).astype(np.int64)
    v = np.floor(points[ok, 1] / z[ok] * cam.K[1, 1] + cam.K[1, 2]).astype(np.int64)
    z = z[ok]
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    u, v, z = u[inside], v[inside], z[inside]
    order = np.argsort(-z)  # far first, so nearer points overwrite
    depth[v[order], u[order]] = z[order]
    return depth


# --------------------------------------------------------------------------------------------
# Traversal and sequence
# --------------------------------------------------------------------------------------------
RECENT_SCANS = 32
"""Scans a traversal keeps after reading them (a 64-beam sweep is about 1-2 MB)."""


@dataclass
class Traversal:
    """One drive through the orchard (`train/` or `val/`): stamps and files, loaded on demand."""

    name: str
    root: Path
    calibration: Calibration
    pose_stamps_ns: np.ndarray                  # (P,) int64, increasing; empty without ground truth
    T_world_robot: np.ndarray                   # (P, 4, 4) float64 ground truth
    scan_files: list[tuple[int, Path]]          # (stamp, ply), time order
    frames: dict[str, list[CameraFrame]] = field(default_factory=dict)  # camera name -> frames
    missing: dict[str, str] = field(default_factory=dict)  # part -> what its absence disables
    # The scans read last, by stamp: odometry reads each scan once, and a keyframe's sweep is
    # wanted again (deskewed for the fusion and the map once the next keyframe is posed, 10-30
    # scans later), so each file is read once.
    _recent_scans: OrderedDict = field(default_factory=OrderedDict, repr=False, compare=False)
    _gt_interpolator: PoseInterpolator | None = field(default=None, repr=False, compare=False)

    @property
    def inline_frames(self) -> list[CameraFrame]:
        return self.frames[self.calibration.inline_camera.name]

    def load_scan(self, stamp_ns: int, path: Path) -> LidarScan:
        if stamp_ns in self._recent_scans:
            return self._recent_scans[stamp_ns]
        scan = self._read_scan(stamp_ns, path)
        self._recent_scans[stamp_ns] = scan
        if len(self._recent_scans) > RECENT_SCANS:
            self._recent_scans.popitem(last=False)
        return scan

    def scan_before(self, stamp_ns: int) -> LidarScan:
        """The LiDAR sweep that started last before `stamp_ns` (the first one if none did)."""
        i = max(int(np.searchsorted(self._scan_starts_ns, stamp_ns, side="right")) - 1, 0)
        return self.load_scan(*self.scan_files[i])

    @cached_property
    def _scan_starts_ns(self) -> np.ndarray:
        return np.array([s for s, _ in self.scan_files], np.int64)

    def _read_scan(self, stamp_ns: int, path: Path) -> LidarScan:
        cols = read_ply(path, required=("x", "y", "z"))
        pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
        n = len(pts)
        if "t" in cols:
            t = cols["t"].astype(np.float32)
        else:
            t = np.zeros(n, np.float32)  # no per-point time: no deskewing possible
        intensity = cols.get("intensity", np.zeros(n, np.float32)).astype(np.float32)
        finite = np.isfinite(pts).all(axis=1) & np.isfinite(t)
        return LidarScan(stamp_ns, path, pts[finite], intensity[finite], t[finite])

    def scans(self) -> Iterator[LidarScan]:
        for stamp, path in self.scan_files:
            yield self.load_scan(stamp, path)

    def events(self, cameras: tuple[str, ...] | None = None) -> Iterator[LidarScan | CameraFrame]:
        """LiDAR scans and camera frames (of `cameras`, default the inline one), in stamp order."""
        names = cameras or (self.calibration.inline_camera.name,)
        items: list[tuple[int, int, object]] = [(s, 0, p) for s, p in self.scan_files]
        for name in names:
            items += [(f.stamp_ns, 1, f) for f in self.frames[name]]
        items.sort(key=lambda it: (it[0], it[1]))
        for stamp, kind, obj in items:
            yield self.load_scan(stamp, obj) if kind == 0 else obj

    @property
    def has_ground_truth(self) -> bool:
        return len(self.pose_stamps_ns) > 0

    def gt_covers(self, stamp_ns: int) -> bool:
        """Whether the ground truth holds a pose at `stamp_ns` (inside its span)."""
        return self.has_ground_truth and bool(self.pose_stamps_ns[0] <= stamp_ns <= self.pose_stamps_ns[-1])

    def gt_pose_at(self, stamps_ns) -> np.ndarray:
        """Ground-truth T_world_robot at `stamps_ns` ((K,) or scalar): (K, 4, 4) or (4, 4).

        Linear in position, slerp in rotation; outside the recorded span it raises."""
        if self._gt_interpolator is None:       # built once: a lookup per keyframe stays O(log P)
            self._gt_interpolator = PoseInterpolator(self.pose_stamps_ns, self.T_world_robot)
        return self._gt_interpolator(stamps_ns)


@dataclass
class Sequence:
    root: Path
    calibration: Calibration
    info: dict                       # sequence.yaml: species, stage, simulated, notes, ...
    traversals: dict[str, Traversal]

    @property
    def train(self) -> Traversal:
        return self.traversals["train"]

    @property
    def val(self) -> Traversal | None:
        return self.traversals.get("val")

    @property
    def species(self) -> str | None:
        return self.info.get("species")


def open_sequence(path, require_val: bool = False) -> Sequence:
    """Open and index a sequence folder; raises DatasetError naming what is missing or malformed."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(root, "sequence folder does not exist")
    calibration = Calibration.load(root / "calibration.yaml")
    info = read_yaml(root / "sequence.yaml") if (root / "sequence.yaml").is_file() else {}
    traversals = {}
    for name in TRAVERSALS:
        if (root / name).is_dir():
            traversals[name] = _open_traversal(root / name, name, calibration)
        elif name == "train" or require_val:
            raise DatasetError(root / name, "traversal folder is missing")
        else:
            log.warning("%s: no val/ traversal: held-out evaluation is disabled", root)
    return Sequence(root, calibration, info, traversals)


def _stamped_files(folder: Path, suffixes: tuple[str, ...]) -> list[tuple[int, Path]]:
    """Files `<sec>-<nsec>.<suffix>` of a folder, sorted by stamp; bad names raise."""
    out = []
    for p in folder.iterdir():
        if p.name.startswith(".") or p.suffix.lower() not in suffixes:
            continue  # hidden files (e.g. our atomic-write temporaries) and foreign files
        try:
            out.append((parse_stamp(p.stem), p))
        except ValueError:
            raise DatasetError(p, "file name is not a <sec>-<nsec> stamp") from None
    out.sort(key=lambda sp: sp[0])
    for (s0, p0), (s1, p1) in zip(out, out[1:]):
        if s1 == s0:
            raise DatasetError(p1, f"duplicate stamp (also {p0.name})")
    return out


def _open_traversal(root: Path, name: str, calibration: Calibration) -> Traversal:
    pose_dir = root / POSES_DIR
    if pose_dir.is_dir():
        stamps, poses = _read_poses(pose_dir)
    else:   # most field recordings: the odometry makes the poses
        log.warning("%s: no %s/ folder: no ground truth, so no ATE and no --poses ground-truth", root, POSES_DIR)
        stamps, poses = np.zeros(0, np.int64), np.zeros((0, 4, 4))

    lidar_dir = root / LIDAR_DIR
    if not lidar_dir.is_dir():
        raise DatasetError(lidar_dir, "LiDAR folder is missing (odometry needs the scans)")
    scan_files = _stamped_files(lidar_dir, (".ply",))
    if not scan_files:
        raise DatasetError(lidar_dir, "LiDAR folder holds no <sec>-<nsec>.ply scan")

    frames: dict[str, list[CameraFrame]] = {}
    missing: dict[str, str] = {}
    for cam in calibration.cameras.values():
        cam_dir = root / CAMERAS_DIR / cam.name
        if not (cam_dir / "rgb").is_dir():
            if cam.name == calibration.inline_camera.name:
                raise DatasetError(cam_dir / "rgb", "image folder of the inline camera is missing")
            missing[f"{cam.name}/rgb"] = f"camera {cam.name} is not used"
            continue
        rgb = _stamped_files(cam_dir / "rgb", (".jpg", ".jpeg", ".png"))
        parts: dict[str, dict[int, Path]] = {}
        for part in OPTIONAL_CAMERA_PARTS:
            folder = cam_dir / part
            suffix = PART_SUFFIXES.get(part, (".png",))
            if folder.is_dir():
                parts[part] = dict(_stamped_files(folder, suffix))
            else:
                missing[f"{cam.name}/{part}"] = OPTIONAL_CAMERA_PARTS[part]
        if "depth" not in parts and "point_cloud" not in parts:
            raise DatasetError(cam_dir, "neither depth/ nor point_cloud/: no stereo geometry for mapping")
        cam_frames = []
        for stamp, rgb_path in rgb:
            paths = {"rgb": rgb_path}
            for part, by_stamp in parts.items():
                if stamp in by_stamp:
                    paths[part] = by_stamp[stamp]
            cam_frames.append(CameraFrame(stamp, cam, calibration.depth_scale_m, paths))
        frames[cam.name] = cam_frames
    for part, why in missing.items():
        log.warning("%s: no %s/ folder: disables %s", root, part, why)
    return Traversal(name, root, calibration, stamps, poses, scan_files, frames, missing)


_STAMP_FLOAT_TOL_NS = 1000   # a float ts this close to the file-name stamp is that stamp


def _read_poses(pose_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    files = _stamped_files(pose_dir, (".csv",))
    if not files:
        raise DatasetError(pose_dir, "pose folder holds no <sec>-<nsec>.csv file")
    rows, sources, stamp_rows = [], [], []
    for name_ns, path in files:
        arr = read_pose_csv(path)
        rows.append(arr)
        sources += [path] * len(arr)
        # A float64 `ts` at ~1.7e9 s resolves only ~0.24 us, so a row that is the file's own stamp
        # takes the exact nanoseconds of the file name (pose lookups at exact sensor stamps);
        # other rows of a multi-row file keep their float stamp.
        ns = np.round(arr[:, 0] * 1e9).astype(np.int64)
        stamp_rows.append(np.where(np.abs(ns - name_ns) <= _STAMP_FLOAT_TOL_NS, name_ns, ns))
    data = np.concatenate(rows)
    stamps = np.concatenate(stamp_rows)
    backwards = np.nonzero(np.diff(stamps) <= 0)[0]
    if backwards.size:
        k = backwards[0] + 1
        raise DatasetError(sources[k], f"pose timestamps go backwards ({data[k, 0]:.9f} s after {data[k - 1, 0]:.9f} s)")
    poses = pose_from_xyz_quat(data[:, 1:4], data[:, 4:8])
    return stamps, poses
