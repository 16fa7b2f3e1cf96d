"""Recordings: the .rrd verifies with rerun's own tool and the MCAP reads back with its messages."""
from __future__ import annotations

import base64
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from arborsplat_ti.io.recording import make_recorder


def _log_run(rec, n=3):
    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0, 32], [0, 50.0, 20], [0, 0, 1]])
    for k in range(n):
        t = 1_700_000_000_000_000_000 + k * 100_000_000
        T = np.eye(4)
        T[0, 3] = k * 0.5
        rec.log_scan(t, T, rng.normal(size=(100, 3)).astype(np.float32))
        rgb = rng.integers(0, 255, (40, 64, 3), dtype=np.uint8)
        labels = rng.integers(0, 6, (40, 64)).astype(np.uint8)
        rec.log_keyframe(t, "train", k, T, K, rgb, render=rgb, labels=labels, rendered_labels=labels)
        rec.log_trajectory(t, "estimate", np.array([[0, 0, 0], [k * 0.5, 0, 0]], np.float32))
        rec.log_gaussians(t, rng.normal(size=(50, 3)).astype(np.float32), rng.integers(0, 255, (50, 3), dtype=np.uint8))
        rec.log_cloud(t, rng.normal(size=(20, 3)).astype(np.float32), rng.integers(0, 6, 20).astype(np.uint8))
        rec.log_scalars(t, {"psnr_db": 20.0 + k, "n_gaussians": 50.0})
    rec.log_warning(t, "odometry/train", f"scan {t}: degenerate registration: pose predicted")
    rec.close()


def test_mcap_reads_back(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    _log_run(make_recorder(mcap_path=path))
    assert not list(tmp_path.glob(".*.tmp"))
    with open(path, "rb") as f:
        reader = make_reader(f)
        topics, schemas = {}, {}
        for schema, channel, message in reader.iter_messages():
            topics.setdefault(channel.topic, []).append(json.loads(message.data))
            schemas[channel.topic] = schema.name
    assert schemas["/tf/lidar"] == "foxglove.FrameTransform"
    assert schemas["/lidar/points"] == "foxglove.PointCloud"
    assert schemas["/train/image"] == "foxglove.CompressedImage"
    assert len(topics["/train/keyframe"]) == 3 and topics["/train/keyframe"][2]["index"] == 2
    assert topics["/metrics"][1]["values"]["psnr_db"] == 21.0
    assert schemas["/warnings/odometry/train"] == "foxglove.Log"
    assert topics["/warnings/odometry/train"][0]["message"].endswith("degenerate registration: pose predicted")
    cloud = topics["/map/semantic_cloud"][0]
    raw = base64.b64decode(cloud["data"])
    assert len(raw) == cloud["point_stride"] * 20
    assert [f["name"] for f in cloud["fields"]] == ["x", "y", "z", "red", "green", "blue", "label"]
    tf = topics["/tf/train_camera"][2]
    assert abs(tf["translation"]["x"] - 1.0) < 1e-9


def test_rerun_recording_verifies(tmp_path):
    path = tmp_path / "run.rrd"
    _log_run(make_recorder(rerun_path=path))
    assert path.stat().st_size > 1000
    exe = Path(sys.executable).with_name("rerun")
    rerun = str(exe) if exe.exists() else shutil.which("rerun")
    out = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    printed = subprocess.run([rerun, "rrd", "print", str(path)], capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    for entity in ("world/lidar/scan", "world/train/camera/image", "world/semantic_cloud", "metrics/psnr_db",
                   "warnings/odometry/train"):
        assert entity in printed.stdout, entity
