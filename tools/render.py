#!/usr/bin/env python3
"""Render a pose from a saved map to PNG.

    python tools/render.py RUN_DIR/map.ply --sequence SEQ --keyframe 1700000000-161100573 --out view.png
    python tools/render.py RUN_DIR/map.ply --sequence SEQ --pose "x y z qx qy qz qw" [--pose-frame robot]
                           --out view.png [--labels labels.png] [--depth depth.png] [--size 240x150]

--keyframe STAMP: the inline-camera frame with this `<sec>-<nsec>` stamp in the train or val traversal,
at its ground-truth pose. --pose: a TUM-style pose (translation, then quaternion x y z w), of the
camera (OpenCV axes, T_world_cam; the default) or of the robot (T_world_robot, --pose-frame robot,
composed with the inline camera's extrinsics). Intrinsics: the sequence's inline camera scaled to
--size (default the mapper's render size, 240x150).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.backend import select_backend  # noqa: E402
from arborsplat_ti.data.formats import parse_stamp  # noqa: E402
from arborsplat_ti.data.reader import open_sequence  # noqa: E402
from arborsplat_ti.geometry import pose_from_xyz_quat  # noqa: E402
from arborsplat_ti.mapping import MapperConfig, load_map, render_pose  # noqa: E402
from arborsplat_ti.mapping.render import write_render  # noqa: E402


def parse_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
    defaults = MapperConfig()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("map", type=Path, help="map PLY (tools/map.py's RUN_DIR/map.ply)")
    p.add_argument("--sequence", type=Path, required=True, help="sequence folder (calibration, keyframe poses)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--keyframe", help="<sec>-<nsec> stamp of an inline-camera frame (ground-truth pose)")
    where.add_argument("--pose", help='"x y z qx qy qz qw" (world frame)')
    p.add_argument("--pose-frame", choices=["camera", "robot"], default="camera")
    p.add_argument("--size", type=parse_size, default=(defaults.render_width, defaults.render_height))
    p.add_argument("--far", type=float, default=defaults.far_m, help="far plane [m]")
    p.add_argument("--out", type=Path, required=True, help="colour PNG")
    p.add_argument("--labels", type=Path, help="colourized semantic labels PNG")
    p.add_argument("--depth", type=Path, help="expected depth PNG, uint16 millimetres")
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    args = p.parse_args(argv)

    seq = open_sequence(args.sequence)
    cam = seq.calibration.inline_camera
    if args.keyframe is not None:
        stamp = parse_stamp(args.keyframe)
        trav = next((t for t in seq.traversals.values()
                     if any(f.stamp_ns == stamp for f in t.inline_frames)), None)
        if trav is None:
            p.error(f"no inline-camera frame with stamp {args.keyframe} in {args.sequence}")
        T_world_cam = trav.gt_pose_at(stamp) @ cam.T_robot_cam
    else:
        vals = [float(x) for x in args.pose.replace(",", " ").split()]
        if len(vals) != 7:
            p.error(f"--pose needs 7 numbers (x y z qx qy qz qw), got {len(vals)}")
        T = pose_from_xyz_quat(np.array([vals[:3]]), np.array([vals[3:]]))[0]
        T_world_cam = T @ cam.T_robot_cam if args.pose_frame == "robot" else T
    backend = select_backend(args.arch)
    store = load_map(args.map, device=backend.device)
    w, h = args.size
    render = render_pose(store, T_world_cam, cam.scaled(w, h).K, w, h, far=args.far,
                         semantics=args.labels is not None)
    write_render(render, args.out, args.labels, args.depth)
    print(f"{args.out}: {render.n_rendered} of {len(store)} Gaussians in view, mean opacity {render.alpha.mean():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
