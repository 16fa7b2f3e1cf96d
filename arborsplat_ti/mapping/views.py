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

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..classes import IGNORE, NUM_CLASSES, SKY
from ..data.reader import CameraFrame, backproject
from ..geometry import invert
from ..imaging import min_pool_depth, photometric_target, resize_labels, sky_mask
from ..types import SemanticTarget
from .config import MapperConfig
from .render import within_side_planes


def _max_3x3(x: np.ndarray, r: int) -> np.ndarray:
    """(h, w) -> (h, w): the max over the 3 x 3 pixels `r` apart about each pixel (-inf beyond the
    image), as rows then columns (a max is separable)."""
    p = np.pad(x, r, constant_values=-np.inf)
    rows = np.maximum(np.maximum(p[:-2 * r], p[r:-r]), p[2 * r:])                    # (h, w + 2 r)
    return np.maximum(np.maximum(rows[:, :-2 * r], rows[:, r:-r]), rows[:, 2 * r:])


@dataclass
class VisibleSpace:
    """What one keyframe sees, for activation: a Gaussian is seen when its footprint reaches the
    image (the renderer's cull, `render.frustum_mask`) and its mean is no deeper than the surface
    observed somewhere under its footprint plus a margin (stereo noise), anywhere up to `far_m`
    where the footprint meets sky. Pixels without a depth value that are not sky see nothing.

    The footprint is what the final map renders in this view, and only an active Gaussian can be
    corrected by it: one a few centimetres in front of the lens with its mean just outside the
    image covers the whole view (it is pruned as oversized on screen once active), and a crown's
    edge Gaussian whose mean lies behind the canopy's surface spreads over the sky next to it.
    Under the footprint is a square window about the pixel nearest the mean's projection: its
    radius the footprint's (reach x fx / z) rounded down to 0 or a power of two and shrunk by the
    distance the mean projects outside the image, so that it stays within the image of a box
    widened by the reach (`box_test`)."""

    viewmat: torch.Tensor            # (4, 4) float32 world -> camera
    K: torch.Tensor                  # (3, 3) float32 intrinsics at the depth map's size
    surface_m: torch.Tensor          # (h, w) float32 nearest observed depth [m]; inf on sky, 0 unknown
    near_m: float
    far_m: float
    margin_m: float = 0.1            # at least this much behind the surface still counts as seen
    margin_rel: float = 0.05         # ... or this share of the surface depth, if larger
    limit_levels: torch.Tensor = field(init=False, repr=False)   # (L, h, w), below

    def __post_init__(self):
        # the deepest seen depth (surface + margin) within a window of radius 0, 1, 2, 4, ... px
        # about each pixel (-inf where the window holds no depth), until the radius passes a
        # quarter of the image's larger side; each level the max over the 3 x 3 pixels r apart of
        # the one of radius r (radius 2 r; the first, radius 1, of the limit itself)
        s = self.surface_m.cpu().numpy()
        with np.errstate(invalid="ignore"):       # inf (sky) stays inf
            limit = np.where(s > 0, s + np.maximum(self.margin_rel * s, self.margin_m), -np.inf).astype(np.float32)
        levels, r = [limit], 1
        level = _max_3x3(limit, 1)
        while True:
            levels.append(level)
            if 2 * r > max(s.shape) // 2:
                break
            level = _max_3x3(level, r)
            r *= 2
        self.limit_levels = torch.from_numpy(np.stack(levels))

    def contains(self, means: torch.Tensor, reach_m: torch.Tensor) -> torch.Tensor:
        """(N, 3) world means, (N,) footprint reach [m] (`Rows.reach_m`) -> (N,) bool seen by the
        keyframe (on the means' device)."""
        vm = self.viewmat.to(means)
        pc = means @ vm[:3, :3].T + vm[:3, 3]
        h, w = self.surface_m.shape
        fx, fy, cx, cy = float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]), float(self.K[1, 2])
        reach = reach_m.to(means)
        z = pc[:, 2]
        ok = (z > self.near_m) & (z <= self.far_m) & within_side_planes(pc, reach, self.K, w, h, 0.0)
        seen = torch.zeros_like(ok)
        at = torch.nonzero(ok).squeeze(1)                # the depth test only where the frustum's passed
        (x, y, z), reach = pc[at].unbind(1), reach[at]
        u_f, v_f = x / z * fx + cx, y / z * fy + cy
        u, v = torch.floor(u_f).clamp(0, w - 1), torch.floor(v_f).clamp(0, h - 1)   # the nearest image pixel
        outside_px = torch.maximum((u_f - u - 0.5).abs(), (v_f - v - 0.5).abs()) - 0.5
        radius_px = reach * fx / z - torch.clamp_min(outside_px, 0.0)
        level = torch.where(radius_px >= 1, torch.floor(torch.log2(radius_px.clamp_min(1.0))) + 1, torch.zeros_like(z))
        level = level.clamp(max=len(self.limit_levels) - 1)
        seen[at] = z <= self.limit_levels.to(means.device)[level.long(), v.long(), u.long()]
        return seen

    def box_test(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """seen(lo_m, hi_m) for (B, 3) world boxes [lo_m, hi_m] [m]: (B,) bool, False only where
        `contains` rejects every mean in the box with a zero reach (widen a box by its rows'
        largest reach for theirs: a mean within reach of a side plane's inner side puts the widened
        box across it, and the pixel nearest its projection lies in the widened box's image
        rectangle). A mean it accepts lies on the inner side of six planes (near, far, the image's
        four sides through the camera centre), so a box with all eight corners outside one of them
        holds none; and a box wholly in front of the camera projects inside its corners' image
        rectangle and is no nearer than its nearest corner (z is linear), so one deeper than the
        surface plus the margin at every pixel of that rectangle is hidden. A millimetre and a
        pixel of slack cover the float32 of `contains`."""
        vm = self.viewmat.double().cpu().numpy()
        (fx, _, cx), (_, fy, cy) = self.K.double().cpu().numpy()[:2]
        surface = self.surface_m.double().cpu().numpy()
        h, w = surface.shape
        with np.errstate(invalid="ignore"):       # inf (sky) stays inf
            limit = np.where(surface > 0, surface + np.maximum(self.margin_rel * surface, self.margin_m), -np.inf)
        unit = np.array(np.meshgrid([0.0, 1.0], [0.0, 1.0], [0.0, 1.0])).reshape(3, -1).T     # (8, 3)
        slack_m, slack_px = 1e-3, 1.0
        # a x + b y + c z + d >= 0 inside, in camera coordinates: near, far, u >= 0, u < w, v >= 0, v < h
        planes = np.array([[0, 0, 1, -(self.near_m - slack_m)], [0, 0, -1, self.far_m + slack_m],
                           [fx, 0, cx + slack_px, 0], [-fx, 0, w + slack_px - cx, 0],
                           [0, fy, cy + slack_px, 0], [0, -fy, h + slack_px - cy, 0]])

        def seen(lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
            corners = lo_m[:, None] + unit[None] * (hi_m - lo_m)[:, None]             # (B, 8, 3)
            pc = corners @ vm[:3, :3].T + vm[:3, 3]
            out = ((pc @ planes[:, :3].T + planes[:, 3]).max(axis=1) >= 0).all(axis=1)   # no plane has all outside
            z = pc[..., 2]
            in_front = out & (z.min(axis=1) > self.near_m + slack_m)   # across the near plane: unbounded, kept
            for k in np.flatnonzero(in_front):
                u, v = pc[k, :, 0] / z[k] * fx + cx, pc[k, :, 1] / z[k] * fy + cy
                u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.floor(u.max())) + 1, w - 1)
                v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.floor(v.max())) + 1, h - 1)
                out[k] = u0 <= u1 and v0 <= v1 and z[k].min() - slack_m <= limit[v0:v1 + 1, u0:u1 + 1].max()
            return out
        return seen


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
    depth_m: torch.Tensor | None = None  # (H, W) float32 stereo depth at the render size [m], 0 where
                                         # none (L_d's target; only with MapperConfig.depth_weight > 0)
    sky: torch.Tensor | None = None      # (H, W) bool the depth model's sky at the render size (L_sky's
                                         # pixels; only with MapperConfig.sky_opacity_weight > 0)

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
    sky_render = (sky_mask(mono, cfg.render_width, cfg.render_height, 0.5)     # for L_d and L_sky
                  if sky is not None and (cfg.depth_weight > 0 or cfg.sky_opacity_weight > 0) else None)
    depth_target = None
    if cfg.depth_weight > 0 and depth is not None:
        target_m = min_pool_depth(depth, cfg.render_width, cfg.render_height, cfg.near_m, cfg.max_stereo_depth_m)
        if sky_render is not None:
            target_m[sky_render] = 0.0
        depth_target = torch.from_numpy(target_m).to(device)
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
        vetoed=vetoed, depth_m=depth_target,
        sky=torch.from_numpy(sky_render).to(device) if sky_render is not None and cfg.sky_opacity_weight > 0 else None,
    )


SYNTHETIC_WALL_M = 3.0
"""Depth of the wall a synthetic keyframe faces [m]."""


def synthetic_view(cfg: MapperConfig, device: torch.device | str) -> KeyframeView:
    """A keyframe at the world origin (OpenCV axes) facing a wall `SYNTHETIC_WALL_M` ahead, of
    random colour and labelled in vertical bands of every class, under a band of sky: what
    `mapper.warm_up` maps so that every kernel of a keyframe runs once. One point per 2 x 2 pixels
    of the wall; the camera's focal length is the image width (a 53 deg field of view)."""
    W, H, w, h = cfg.render_width, cfg.render_height, cfg.label_width, cfg.label_height
    z = SYNTHETIC_WALL_M
    K = np.array([[W, 0.0, W / 2], [0.0, W, H / 2], [0.0, 0.0, 1.0]])
    K_label = K * np.array([[w / W], [h / H], [1.0]])
    sky_rows, sky_label_rows = H // 8, h // 8
    image = np.random.default_rng(0).random((H, W, 3), dtype=np.float32)
    image[:sky_rows] = 0.0                                         # the photometric target's sky is black
    v, u = np.mgrid[sky_rows:H:2, 0:W:2]
    u, v = u.ravel(), v.ravel()
    pts = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, np.full(len(u), z)], 1)
    labels_np = np.broadcast_to((np.arange(w) * NUM_CLASSES // w).astype(np.uint8), (h, w)).copy()
    labels_np[:sky_label_rows] = SKY
    surface = np.full((h, w), z, np.float32)
    surface[:sky_label_rows] = np.inf
    depth = np.full((H, W), z, np.float32)
    depth[:sky_rows] = 0.0
    f32 = dict(dtype=torch.float32, device=device)
    viewmat, K_label_t = torch.eye(4, **f32), torch.as_tensor(K_label, **f32)
    return KeyframeView(
        stamp_ns=0, T_world_cam=np.eye(4), viewmat=viewmat, K_render=torch.as_tensor(K, **f32), K_label=K_label_t,
        width=W, height=H, label_width=w, label_height=h, image=torch.from_numpy(image).to(device),
        labels=torch.from_numpy(labels_np.astype(np.int64)).to(device), labels_np=labels_np, posterior=None,
        points_world=torch.as_tensor(pts, **f32), point_rgb=torch.as_tensor(image[v, u], **f32),
        point_pixel=np.stack([u, v], 1), point_depth=pts[:, 2].astype(np.float32), full_size=(W, H), gt_labels=None,
        visible=(VisibleSpace(viewmat, K_label_t, torch.from_numpy(surface), cfg.near_m, cfg.far_m)
                 if cfg.activate_visible else None),
        depth_m=torch.from_numpy(depth).to(device) if cfg.depth_weight > 0 else None,
        sky=torch.from_numpy(depth == 0).to(device) if cfg.sky_opacity_weight > 0 else None)
