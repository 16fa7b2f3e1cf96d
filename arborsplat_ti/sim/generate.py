"""Generate a simulated orchard sequence in the dataset layout (shared/ARCHITECTURE.md).

    generate("pear_harvesting", "data/sim/pear_harvesting", frames=300, seed=0)

writes calibration.yaml, sequence.yaml, scene.npz, ground_truth/ (the inventory: trees.csv,
fruit.csv, posts.csv) and two traversals, train/ and val/, each with
GT poses, LiDAR scans, and for the inline camera cam_2: RGB, stereo depth and points, monocular
inverse depth, simulated segmenter scores, GT labels and GT depth. Everything is a function of
(preset, frames, val_frames, seed, width, height, min_leg_m, options): the same arguments write
the same bytes, whatever the number of worker processes. `options` (sim/options.py: LiDAR beams
and FOV, row spacing, speed, turn radius, crown form) default to the presets' own.

`SimWorld` is the scene, routes, stamps and LiDAR without the cameras: what a LiDAR-only
consumer (the odometry bench) simulates scans from, with the same per-scan random keys.

Stamps (nanoseconds, files named `<sec>-<nsec>`): the train traversal starts at T0_NS, the val
traversal 60 s after the train traversal ends. LiDAR scan k is stamped at the *start* of its
sweep, t0 + k * 100 ms, and its points carry `t`, seconds from that stamp. Camera frame j is
exposed (global shutter) at t0 + 37.654321 ms + j * 100 ms, jittered by up to ±0.15 ms, and its
images carry that stamp. GT poses (T_world_robot) are written at every scan stamp, including the
end of the last sweep, and at every camera stamp (~20 Hz), so either sensor's pose is exact and
any time in between interpolates to well under a millimetre.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..classes import CLASS_NAMES, IGNORE, NUM_CLASSES
from ..data import formats as F
from ..data.inventory_files import GROUND_TRUTH_DIR
from ..process import exit_with_parent
from . import camera as C
from .layout import CAMERA_HZ, LEG_MIN_M, LIDAR_HZ, VAL_OFFSET_M, Layout, plan_layout
from .lidar import LidarModel, LidarSimulator
from .mono_depth import mono_inverse_depth
from .options import SimOptions
from .presets import DEMO, Preset, get_preset
from .rig import make_calibration
from .scene import Orchard, build_orchard
from .segmenter import SegmenterModel, confusion, iou_per_class, miou, raw_labels, simulate_scores
from .stereo import MAX_DEPTH_M, StereoMatcher, bleed_counts, bleed_fraction, stereo_points
from .trajectory import Trajectory, path_length, train_route, val_route

GENERATOR_VERSION = 4   # 3: segmenter masks binarized at 0.5 (no score tails), as SAM 3; 4: ground_truth/
T0_NS = 1_700_000_000_123_456_789
PERIOD_NS = 100_000_000
CAMERA_OFFSET_NS = 37_654_321
CAMERA_JITTER_NS = 150_000
VAL_GAP_NS = 60_000_000_000 + 7_777_777
CAM = "cam_2"
POINT_STRIDE = 4
MIN_FRAMES = 2
CHUNK_FRAMES = 8


@dataclass
class Traversal:
    name: str
    index: int
    trajectory: Trajectory
    frames: int
    t0_ns: int
    scan_ns: np.ndarray     # (frames + 1,) sweep starts; the last one only ends the last sweep
    camera_ns: np.ndarray   # (frames,)

    def seconds(self, stamps_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(stamps_ns, np.int64) - self.t0_ns).astype(np.float64) * 1e-9


def _stamps(t0_ns: int, frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(frames + 1, dtype=np.int64)
    scans = t0_ns + k * PERIOD_NS
    jitter = rng.integers(-CAMERA_JITTER_NS, CAMERA_JITTER_NS + 1, frames)
    cams = t0_ns + CAMERA_OFFSET_NS + k[:-1] * PERIOD_NS + jitter
    return scans, cams


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> unit quaternions (N, 4) x, y, z, w with w >= 0."""
    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[:, 3:4] < 0, -1.0, 1.0)


class _Writer:
    """Encodes and writes files on a background thread, at most `depth` jobs in flight."""

    def __init__(self, depth: int = 8):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="orchard-writer")
        self._jobs: list[Future] = []
        self._depth = depth

    def submit(self, fn, *args) -> None:
        self._jobs.append(self._pool.submit(fn, *args))
        while len(self._jobs) > self._depth:
            self._jobs.pop(0).result()

    def drain(self) -> None:
        """Wait for every submitted job (re-raising its error)."""
        while self._jobs:
            self._jobs.pop(0).result()

    def close(self) -> None:
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True)


def _write_frame(base: Path, name: str, frame: C.CameraFrame, stereo: np.ndarray, points, colors,
                 mono: np.ndarray, scores: np.ndarray, depth_scale: float) -> None:
    cam = base / "zed_multi" / CAM
    F.write_rgb(cam / "rgb" / f"{name}.jpg", frame.rgb)
    F.write_depth(cam / "depth" / f"{name}.png", stereo, depth_scale)
    F.write_stereo_points(cam / "point_cloud" / f"{name}.ply", points, colors)
    F.write_mono_inverse_depth(cam / "depth_anything" / f"{name}.png", mono)
    F.write_segmenter_scores(cam / "segmenter" / f"{name}.npz", scores)
    F.write_labels(cam / "labels" / f"{name}.png", frame.labels)
    # ground-truth depth saturates at the largest value the PNG holds, so that 0 stays "sky" only
    F.write_depth(cam / "depth_gt" / f"{name}.png", np.minimum(frame.depth, 65535 * depth_scale), depth_scale)


def _write_poses(base: Path, trav: Traversal) -> None:
    stamps = np.union1d(trav.scan_ns, trav.camera_ns)
    T = trav.trajectory.poses(trav.seconds(stamps))
    q = _quat_xyzw(T[:, :3, :3])
    folder = base / "fixposition" / "odometry" / "poses"
    for s, p, qq in zip(stamps, T[:, :3, 3], q):
        ts = float(s // 1_000_000_000) + float(s % 1_000_000_000) * 1e-9  # nearest double to the stamp
        F.write_pose_csv(folder / f"{F.stamp_name(int(s))}.csv", np.array([ts]), p[None], qq[None])


def _prepare_output(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        seq = out / "sequence.yaml"
        ours = seq.is_file() and F.read_yaml(seq).get("simulated") is True
        if not overwrite:
            raise FileExistsError(f"{out} is not empty; pass overwrite=True (--overwrite) to replace a simulated sequence")
        if not ours:
            raise FileExistsError(f"{out} is not empty and holds no simulated sequence.yaml; refusing to delete it")
        for name in ("train", "val", GROUND_TRUTH_DIR):
            if (out / name).is_dir():
                shutil.rmtree(out / name)
        for name in ("calibration.yaml", "sequence.yaml", "scene.npz"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


class _Stats:
    """Per-traversal statistics, summed over frames (and over worker processes)."""

    def __init__(self) -> None:
        self.class_pixels = np.zeros(256, np.int64)
        self.conf = np.zeros((NUM_CLASSES, NUM_CLASSES + 1), np.int64)
        self.bleed = np.zeros(3, np.int64)
        self.scan_points = 0
        self.timing: dict[str, float] = {}

    def add(self, other: "_Stats") -> None:
        self.class_pixels += other.class_pixels
        self.conf += other.conf
        self.bleed += other.bleed
        self.scan_points += other.scan_points
        for k, v in other.timing.items():
            self.timing[k] = self.timing.get(k, 0.0) + v

    def summary(self) -> dict:
        total = self.class_pixels.sum()
        shares = {CLASS_NAMES[c]: float(self.class_pixels[c] / total) for c in range(NUM_CLASSES)}
        shares["ignore"] = float(self.class_pixels[IGNORE] / total)
        iou = iou_per_class(self.conf)
        return {
            "class_pixel_share": shares,
            "segmenter_raw_miou": miou(self.conf),
            "segmenter_raw_iou": {CLASS_NAMES[c]: (None if np.isnan(iou[c]) else float(iou[c])) for c in range(NUM_CLASSES)},
            "stereo_bleed_fraction": bleed_fraction(tuple(self.bleed)),
            "stereo_valid_thin_fraction": float(self.bleed[1] / self.bleed[0]) if self.bleed[0] else 0.0,
        }


@dataclass(frozen=True)
class _Config:
    preset: str
    out: str
    frames: int
    val_frames: int
    seed: int
    width: int
    height: int
    min_leg_m: float
    options: SimOptions = SimOptions()


def _plan(cfg: _Config) -> tuple[Preset, Layout]:
    """The preset with the config's options, and the orchard's layout for its route."""
    preset = cfg.options.apply(get_preset(cfg.preset))
    return preset, plan_layout(preset.species, cfg.frames, cfg.min_leg_m, cfg.options.speed_mps,
                               cfg.options.turn_radius_m, cfg.options.alleys)


class LidarWorld:
    """Scans of simulated traversals; a subclass sets `traversals`, `lidar` (LidarSimulator), `seed`."""

    traversals: list[Traversal]
    lidar: LidarSimulator
    seed: int

    def scan(self, trav_index: int, j: int):
        """LiDAR scan j (sim.lidar.Scan) of traversal `trav_index`, swept from its stamp scan_ns[j]."""
        trav = self.traversals[trav_index]
        return self.lidar.scan(trav.trajectory, float(trav.seconds(trav.scan_ns[j:j + 1])[0]),
                               np.random.default_rng([self.seed, trav.index, j, 4]))


class SimWorld(LidarWorld):
    """The orchard, both traversals (routes, stamps) and the LiDAR of a config, without cameras.

    `scan(trav_index, j)` is scan j of a traversal exactly as the generator writes it."""

    def __init__(self, cfg: _Config, threads: int = 0):
        self.cfg = cfg
        self.seed = cfg.seed
        self.preset, self.layout = _plan(cfg)
        self.orchard = build_orchard(self.preset, self.layout, cfg.seed)
        self.orchard.threads = threads
        self.calib = make_calibration(cfg.width, cfg.height)
        stamp_rng = np.random.default_rng([cfg.seed, 81])
        train_scans, train_cams = _stamps(T0_NS, cfg.frames, stamp_rng)
        val_t0 = int(train_scans[-1]) + VAL_GAP_NS
        val_scans, val_cams = _stamps(val_t0, cfg.val_frames, stamp_rng)
        terrain, speed = self.orchard.terrain, self.layout.speed_mps
        self.traversals = [
            Traversal("train", 0, Trajectory(train_route(self.layout), terrain, cfg.seed * 2, speed), cfg.frames,
                      T0_NS, train_scans, train_cams),
            Traversal("val", 1, Trajectory(val_route(self.layout, cfg.val_frames, CAMERA_HZ), terrain,
                                           cfg.seed * 2 + 1, speed), cfg.val_frames, val_t0, val_scans, val_cams),
        ]
        self.lidar_model = cfg.options.lidar_model()
        self.lidar = LidarSimulator(self.orchard, self.lidar_model, self.calib.T_robot_lidar)

    @classmethod
    def lidar_only(cls, preset: str, frames: int, val_frames: int, seed: int = 0, min_leg_m: float = LEG_MIN_M,
                   options: SimOptions = SimOptions()) -> "SimWorld":
        return cls(_Config(preset, "", int(frames), int(val_frames), int(seed), 64, 40, float(min_leg_m), options))


class _Context(SimWorld):
    """Everything needed to simulate any frame, built identically from the config in every process
    (per-frame random generators are keyed by (seed, traversal, frame, sensor), so the result does
    not depend on which process renders which frame, or in which order)."""

    def __init__(self, cfg: _Config, threads: int = 0):
        super().__init__(cfg, threads)
        cam = self.calib.cameras[CAM]
        self.renderer = C.StereoRenderer(self.orchard, C.Pinhole(cfg.width, cfg.height, cam.K), cam.baseline_m,
                                         C.sun_direction(cfg.seed), cfg.seed)
        self.matcher = StereoMatcher(cam.K[0, 0], cam.baseline_m, cfg.width, cfg.height)
        self.seg_model = SegmenterModel()

    def frames(self, trav_index: int, j0: int, j1: int, writer: _Writer) -> _Stats:
        """Simulate and write camera frames and LiDAR scans j0..j1-1 of one traversal."""
        cfg, trav = self.cfg, self.traversals[trav_index]
        cam = self.calib.cameras[CAM]
        base = Path(cfg.out) / trav.name
        T_wc_all = trav.trajectory.poses(trav.seconds(trav.camera_ns[j0:j1])) @ cam.T_robot_cam
        stats = _Stats()
        timing = stats.timing
        for j in range(j0, j1):
            name = F.stamp_name(int(trav.camera_ns[j]))
            t = time.perf_counter()
            frame = self.renderer.render(T_wc_all[j - j0], np.random.default_rng([cfg.seed, trav.index, j, 1]))
            t1 = time.perf_counter()
            stereo = self.matcher.depth(frame.left_gray, frame.right_gray)
            pts, cols = stereo_points(stereo, frame.rgb, cam.K, POINT_STRIDE)
            t2 = time.perf_counter()
            mono = mono_inverse_depth(frame.depth, np.random.default_rng([cfg.seed, trav.index, j, 2]))
            scores = simulate_scores(self.seg_model, frame.labels, frame.instance, frame.material,
                                     np.random.default_rng([cfg.seed, trav.index, j, 3]))
            t3 = time.perf_counter()
            scan = self.scan(trav_index, j)
            t4 = time.perf_counter()
            stats.class_pixels += np.bincount(frame.labels.ravel(), minlength=256)
            # statistics of the scores as written (float16), so that readers reproduce them exactly
            stats.conf += confusion(frame.labels, raw_labels(scores.astype(np.float16).astype(np.float32), mono))
            stats.bleed += bleed_counts(stereo, frame.depth, frame.labels)
            stats.scan_points += len(scan.points)
            t5 = time.perf_counter()
            writer.submit(_write_frame, base, name, frame, stereo, pts, cols, mono, scores, self.calib.depth_scale_m)
            writer.submit(F.write_lidar_scan, base / "ouster" / "points" / f"{F.stamp_name(int(trav.scan_ns[j]))}.ply",
                          scan.points, scan.intensity, scan.t)
            t6 = time.perf_counter()
            for key, dt in (("render", t1 - t), ("stereo", t2 - t1), ("mono_and_segmenter", t3 - t2),
                            ("lidar", t4 - t3), ("statistics", t5 - t4), ("waiting_for_writer", t6 - t5)):
                timing[key] = timing.get(key, 0.0) + dt
        writer.drain()
        return stats


# worker processes (spawned): one context each, built by the initializer
_WORKER: dict = {}


def _worker_init(cfg: _Config, threads: int, parent_pid: int) -> None:
    exit_with_parent(parent_pid)     # a killed generator leaves no worker rendering on
    cv2.setNumThreads(threads)
    _WORKER["ctx"] = _Context(cfg, threads)
    _WORKER["writer"] = _Writer()


def _worker_chunk(trav_index: int, j0: int, j1: int) -> tuple[int, int, _Stats]:
    return trav_index, j1 - j0, _WORKER["ctx"].frames(trav_index, j0, j1, _WORKER["writer"])


def _chunks(frames: list[int], size: int) -> list[tuple[int, int, int]]:
    """(traversal index, first frame, end frame) work units of at most `size` frames."""
    return [(i, j, min(j + size, n)) for i, n in enumerate(frames) for j in range(0, n, size)]


def generate(preset: str | Preset, out, frames: int = 300, val_frames: int | None = None, seed: int = 0,
             width: int = 960, height: int = 600, overwrite: bool = False, progress: bool = True,
             jobs: int = 1, min_leg_m: float = LEG_MIN_M, options: SimOptions = SimOptions()) -> dict:
    """Write a sequence to `out`; returns a JSON-able summary (also the `statistics` of sequence.yaml).

    `jobs` > 1 renders in that many worker processes (each builds its own copy of the scene and
    uses cores / jobs threads); the files written do not depend on it. `min_leg_m` is the shortest
    first leg of the train route (layout.py): with the default 1 m, 70 frames hold the whole U-turn;
    8 m keeps every frame of a short sequence in a real alley.
    """
    t_start = time.perf_counter()
    preset = get_preset(preset) if isinstance(preset, str) else preset
    val_frames = max(MIN_FRAMES, frames // 2) if val_frames is None else int(val_frames)
    _check_arguments(frames, val_frames, width, height, jobs)
    out = Path(out)
    cfg = _Config(preset.name, str(out), int(frames), int(val_frames), int(seed), int(width), int(height),
                  float(min_leg_m), options)
    _plan(cfg)                         # bad route options fail here, before anything is written
    _prepare_output(out, overwrite)
    # written first as incomplete, so that an interrupted run leaves no sequence that looks whole
    F.write_yaml(out / "sequence.yaml", {**_identity(preset, seed), "complete": False})
    stats = {"train": _Stats(), "val": _Stats()}
    ctx, t_built = _simulate(cfg, jobs, stats, progress)
    for t in ctx.traversals:
        _write_poses(out / t.name, t)
    ctx.orchard.save_truth(out / "scene.npz")
    ctx.orchard.save_ground_truth(out / GROUND_TRUTH_DIR)
    ctx.calib.save(out / "calibration.yaml")

    pooled = _Stats()
    for st in stats.values():
        pooled.add(st)
    trav_info = {t.name: _traversal_info(t, stats[t.name]) for t in ctx.traversals}
    stats_all = pooled.summary()
    _write_sequence_yaml(out, ctx.preset, seed, width, height, min_leg_m, options, ctx.layout, ctx.orchard, ctx.matcher,
                         ctx.lidar_model, ctx.seg_model, trav_info, stats_all)
    wall = time.perf_counter() - t_start
    return _plain({
        "out": str(out), "preset": preset.name, "seed": seed, "width": width, "height": height, "jobs": jobs,
        "traversals": trav_info, **stats_all,
        "scene_triangles": ctx.orchard.mesh.num_triangles,
        "wall_time_s": wall, "scene_build_s": t_built - t_start,
        "timing_s": pooled.timing,
    })


def _check_arguments(frames: int, val_frames: int, width: int, height: int, jobs: int) -> None:
    if frames < MIN_FRAMES or val_frames < MIN_FRAMES:
        raise ValueError(f"need at least {MIN_FRAMES} frames per traversal, got {frames} train / {val_frames} val")
    if width < 64 or height < 40:
        raise ValueError(f"image size {width}x{height} is too small (at least 64x40)")
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")


def _simulate(cfg: _Config, jobs: int, stats: dict[str, _Stats], progress: bool) -> tuple[_Context, float]:
    """Simulate and write every frame of both traversals, adding their statistics to `stats` (by
    traversal name); returns this process' context and the perf_counter time it was built at."""
    bar = None
    if progress:
        from ..progress import progress_bar

        bar = progress_bar()
        bar.start()
    try:
        if jobs == 1:
            return _simulate_here(cfg, stats, bar)
        return _simulate_in_workers(cfg, jobs, stats, bar)
    finally:
        if bar:
            bar.stop()


def _progress_tasks(bar, ctx: _Context) -> dict:
    """One progress bar task per traversal, by name (none without a bar)."""
    if not bar:
        return {}
    return {t.name: bar.add_task(f"{ctx.cfg.preset} {t.name}", total=t.frames, info="") for t in ctx.traversals}


def _simulate_here(cfg: _Config, stats: dict[str, _Stats], bar) -> tuple[_Context, float]:
    """_simulate in this process, chunk by chunk in order."""
    ctx = _Context(cfg)
    t_built = time.perf_counter()
    tasks = _progress_tasks(bar, ctx)
    writer = _Writer()
    try:
        for ti, j0, j1 in _chunks([cfg.frames, cfg.val_frames], CHUNK_FRAMES):
            name = ctx.traversals[ti].name
            stats[name].add(ctx.frames(ti, j0, j1, writer))
            if bar:
                bar.advance(tasks[name], j1 - j0)
    finally:
        writer.close()
    return ctx, t_built


def _simulate_in_workers(cfg: _Config, jobs: int, stats: dict[str, _Stats], bar) -> tuple[_Context, float]:
    """_simulate in `jobs` spawned worker processes, the chunks in any order."""
    threads = max(1, len(os.sched_getaffinity(0)) // jobs)
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(cfg, threads, os.getpid()))
    try:
        # the chunks are queued first; the workers build their scenes while this process
        # builds its own (for the scene truth, the poses and sequence.yaml)
        futures = [pool.submit(_worker_chunk, *c) for c in _chunks([cfg.frames, cfg.val_frames], CHUNK_FRAMES)]
        ctx = _Context(cfg, threads)
        t_built = time.perf_counter()
        tasks = _progress_tasks(bar, ctx)
        for fut in as_completed(futures):
            ti, n, st = fut.result()
            name = ctx.traversals[ti].name
            stats[name].add(st)
            if bar:
                bar.advance(tasks[name], n)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)  # do not render the queued rest on an error
        raise
    pool.shutdown(wait=True)
    return ctx, t_built


def _traversal_info(t: Traversal, stats: _Stats) -> dict:
    """A traversal's entry in sequence.yaml and the summary: its size, extent and statistics."""
    T = t.trajectory.poses(t.seconds(t.camera_ns))
    return {
        "frames": int(t.frames), "scans": int(t.frames), "poses": int(len(np.union1d(t.scan_ns, t.camera_ns))),
        "start_stamp": F.stamp_name(int(t.scan_ns[0])),
        "duration_s": int(t.scan_ns[-1] - t.scan_ns[0]) / 1e9,
        "path_length_m": path_length(T),
        "lidar_points_per_scan": float(stats.scan_points / t.frames),
        **stats.summary(),
    }


def _plain(x):
    """Numpy scalars and arrays inside dicts/lists -> Python numbers and lists (for YAML/JSON),
    floats rounded to 9 decimals."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float):
        return round(x, 9)
    return x


def _identity(preset: Preset, seed: int) -> dict:
    return {"species": preset.species.name, "stage": preset.stage.name, "preset": preset.name, "simulated": True,
            "seed": int(seed), "generator": {"name": "arborsplat_ti.sim", "version": GENERATOR_VERSION}}


def _write_sequence_yaml(out: Path, preset: Preset, seed: int, width: int, height: int, min_leg_m: float,
                         options: SimOptions, layout: Layout, orchard: Orchard, matcher: StereoMatcher, lidar: LidarModel, seg: SegmenterModel,
                         trav_info: dict, stats_all: dict) -> None:
    sp, tr = preset.species, orchard.truth
    seg_w, seg_h = seg.size(width, height)
    doc = {
        **_identity(preset, seed),
        "complete": True,
        "notes": ("Synthetic orchard (tools/make_orchard.py). Ground truth: labels/, depth_gt/, poses, scene.npz, "
                  "ground_truth/ (trees.csv, fruit.csv, posts.csv). "
                  "See docs/dataset.md, 'Simulated orchard generator'."),
        "image": {"camera": CAM, "width": int(width), "height": int(height)},
        "route": {"min_first_leg_m": float(min_leg_m), "first_leg_m": float(layout.leg_m),
                  "val_offset_m": VAL_OFFSET_M},
        "rates_hz": {"camera": CAMERA_HZ, "lidar": LIDAR_HZ, "poses": CAMERA_HZ + LIDAR_HZ},
        "stamps": {
            "lidar": "start of the sweep; per-point t = seconds from it",
            "camera": "exposure time (global shutter)",
            "poses": "T_world_robot at every LiDAR sweep start (incl. the end of the last sweep) and camera stamp",
        },
        "traversals": {k: {kk: vv for kk, vv in v.items() if kk in
                           ("frames", "scans", "poses", "start_stamp", "duration_s", "path_length_m")}
                       for k, v in trav_info.items()},
        "lidar": {"beams": lidar.beams, "columns": lidar.columns, "vertical_fov_deg": list(lidar.elevation_deg),
                  "range_noise_m": lidar.range_noise_m, "dropout": lidar.dropout,
                  "range_m": [lidar.min_range_m, lidar.max_range_m], "azimuth": "starts behind (180 deg), clockwise"},
        "stereo": {"matcher": "OpenCV StereoSGBM (3-way)", "working_size": [matcher.work_w, matcher.work_h],
                   "block_size": matcher.block_size, "num_disparities": matcher.num_disp,
                   "max_depth_m": MAX_DEPTH_M,
                   "point_cloud_stride_px": POINT_STRIDE},
        "segmenter": {"simulated": True, "scores_size": [seg_w, seg_h]},
        "height_bands_m": {"canopy_min": sp.canopy_min_m, "trunk_max": sp.trunk_max_m, "trellis_min": 0.8},
        "scene": {
            "file": "scene.npz",
            "row_direction": [1.0, 0.0, 0.0],
            "row_spacing_m": sp.row_spacing_m,
            "rows_y_m": [float(y) for y in layout.rows_y],
            "row_x_range_m": [float(layout.x_start), float(layout.x_end)],
            "tree_spacing_m": sp.tree_spacing_m,
            "trees": len(tr.tree_base),
            "trunk_height_m": [float(min(tr.tree_trunk_height)), float(max(tr.tree_trunk_height))],
            "tree_height_m": [float(min(tr.tree_height)), float(max(tr.tree_height))],
            "posts": len(tr.post_base),
            "post_height_m": [float(min(tr.post_height)), float(max(tr.post_height))],
            "wire_heights_m": list(sp.wire_heights_m),
            "u_turn": {"center_xy_m": [float(layout.turn_x), float(layout.turn_y)], "radius_m": layout.turn_radius_m},
        },
        "statistics": {k: v for k, v in stats_all.items()},
    }
    if options.changed():
        doc["generator_options"] = options.changed()
    F.write_yaml(out / "sequence.yaml", _plain(doc))


def demo_path(root) -> Path:
    return Path(root) / f"demo_{DEMO.preset}"


def ensure_demo(root, progress: bool = True, jobs: int = 1) -> Path:
    """The small default sequence (presets.DEMO) under `root`, generated if missing or stale."""
    path = demo_path(root)
    seq = path / "sequence.yaml"
    if seq.is_file():
        info = F.read_yaml(seq)
        if (info.get("complete") is True and info.get("generator", {}).get("version") == GENERATOR_VERSION
                and info.get("preset") == DEMO.preset
                and info.get("seed") == DEMO.seed and info.get("traversals", {}).get("train", {}).get("frames") == DEMO.frames
                and info.get("traversals", {}).get("val", {}).get("frames") == DEMO.val_frames
                and info.get("image", {}).get("width") == DEMO.width and info.get("image", {}).get("height") == DEMO.height):
            return path
    generate(DEMO.preset, path, frames=DEMO.frames, val_frames=DEMO.val_frames, seed=DEMO.seed, width=DEMO.width,
             height=DEMO.height, overwrite=True, progress=progress, jobs=jobs)
    return path


def summary_text(s: dict) -> str:
    """The console summary of a `generate` result."""
    lines = [f"{s['preset']} (seed {s['seed']}, {s['width']}x{s['height']}) -> {s['out']}"]
    for name, t in s["traversals"].items():
        lines.append(f"  {name:5s}: {t['frames']} frames, {t['scans']} scans, {t['duration_s']:.1f} s, "
                     f"path {t['path_length_m']:.1f} m, segmenter raw mIoU {t['segmenter_raw_miou']:.3f}")
    shares = ", ".join(f"{k} {100 * v:.1f}%" for k, v in s["class_pixel_share"].items())
    ious = ", ".join(f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in s["segmenter_raw_iou"].items())
    lines += [f"  class pixel shares: {shares}",
              f"  segmenter raw mIoU {s['segmenter_raw_miou']:.3f} ({ious})",
              f"  stereo bleed: {100 * s['stereo_bleed_fraction']:.1f}% of trunk/trellis pixels with stereo depth "
              "lie > 0.5 m behind the truth",
              f"  {s['scene_triangles']} triangles; wall time {s['wall_time_s']:.1f} s"]
    return "\n".join(lines)

