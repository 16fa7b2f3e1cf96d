"""A keyframe prepared for the mapper: camera at the render and label resolutions, the photometric
target with sky black, the semantic target, and the keyframe's points.

The keyframe's points are its stereo points (`stereo_points`: the stereo depth back-projected) and,
when given (`MapperConfig.lidar_points`), the LiDAR returns that fall into the camera's view. Sky is
every pixel without a monocular depth value (paper Sec. III): sky pixels are black in the
photometric target (blackened at full resolution, then area-resampled to the render size), and
stereo points and LiDAR returns that project into sky are discarded, as are points beyond
`max_stereo_depth_m` (stereo; its error grows with the square of depth) or `max_point_depth_m`
(LiDAR). A LiDAR return is also dropped where it lies behind the stereo surface of its
pixel (`max(5 %, 0.1 m)`): the LiDAR sits elsewhere on the robot and sees surfaces the camera does
not. Where a large share of the view holds no point and is not sky (a depth sensor that sees only
part of the image: `background_shell`), points on a shell at `background_depth_m` stand in, so
those pixels get Gaussians and render instead of staying black. The keyframe's points decide the active set (their 0.1 m voxels; with
`MapperConfig.activate_visible` also `VisibleSpace`, from the stereo depth and the sky) and feed
seeding.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..classes import IGNORE, SKY
from ..data.reader import CameraFrame, backproject
from ..geometry import invert
from ..imaging import min_pool_depth, photometric_target, resize_labels, sky_mask
from ..types import SemanticTarget
from .config import MapperConfig


@dataclass
class VisibleSpace:
    """What one keyframe sees, for activation: a point is seen when it projects into the image no
    deeper than the surface observed at its pixel plus a margin (stereo noise), or anywhere up
    to `far_m` in front of sky. Pixels without a depth value that are not sky see nothing."""

    viewmat: torch.Tensor            # (4, 4) float32 world -> camera
    K: torch.Tensor                  # (3, 3) float32 intrinsics at the depth map's size
    surface_m: torch.Tensor          # (h, w) float32 nearest observed depth [m]; inf on sky, 0 unknown
    near_m: float
    far_m: float
    margin_m: float = 0.1            # at least this much behind the surface still counts as seen
    margin_rel: float = 0.05         # ... or this share of the surface depth, if larger

    def contains(self, means: torch.Tensor) -> torch.Tensor:
        """(N, 3) world points -> (N,) bool seen by the keyframe (on the points' device)."""
        vm = self.viewmat.to(means)
        pc = means @ vm[:3, :3].T + vm[:3, 3]
        z = pc[:, 2]
        h, w = self.surface_m.shape
        zs = torch.where(z > self.near_m, z, torch.ones_like(z))
        u = torch.floor(pc[:, 0] / zs * float(self.K[0, 0]) + float(self.K[0, 2]))
        v = torch.floor(pc[:, 1] / zs * float(self.K[1, 1]) + float(self.K[1, 2]))
        ok = (z > self.near_m) & (z <= self.far_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        surface = torch.zeros_like(z)
        surface[ok] = self.surface_m.to(means.device)[v[ok].long(), u[ok].long()]
        limit = surface + torch.clamp_min(self.margin_rel * surface, self.margin_m)
        return ok & (surface > 0) & (z <= limit)

    def world_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) world-axis box [m] holding every point `contains` can accept: the box of the
        view frustum's vertices (camera centre and the four far-plane corners)."""
        h, w = self.surface_m.shape
        K = self.K.double().cpu().numpy()
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64)
        cam = np.column_stack([(corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1],
                               np.ones(4)]) * self.far_m
        T_world_cam = invert(self.viewmat.double().cpu().numpy())
        pts = np.vstack([np.zeros((1, 3)), cam]) @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        return pts.min(axis=0), pts.max(axis=0)


@dataclass
class KeyframeView:
    stamp_ns: int
    T_world_cam: np.ndarray          # (4, 4) float64
    viewmat: torch.Tensor            # (4, 4) float32 world -> camera, on the device
    K_render: torch.Tensor           # (3, 3) float32 intrinsics at the render size
    K_label: torch.Tensor            # (3, 3) float32 intrinsics at the label size
    width: int                       # render size
    height: int
    label_width: int
    label_height: int
    image: torch.Tensor              # (H, W, 3) float32 in [0, 1], sky black, on the device
    labels: torch.Tensor | None      # (h, w) int64 supervision labels (255 ignore), or None (Ours-NS)
    labels_np: np.ndarray | None     # the same as uint8, for refinement's candidate classes
    posterior: np.ndarray | None     # (6, h, w) float32 target posterior, or None
    points_world: torch.Tensor       # (M, 3) float32 stereo points (non-sky, in range), on the device
    point_rgb: torch.Tensor          # (M, 3) float32 colour of each point's pixel in [0, 1]
    point_pixel: np.ndarray          # (M, 2) int64 full-resolution pixel (u, v) of each point
    point_depth: np.ndarray          # (M,) float32 camera depth of each point [m]
    full_size: tuple[int, int]       # (W, H) of the camera image
    gt_labels: np.ndarray | None     # (h, w) uint8 ground-truth labels at the label size, if known
    visible: VisibleSpace | None = None  # what the keyframe sees (activation beyond the voxel rule)
    vetoed: np.ndarray | None = None     # (h, w) bool: the height prior replaced the segmenter's class

    @property
    def cam_center(self) -> torch.Tensor:
        return torch.as_tensor(self.T_world_cam[:3, 3], dtype=torch.float32, device=self.image.device)


def background_shell(u: np.ndarray, v: np.ndarray, cam, mono: np.ndarray | None,
                     cfg: MapperConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on a shell at `background_depth_m` for the parts of the view that no point covers
    and that are not sky, when they are a large share of it (`MapperConfig.background_*`).

    u, v: (M,) full-resolution pixels of the keyframe's points. Returns (B, 3) float32 camera-
    frame points and their (B,) pixels u, v; empty when the view is covered well enough."""
    W, H = cam.width, cam.height
    rw, rh, b = cfg.render_width, cfg.render_height, cfg.background_block_px
    gw, gh = -(-rw // b), -(-rh // b)
    covered = np.zeros((gh, gw), bool)
    covered[(v * rh // H) // b, (u * rw // W) // b] = True
    sky = sky_mask(mono, gw, gh, 0.5) if mono is not None else np.zeros((gh, gw), bool)
    empty = ~covered & ~sky
    none = (np.zeros((0, 3), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not empty.any() or empty.sum() < cfg.background_min_share * max(int((~sky).sum()), 1):
        return none
    s = cfg.background_stride_px
    vr, ur = np.mgrid[s // 2:rh:s, s // 2:rw:s]                 # render pixels on the stride grid
    keep = empty[vr // b, ur // b]
    su = ((ur[keep] + 0.5) * W / rw).astype(np.int64)          # their full-resolution pixels
    sv = ((vr[keep] + 0.5) * H / rh).astype(np.int64)
    if mono is not None:                                        # not on sky pixels inside a block
        clear = mono[sv, su] > 0
        su, sv = su[clear], sv[clear]
    K, z = cam.K, cfg.background_depth_m
    pts = np.stack([(su + 0.5 - K[0, 2]) / K[0, 0] * z, (sv + 0.5 - K[1, 2]) / K[1, 1] * z,
                    np.full(len(su), z)], axis=1).astype(np.float32)
    return pts, su, sv


def stereo_points(frame: CameraFrame) -> np.ndarray:
    """(M, 3) camera-frame stereo points: the stereo depth image back-projected at every valid pixel
    when the frame has one (datasets may store the point cloud thinned; AgriGS-style point_cloud/
    files from the generator keep one point in 4x4 pixels), else the stored stereo point cloud."""
    if frame.has("depth"):
        return backproject(frame.depth_m, frame.camera.K)
    pts = frame.stereo_points
    return np.zeros((0, 3), np.float32) if pts is None else pts


def prepare_view(frame: CameraFrame, T_world_cam: np.ndarray, target: SemanticTarget | None,
                 cfg: MapperConfig, device: torch.device, lidar_world: np.ndarray | None = None) -> KeyframeView:
    """Everything the mapper needs from one keyframe (see the module docstring).

    lidar_world: (L, 3) LiDAR returns in the world frame (deskewed), or None."""
    cam = frame.camera
    W, H = cam.width, cam.height
    mono = frame.mono_inv_depth
    sky = None if mono is None else (mono <= 0)
    image = photometric_target(frame.rgb, sky, cfg.render_width, cfg.render_height)

    pts = stereo_points(frame)
    n_stereo = len(pts)
    if lidar_world is not None and len(lidar_world):
        T_cam_world = invert(np.asarray(T_world_cam, np.float64))
        lidar_cam = (np.asarray(lidar_world, np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
        pts = np.concatenate([pts, lidar_cam.astype(np.float32)])
    K = cam.K
    z = pts[:, 2]
    is_stereo = np.arange(len(pts)) < n_stereo
    ok = (z > cfg.near_m) & (z <= np.where(is_stereo, cfg.max_stereo_depth_m, cfg.max_point_depth_m))
    u = np.floor(pts[:, 0] / np.where(ok, z, 1.0) * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.floor(pts[:, 1] / np.where(ok, z, 1.0) * K[1, 1] + K[1, 2]).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    if sky is not None:
        ok[ok] &= ~sky[v[ok], u[ok]]
    depth = frame.depth_m
    if depth is not None and len(pts) > n_stereo:
        lid = np.nonzero(ok[n_stereo:])[0] + n_stereo
        d = depth[v[lid], u[lid]]
        hidden = (d > 0) & (z[lid] > d + np.maximum(0.05 * d, 0.1))
        ok[lid[hidden]] = False
    pts, u, v = pts[ok], u[ok], v[ok]
    shell, su, sv = background_shell(u, v, cam, mono, cfg)
    if len(shell):
        pts, u, v = np.concatenate([pts, shell]), np.concatenate([u, su]), np.concatenate([v, sv])
    rgb = frame.rgb[v, u].astype(np.float32) / 255.0
    world = pts.astype(np.float64) @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]

    labels = labels_np = posterior = vetoed = None
    if target is not None:
        labels_np = target.labels if cfg.height_prior else target.raw_labels
        if labels_np.shape != (cfg.label_height, cfg.label_width):
            raise ValueError(f"semantic target is {labels_np.shape[::-1]}, expected "
                             f"{cfg.label_width}x{cfg.label_height}")
        labels = torch.from_numpy(labels_np.astype(np.int64)).to(device)
        posterior = target.posterior
        if cfg.height_prior:
            vetoed = ((target.raw_labels != target.labels) & (target.labels != IGNORE) & (target.labels != SKY)
                      & (target.raw_labels != IGNORE))
    gt = frame.labels_gt
    gt = None if gt is None else resize_labels(gt, cfg.label_width, cfg.label_height)

    f32 = dict(dtype=torch.float32, device=device)
    viewmat = torch.as_tensor(invert(np.asarray(T_world_cam, np.float64)), **f32)
    K_label = torch.as_tensor(cam.scaled(cfg.label_width, cfg.label_height).K, **f32)
    visible = None
    if cfg.activate_visible and depth is not None:
        surface = min_pool_depth(depth, cfg.label_width, cfg.label_height, cfg.near_m, cfg.max_stereo_depth_m)
        if sky is not None:
            surface[sky_mask(mono, cfg.label_width, cfg.label_height, 0.5)] = np.inf
        visible = VisibleSpace(viewmat, K_label, torch.from_numpy(surface), cfg.near_m, cfg.far_m)
    return KeyframeView(
        stamp_ns=frame.stamp_ns, T_world_cam=np.asarray(T_world_cam, np.float64),
        viewmat=viewmat, K_render=torch.as_tensor(cam.scaled(cfg.render_width, cfg.render_height).K, **f32),
        K_label=K_label,
        width=cfg.render_width, height=cfg.render_height,
        label_width=cfg.label_width, label_height=cfg.label_height,
        image=torch.from_numpy(image).to(device), labels=labels, labels_np=labels_np,
        posterior=posterior, points_world=torch.as_tensor(world, **f32),
        point_rgb=torch.as_tensor(rgb, **f32), point_pixel=np.stack([u, v], 1),
        point_depth=pts[:, 2].astype(np.float32), full_size=(W, H), gt_labels=gt, visible=visible,
        vetoed=vetoed,
    )
