"""Run recordings for review: a rerun `.rrd` and an MCAP file with Foxglove's JSON schemas.

Both sinks receive the same stream through one `Recorder` interface, so the pipeline logs each
event once: LiDAR scans, keyframes (pose, camera, image, render, labels), the trajectory, Gaussian
centres, the semantic cloud, the inventory (rerun only), scalar metrics over time, and warnings
(scans the odometry did not register, and what it did with them). Times are sensor stamps (ns).
World is z-up; camera poses are `T_world_cam` with OpenCV axes.
"""
from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np

from ..classes import CLASS_COLORS, CLASS_NAMES, IGNORE, colorize
from ..geometry import xyz_quat_from_pose


class Recorder:
    """The events a run logs. This base records nothing (a run without --rerun/--mcap); sinks
    override what they write, and `MultiRecorder` fans each event out to several sinks."""

    enabled = False     # whether anything is recorded (callers skip work only a sink would use)

    def log_scan(self, stamp_ns: int, T_world_lidar: np.ndarray, points: np.ndarray) -> None:
        """A LiDAR scan: (N, 3) sensor-frame points, sensor pose in the world."""

    def log_keyframe(self, stamp_ns: int, traversal: str, index: int, T_world_cam: np.ndarray,
                     K: np.ndarray, rgb: np.ndarray, render: np.ndarray | None = None,
                     labels: np.ndarray | None = None, rendered_labels: np.ndarray | None = None) -> None:
        """A keyframe: camera pose and intrinsics, (H, W, 3) image, render, (h, w) target and rendered labels."""

    def log_trajectory(self, stamp_ns: int, name: str, positions: np.ndarray) -> None:
        """(K, 3) positions of a trajectory so far."""

    def log_gaussians(self, stamp_ns: int, means: np.ndarray, colors: np.ndarray) -> None:
        """(N, 3) Gaussian centres with (N, 3) uint8 colours."""

    def log_cloud(self, stamp_ns: int, xyz: np.ndarray, labels: np.ndarray) -> None:
        """The semantic point cloud: (M, 3) points, (M,) class ids."""

    def log_inventory(self, stamp_ns: int, tables: dict[str, dict[str, np.ndarray]]) -> None:
        """The inventory (`data.inventory_files` tables "trees", "posts", "fruit"): trees and posts
        as vertical segments from the foot to the top, numbered; fruit as points."""

    def log_scalars(self, stamp_ns: int, values: dict[str, float]) -> None:
        """Scalar metrics at a time."""

    def log_warning(self, stamp_ns: int, source: str, text: str) -> None:
        """A warning of `source` (e.g. "odometry/train": a scan not registered and what was done)."""

    def close(self) -> None:
        """Finish the file(s)."""


class MultiRecorder(Recorder):
    """Fans every event out to several sinks (rerun and MCAP, or none)."""

    def __init__(self, sinks: list[Recorder]):
        self.sinks = sinks

    @property
    def enabled(self) -> bool:
        return any(s.enabled for s in self.sinks)

    def log_scan(self, *args, **kwargs):
        for s in self.sinks:
            s.log_scan(*args, **kwargs)

    def log_keyframe(self, *args, **kwargs):
        for s in self.sinks:
            s.log_keyframe(*args, **kwargs)

    def log_trajectory(self, *args, **kwargs):
        for s in self.sinks:
            s.log_trajectory(*args, **kwargs)

    def log_gaussians(self, *args, **kwargs):
        for s in self.sinks:
            s.log_gaussians(*args, **kwargs)

    def log_cloud(self, *args, **kwargs):
        for s in self.sinks:
            s.log_cloud(*args, **kwargs)

    def log_inventory(self, *args, **kwargs):
        for s in self.sinks:
            s.log_inventory(*args, **kwargs)

    def log_scalars(self, *args, **kwargs):
        for s in self.sinks:
            s.log_scalars(*args, **kwargs)

    def log_warning(self, *args, **kwargs):
        for s in self.sinks:
            s.log_warning(*args, **kwargs)

    def close(self):
        for s in self.sinks:
            s.close()


# --------------------------------------------------------------------------------------------
# rerun
# --------------------------------------------------------------------------------------------
class RerunRecorder(Recorder):
    """Writes a headless `.rrd` (rerun-sdk 0.41; `rerun FILE.rrd` opens it)."""

    enabled = True

    def __init__(self, path: Path, app_id: str = "arborsplat_ti"):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(app_id)
        self.rec.save(str(self.path))  # before any log call: everything goes to the file
        annotation = rr.AnnotationContext(
            [(i, CLASS_NAMES[i], tuple(int(c) for c in CLASS_COLORS[i])) for i in range(len(CLASS_NAMES))]
            + [(IGNORE, "ignore", (0, 0, 0))])
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world", annotation, static=True)

    def _time(self, stamp_ns: int) -> None:
        self.rec.set_time("time", timestamp=np.datetime64(int(stamp_ns), "ns"))

    def log_scan(self, stamp_ns, T_world_lidar, points):
        rr = self.rr
        self._time(stamp_ns)
        self.rec.log("world/lidar", rr.Transform3D(translation=T_world_lidar[:3, 3], mat3x3=T_world_lidar[:3, :3]))
        self.rec.log("world/lidar/scan", rr.Points3D(points, radii=0.02, colors=(200, 200, 60)))

    def log_keyframe(self, stamp_ns, traversal, index, T_world_cam, K, rgb, render=None, labels=None,
                     rendered_labels=None):
        rr = self.rr
        self._time(stamp_ns)
        self.rec.set_time("keyframe", sequence=int(index))
        cam = f"world/{traversal}/camera"
        h, w = rgb.shape[:2]
        self.rec.log(cam, rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))
        self.rec.log(cam, rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF))
        self.rec.log(f"{cam}/image", rr.Image(rgb))
        if render is not None:
            self.rec.log(f"{traversal}/render", rr.Image(render))
        if labels is not None:
            self.rec.log(f"{traversal}/labels", rr.AnnotationContext(
                [(i, CLASS_NAMES[i], tuple(int(c) for c in CLASS_COLORS[i])) for i in range(len(CLASS_NAMES))]
                + [(IGNORE, "ignore", (0, 0, 0))]), static=True)
            self.rec.log(f"{traversal}/labels/target", rr.SegmentationImage(labels))
            if rendered_labels is not None:
                self.rec.log(f"{traversal}/labels/rendered", rr.SegmentationImage(rendered_labels))

    def log_trajectory(self, stamp_ns, name, positions):
        self._time(stamp_ns)
        if len(positions) >= 2:
            self.rec.log(f"world/trajectory/{name}", self.rr.LineStrips3D([positions], radii=0.03))

    def log_gaussians(self, stamp_ns, means, colors):
        self._time(stamp_ns)
        self.rec.log("world/gaussians", self.rr.Points3D(means, colors=colors, radii=0.02))

    def log_cloud(self, stamp_ns, xyz, labels):
        self._time(stamp_ns)
        self.rec.log("world/semantic_cloud", self.rr.Points3D(xyz, class_ids=labels.astype(np.uint16), radii=0.05))

    def log_inventory(self, stamp_ns, tables):
        self._time(stamp_ns)
        t, p, f = tables["trees"], tables["posts"], tables["fruit"]
        for name, feet, tops, labels, rgb in (
                ("trees", np.column_stack([t["trunk_x"], t["trunk_y"], t["trunk_z"]]),
                 np.nan_to_num(t["tree_height_m"]), [f"tree {i}" for i in t["tree_id"]], (40, 160, 40)),
                ("posts", np.column_stack([p["x"], p["y"], p["z"]]), p["height_m"],
                 [f"post {i}" for i in p["post_id"]], (90, 90, 200))):
            strips = [np.stack([a, a + np.array([0.0, 0.0, h])]) for a, h in zip(feet, tops)]
            self.rec.log(f"world/inventory/{name}", self.rr.LineStrips3D(strips, radii=0.04, colors=rgb,
                                                                         labels=labels, show_labels=True))
        self.rec.log("world/inventory/fruit", self.rr.Points3D(np.column_stack([f["x"], f["y"], f["z"]]),
                                                               radii=0.5 * f["diameter_m"], colors=(230, 120, 20)))

    def log_scalars(self, stamp_ns, values):
        self._time(stamp_ns)
        for name, value in values.items():
            self.rec.log(f"metrics/{name}", self.rr.Scalars(float(value)))

    def log_warning(self, stamp_ns, source, text):
        self._time(stamp_ns)
        self.rec.log(f"warnings/{source}", self.rr.TextLog(text, level=self.rr.TextLogLevel.WARN))

    def close(self):
        self.rec.flush()
        self.rec.disconnect()


# --------------------------------------------------------------------------------------------
# MCAP with Foxglove JSON schemas
# --------------------------------------------------------------------------------------------
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
SCHEMAS = {
    "foxglove.FrameTransform": {
        "type": "object", "title": "foxglove.FrameTransform",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT}},
    "foxglove.PointCloud": {
        "type": "object", "title": "foxglove.PointCloud",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
                       "point_stride": {"type": "integer"},
                       "fields": {"type": "array", "items": {"type": "object", "properties": {
                           "name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
                       "data": {"type": "string", "contentEncoding": "base64"}}},
    "foxglove.CompressedImage": {
        "type": "object", "title": "foxglove.CompressedImage",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "arborsplat.KeyframeEvent": {
        "type": "object", "title": "arborsplat.KeyframeEvent",
        "properties": {"timestamp": _TIME, "traversal": {"type": "string"}, "index": {"type": "integer"},
                       "pose": _POSE}},
    "foxglove.Log": {
        "type": "object", "title": "foxglove.Log",
        "properties": {"timestamp": _TIME, "level": {"type": "integer"}, "message": {"type": "string"},
                       "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}}},
    "arborsplat.Metrics": {
        "type": "object", "title": "arborsplat.Metrics",
        "properties": {"timestamp": _TIME, "values": {"type": "object", "additionalProperties": {"type": "number"}}}},
}
_FLOAT32, _UINT8 = 7, 1  # foxglove.NumericType
_WARNING = 3             # foxglove.LogLevel


def _stamp(stamp_ns: int) -> dict:
    return {"sec": int(stamp_ns) // 1_000_000_000, "nsec": int(stamp_ns) % 1_000_000_000}


def _pose(T: np.ndarray) -> dict:
    (p,), (q,) = xyz_quat_from_pose(T)
    return {"position": dict(zip("xyz", map(float, p))), "orientation": dict(zip("xyzw", map(float, q)))}


class McapRecorder(Recorder):
    """Writes an MCAP file of Foxglove JSON messages (Foxglove Studio opens it)."""

    enabled = True

    def __init__(self, path: Path):
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")  # renamed on close: no half file
        self._file = open(self._tmp, "wb")
        self.writer = Writer(self._file)
        self.writer.start(profile="", library="arborsplat_ti")
        self._schema_ids = {name: self.writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                            for name, s in SCHEMAS.items()}
        self._channels: dict[str, int] = {}

    def _write(self, topic: str, schema: str, stamp_ns: int, message: dict) -> None:
        if topic not in self._channels:
            self._channels[topic] = self.writer.register_channel(topic, "json", self._schema_ids[schema])
        self.writer.add_message(self._channels[topic], log_time=int(stamp_ns), publish_time=int(stamp_ns),
                                data=json.dumps(message).encode())

    def _transform(self, stamp_ns, child: str, T: np.ndarray) -> None:
        pose = _pose(T)
        self._write(f"/tf/{child}", "foxglove.FrameTransform", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "parent_frame_id": "world", "child_frame_id": child,
            "translation": pose["position"], "rotation": pose["orientation"]})

    def _cloud(self, topic, stamp_ns, frame_id, xyz, colors: np.ndarray | None = None,
               labels: np.ndarray | None = None) -> None:
        n = len(xyz)
        fields = [("x", _FLOAT32, 4), ("y", _FLOAT32, 4), ("z", _FLOAT32, 4)]
        cols = [xyz.astype(np.float32)]
        if colors is not None:
            fields += [("red", _UINT8, 1), ("green", _UINT8, 1), ("blue", _UINT8, 1)]
            cols.append(colors.astype(np.uint8))
        if labels is not None:
            fields += [("label", _UINT8, 1)]
            cols.append(labels.astype(np.uint8).reshape(-1, 1))
        dtype, offsets, off = [], [], 0
        for name, _, size in fields:
            dtype.append((name, "<f4" if size == 4 else "u1"))
            offsets.append(off)
            off += size
        packed = np.empty(n, dtype=dtype)
        flat = np.concatenate([c.reshape(n, -1).astype(np.float64) for c in cols], axis=1) if n else np.zeros((0, len(fields)))
        for k, (name, _, _) in enumerate(fields):
            packed[name] = flat[:, k]
        self._write(topic, "foxglove.PointCloud", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "frame_id": frame_id, "pose": _pose(np.eye(4)),
            "point_stride": off,
            "fields": [{"name": nm, "offset": o, "type": t} for (nm, t, _), o in zip(fields, offsets)],
            "data": base64.b64encode(packed.tobytes()).decode()})

    def _image(self, topic, stamp_ns, frame_id, rgb: np.ndarray) -> None:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        self._write(topic, "foxglove.CompressedImage", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "frame_id": frame_id,
            "data": base64.b64encode(buf.tobytes()).decode(), "format": "jpeg"})

    def log_scan(self, stamp_ns, T_world_lidar, points):
        self._transform(stamp_ns, "lidar", T_world_lidar)
        self._cloud("/lidar/points", stamp_ns, "lidar", points)

    def log_keyframe(self, stamp_ns, traversal, index, T_world_cam, K, rgb, render=None, labels=None,
                     rendered_labels=None):
        frame = f"{traversal}_camera"
        self._transform(stamp_ns, frame, T_world_cam)
        self._write(f"/{traversal}/keyframe", "arborsplat.KeyframeEvent", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "traversal": traversal, "index": int(index), "pose": _pose(T_world_cam)})
        self._image(f"/{traversal}/image", stamp_ns, frame, rgb)
        if render is not None:
            self._image(f"/{traversal}/render", stamp_ns, frame, render)
        if labels is not None:
            self._image(f"/{traversal}/labels", stamp_ns, frame, colorize(labels))
        if rendered_labels is not None:
            self._image(f"/{traversal}/rendered_labels", stamp_ns, frame, colorize(rendered_labels))

    def log_trajectory(self, stamp_ns, name, positions):
        self._cloud(f"/trajectory/{name}", stamp_ns, "world", np.asarray(positions, np.float32).reshape(-1, 3))

    def log_gaussians(self, stamp_ns, means, colors):
        self._cloud("/map/gaussians", stamp_ns, "world", means, colors=colors)

    def log_cloud(self, stamp_ns, xyz, labels):
        self._cloud("/map/semantic_cloud", stamp_ns, "world", xyz, colors=CLASS_COLORS[np.minimum(labels, 5)], labels=labels)

    def log_scalars(self, stamp_ns, values):
        self._write("/metrics", "arborsplat.Metrics", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "values": {k: float(v) for k, v in values.items()}})

    def log_warning(self, stamp_ns, source, text):
        self._write(f"/warnings/{source}", "foxglove.Log", stamp_ns, {
            "timestamp": _stamp(stamp_ns), "level": _WARNING, "message": text, "name": source, "file": "", "line": 0})

    def close(self):
        self.writer.finish()
        self._file.close()
        self._tmp.replace(self.path)


def make_recorder(rerun_path: Path | None = None, mcap_path: Path | None = None) -> Recorder:
    """The recorder for a run: rerun and/or MCAP sinks, or one that records nothing."""
    sinks: list[Recorder] = []
    if rerun_path is not None:
        sinks.append(RerunRecorder(rerun_path))
    if mcap_path is not None:
        sinks.append(McapRecorder(mcap_path))
    return MultiRecorder(sinks)
