"""Render any pose from a Gaussian store (active and dormant sets), e.g. for held-out evaluation.

The whole map does not go through the rasterizer: a dormant block is read only when its box,
widened by 3.5 x its largest scale, meets the frustum's box; each set (the device's active rows,
each such block) is then culled to the camera frustum, conservatively: the rasterizer culls a Gaussian by
its mean's depth (near < z <= far), and a Gaussian whose mean lies more than 3.5 sigma_max (where
its alpha falls below 1/255 even at opacity 1; sigma <= ln 255) outside a side plane of the frustum,
widened by 2 px for the 0.3 px^2 dilation, cannot reach a pixel. What remains is rendered in
depth slices of at most `max_per_pass` Gaussians, front to back, composited with the slice's
transmittance: C = C_1 + (1 - A_1) C_2, likewise for A, depth and logits. Slices split the
depth-sorted list the rasterizer would build, so the result equals a single pass except that
compositing cannot stop early across slices (the 1e-4 transmittance cut-off applies per slice).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from kernels.rasterize import rasterize

from ..classes import SKY, colorize
from ..data.formats import atomic_write_bytes
from ..geometry import invert
from .gaussians import FIELDS, GaussianStore
from .rows import SIGMA_REACH, reach_m
from .sh import eval_colors

PIXEL_MARGIN = 2.0  # px, covers the 2D dilation


@dataclass
class PoseRender:
    color: np.ndarray            # (H, W, 3) float32
    alpha: np.ndarray            # (H, W) accumulated opacity
    depth: np.ndarray            # (H, W) expected depth (sum w z / A), 0 where A == 0
    logits: np.ndarray | None    # (H, W, C) normalized semantic logits S / max(A, eps), or None
    labels: np.ndarray | None    # (H, W) uint8 argmax, sky where alpha < sky_alpha
    n_rendered: int              # Gaussians that passed the frustum cull
    n_passes: int


def frustum_mask(means: torch.Tensor, log_scales: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor,
                 width: int, height: int, near: float, far: float) -> torch.Tensor:
    """(N,) bool: the Gaussian may contribute to the image (see the module docstring)."""
    vm = viewmat.to(means)
    pc = means @ vm[:3, :3].T + vm[:3, 3]
    return (pc[:, 2] > near) & (pc[:, 2] <= far) & within_side_planes(pc, reach_m(log_scales), K, width, height,
                                                                    PIXEL_MARGIN)


def within_side_planes(pc: torch.Tensor, reach_m: torch.Tensor, K: torch.Tensor, width: int, height: int,
                       margin_px: float) -> torch.Tensor:
    """(N,) bool: each camera-frame point pc (N, 3) lies within reach_m (N,) [m] of the inner side of
    the four planes through the camera centre and the edges of the image widened by margin_px."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    # x/z in [xl, xr], y/z in [yt, yb]
    xl, xr = (-margin_px - cx) / fx, (width + margin_px - cx) / fx
    yt, yb = (-margin_px - cy) / fy, (height + margin_px - cy) / fy
    x, y, z = pc.unbind(1)
    keep = torch.ones_like(z, dtype=torch.bool)
    for a, t in ((x, xl), (y, yt)):                      # a >= t z, signed distance (a - t z) / |n|
        keep &= (a - t * z) / (1 + t * t) ** 0.5 > -reach_m
    for a, t in ((x, xr), (y, yb)):                      # a <= t z
        keep &= (t * z - a) / (1 + t * t) ** 0.5 > -reach_m
    return keep


def frustum_world_box(viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int,
                      far: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) [m]: the world box of the frustum up to `far`, its image widened by PIXEL_MARGIN
    (the box of the camera centre and the four far corners holds the whole pyramid)."""
    Kn = K.detach().cpu().double().numpy()
    T_world_cam = invert(viewmat.detach().cpu().double().numpy())
    u = np.array([-PIXEL_MARGIN, width + PIXEL_MARGIN])
    v = np.array([-PIXEL_MARGIN, height + PIXEL_MARGIN])
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([(uu.ravel() - Kn[0, 2]) / Kn[0, 0], (vv.ravel() - Kn[1, 2]) / Kn[1, 1], np.ones(4)], 1)
    corners_cam = np.vstack([np.zeros((1, 3)), far * rays])
    corners = corners_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    return corners.min(0), corners.max(0)


def gather_in_frustum(store: GaussianStore, viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int,
                      near: float, far: float) -> dict[str, torch.Tensor]:
    """Fields of every Gaussian (active or dormant) that may contribute, on the store's device.
    Dormant blocks that cannot reach the frustum's box are not read (spilled ones stay on disk)."""
    parts: list[dict[str, torch.Tensor]] = []
    lo, hi = frustum_world_box(viewmat, K, width, height, far)
    for rows in [store.active_rows(), *store.dormant.rows_near(lo, hi, SIGMA_REACH)]:
        if len(rows) == 0:
            continue
        m = frustum_mask(rows.fields["means"], rows.fields["log_scales"], viewmat.to(rows.ids.device),
                         K, width, height, near, far)
        if bool(m.any()):
            parts.append({k: rows.fields[k][m].to(store.device) for k in FIELDS})
    if not parts:
        return {k: torch.zeros((0, *store.shapes[k]), device=store.device) for k in FIELDS}
    return {k: torch.cat([p[k] for p in parts]) for k in FIELDS}


@torch.no_grad()
def render_pose(store: GaussianStore, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                *, near: float = 0.01, far: float = 10.0, alpha_max: float = 0.99, eps2d: float = 0.3,
                semantics: bool = True, opacity_eps: float = 1e-3, sky_alpha: float = 0.1,
                max_per_pass: int = 2_000_000) -> PoseRender:
    """Render the map at camera pose T_world_cam (4, 4, OpenCV axes) with intrinsics K at width x height."""
    dev = store.device
    viewmat = torch.as_tensor(invert(np.asarray(T_world_cam, np.float64)), dtype=torch.float32, device=dev)
    Kt = torch.as_tensor(K, dtype=torch.float32, device=dev)
    g = gather_in_frustum(store, viewmat, Kt, width, height, near, far)
    n = g["means"].shape[0]
    C = store.num_classes
    color = torch.zeros((height, width, 3), device=dev)
    alpha = torch.zeros((height, width), device=dev)
    depth = torch.zeros((height, width), device=dev)
    S = torch.zeros((height, width, C), device=dev)
    n_passes = 0
    if n:
        z = g["means"] @ viewmat[2, :3] + viewmat[2, 3]
        order = torch.argsort(z, stable=True)
        center = torch.as_tensor(np.asarray(T_world_cam)[:3, 3], dtype=torch.float32, device=dev)
        for start in range(0, n, max_per_pass):
            sl = order[start:start + max_per_pass]
            f = {k: v[sl] for k, v in g.items()}
            out = rasterize(f["means"], f["quats"], torch.exp(f["log_scales"]), torch.sigmoid(f["opacity_logits"]),
                            eval_colors(f["sh_dc"], f["sh_rest"], f["means"], center),
                            f["sem_logits"] if semantics else None, viewmat, Kt, width, height,
                            near=near, far=far, alpha_max=alpha_max, eps2d=eps2d)
            T = (1.0 - alpha)
            color += T[..., None] * out.color
            depth += T * out.depth
            if semantics:
                S += T[..., None] * out.logits
            alpha += T * out.alpha
            n_passes += 1
    logits = labels = None
    if semantics:
        logits_t = S / torch.clamp_min(alpha, opacity_eps)[..., None]
        lab = torch.argmax(logits_t, dim=-1)
        lab[alpha < sky_alpha] = SKY
        logits, labels = logits_t.cpu().numpy(), lab.to(torch.uint8).cpu().numpy()
    exp_depth = torch.where(alpha > 0, depth / alpha.clamp_min(1e-12), torch.zeros_like(depth))
    return PoseRender(color.cpu().numpy(), alpha.cpu().numpy(), exp_depth.cpu().numpy(), logits, labels, n,
                      n_passes)


def write_render(render: PoseRender, color_png, labels_png=None, depth_png=None, depth_max_m: float = 20.0) -> None:
    """Colour (8-bit, clipped), colourized labels, and depth (uint16 millimetres) as PNG files."""
    def put(path, image):
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise RuntimeError(f"PNG encoding failed for {path}")
        atomic_write_bytes(path, buf.tobytes())

    put(color_png, (np.clip(render.color, 0, 1) * 255 + 0.5).astype(np.uint8)[..., ::-1])
    if labels_png is not None:
        if render.labels is None:
            raise ValueError("the render has no semantic channels")
        put(labels_png, colorize(render.labels)[..., ::-1])
    if depth_png is not None:
        put(depth_png, np.round(np.clip(render.depth, 0, depth_max_m) * 1000).astype(np.uint16))


def render_sequence_pose(map_path, sequence_dir, keyframe: str | None, pose: str | None, pose_frame: str,
                         size: tuple[int, int], far_m: float, color_png, labels_png=None, depth_png=None,
                         device="cpu") -> str:
    """Render a saved map at a sequence frame's ground-truth pose (`keyframe`: its `<sec>-<nsec>`
    stamp) or at a TUM-style `pose` "x y z qx qy qz qw" of the camera (OpenCV axes) or the robot
    (`pose_frame`), with the inline camera scaled to `size`; write the PNGs; returns a summary line."""
    from ..data.formats import parse_stamp
    from ..data.reader import open_sequence
    from ..geometry import pose_from_xyz_quat
    from .map_io import load_map

    seq = open_sequence(sequence_dir)
    cam = seq.calibration.inline_camera
    if keyframe is not None:
        stamp = parse_stamp(keyframe)
        trav = next((t for t in seq.traversals.values() if any(f.stamp_ns == stamp for f in t.inline_frames)), None)
        if trav is None:
            raise ValueError(f"no inline-camera frame with stamp {keyframe} in {sequence_dir}")
        T_world_cam = trav.gt_pose_at(stamp) @ cam.T_robot_cam
    else:
        vals = [float(x) for x in pose.replace(",", " ").split()]
        if len(vals) != 7:
            raise ValueError(f"--pose needs 7 numbers (x y z qx qy qz qw), got {len(vals)}")
        T = pose_from_xyz_quat(np.array([vals[:3]]), np.array([vals[3:]]))[0]
        T_world_cam = T @ cam.T_robot_cam if pose_frame == "robot" else T
    store = load_map(map_path, device=device)
    w, h = size
    render = render_pose(store, T_world_cam, cam.scaled(w, h).K, w, h, far=far_m, semantics=labels_png is not None)
    write_render(render, color_png, labels_png, depth_png)
    return f"{color_png}: {render.n_rendered} of {len(store)} Gaussians in view, mean opacity {render.alpha.mean():.3f}"

