"""``tools/bench.py raster``: forward and forward+backward time of ``kernels.rasterize``.

Scenes are fixed and seeded: an orchard row seen from the inter-row lane (ground plane, two canopy
walls, trunks), sampled uniformly over the surfaces, with 3DGS-style initial Gaussians: standard
deviation 0.6 x the mean sample spacing (flattened to 0.2 x along one random axis), opacities spread
over (0.05, 0.99). Both sizes come out at about 21 evaluated Gaussian-pixel pairs per pixel. A
denser scene fills the whole view with Gaussians at 2-6 m (about 43 pairs per pixel).
Reported per scene: visible Gaussians, tile intersections, evaluated pairs (forward / backward),
median times, pairs per second and the share of the machine's float32 peak implied by
``FLOPS_PER_PAIR``. With ``--naive``, also the time of a naive baseline: compositing alone (no
projection, binning or torch glue) forward + backward with a thread per pixel walking its tile's
whole list (the "pixels" schedule), and how many times faster the whole rasterizer is.
"""
from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass

import taichi as ti
import torch

from arborsplat_ti.backend import select_backend
from arborsplat_ti.bench import cpu_peak_flops, timings_ms
from kernels import rasterize
from kernels.raster_bin import isect_offsets, isect_tiles
from kernels.raster_composite import CompositeStats, composite
from kernels.raster_project import TILE, project_gaussians


@dataclass(frozen=True)
class SceneSpec:
    name: str
    n_gaussians: int
    width: int
    height: int
    n_classes: int
    seed: int
    kind: str = "orchard"   # "orchard" (make_scene) or "dense" (make_dense_scene)


SCENES: tuple[SceneSpec, ...] = (
    SceneSpec("orchard-20k-240x150", 20_000, 240, 150, 6, 0),
    SceneSpec("orchard-200k-960x600", 200_000, 960, 600, 6, 1),
    SceneSpec("dense-20k-240x150", 20_000, 240, 150, 6, 2, "dense"),
)

# Float operations per evaluated Gaussian-pixel pair, F = 3 + C + 1 composited channels, counted
# from kernels/raster_composite.py (exp, sqrt and a division count as one each):
# forward: falloff 14 (delta 2, sigma 9, exp, o * exp, min) + T and w 3 + one FMA per channel 2F;
# backward: falloff 14 + v . feat 2F + dL/dalpha 12 + dL/dsigma, dL/do 3 + T 2 + feature gradient
# 2F + opacity 1 + conic 11 + mean 10.
# In the "tiles" schedule nearly every evaluated pair contributes, so these are close to the work
# done; in the "pixels" schedule most evaluated pairs are skipped after the falloff (14 flops).
FLOPS_PER_PAIR = {"forward": "17 + 2F", "backward": "53 + 4F"}


def flops_per_pair(n_feat: int) -> tuple[int, int]:
    """(forward, backward) float operations per evaluated pair with ``n_feat`` channels."""
    return 17 + 2 * n_feat, 53 + 4 * n_feat


def make_scene(spec: SceneSpec, device: torch.device) -> dict:
    """Gaussians of an orchard row and a camera 1.2 m above the lane looking down the row (+x).

    World frame z-up (metres); camera OpenCV axes: z forward = world +x, x right = world -y,
    y down = world -z. Surfaces (sampled by area): ground z = 0 over x in [0.5, 25], |y| < 4; two
    canopy walls of depth 0.8 m at |y| in [1.4, 2.2], z in [0.6, 2.8]; one trunk per 1.5 m per row.
    """
    g = torch.Generator().manual_seed(spec.seed)
    n = spec.n_gaussians

    def u(lo, hi, m):
        return lo + (hi - lo) * torch.rand(m, generator=g)

    x_len = 24.5
    # Sampled surface per part (m^2): ground; two canopy walls (x 1.5 for the foliage's depth);
    # 32 trunks of radius 0.1 m, 0.9 m tall. Samples are shared out in proportion.
    areas = {"ground": x_len * 8.0, "canopy": 2 * x_len * 2.2 * 1.5,
             "trunk": 32 * 2 * math.pi * 0.1 * 0.9}
    total = sum(areas.values())
    counts = {k: int(n * a / total) for k, a in areas.items()}
    counts["ground"] += n - sum(counts.values())
    parts = []
    m = counts["ground"]
    parts.append(torch.stack([u(0.5, 25.0, m), u(-4.0, 4.0, m), u(-0.03, 0.03, m)], -1))
    m = counts["canopy"]
    side = torch.where(torch.rand(m, generator=g) < 0.5, -1.0, 1.0)
    parts.append(torch.stack([u(0.5, 25.0, m), side * u(1.4, 2.2, m), u(0.6, 2.8, m)], -1))
    m = counts["trunk"]
    row = torch.randint(0, 32, (m,), generator=g)
    angle = u(0.0, 2 * math.pi, m)
    trunk_x = 1.0 + 1.5 * (row // 2).float()
    trunk_y = torch.where(row % 2 == 0, -1.8, 1.8)
    parts.append(torch.stack([trunk_x + 0.1 * torch.cos(angle), trunk_y + 0.1 * torch.sin(angle),
                              u(0.0, 0.9, m)], -1))
    means = torch.cat(parts)

    spacing = math.sqrt(total / n)  # mean distance between surface samples, metres
    std = 0.6 * spacing * torch.exp(0.3 * torch.randn(n, generator=g))
    scales = torch.stack([std, std * u(0.5, 1.0, n), 0.2 * std], -1)
    quats = torch.randn(n, 4, generator=g)
    opacities = torch.where(torch.rand(n, generator=g) < 0.5, u(0.6, 0.99, n), u(0.05, 0.6, n))
    colors = torch.rand(n, 3, generator=g)
    logits = 2.0 * torch.randn(n, spec.n_classes, generator=g)

    t_world_cam = torch.tensor(
        [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.2], [0.0, 0.0, 0.0, 1.0]]
    )
    f = 0.6 * spec.width  # ~80 degrees horizontal field of view
    K = torch.tensor([[f, 0.0, 0.5 * spec.width + 0.7], [0.0, f, 0.5 * spec.height - 0.4],
                      [0.0, 0.0, 1.0]])
    tensors = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                   logits=logits, viewmat=torch.linalg.inv(t_world_cam), K=K)
    return {k: v.to(device) for k, v in tensors.items()}


def make_dense_scene(spec: SceneSpec, device: torch.device) -> dict:
    """Gaussians filling the whole view at 2-6 m (camera = world frame, OpenCV axes): uniform in
    depth and in the image, standard deviation DENSE_STD_M (log-normal spread, one axis flattened),
    opacities, colours and logits as in :func:`make_scene`. At 20k Gaussians and 240x150 it gives
    about twice the evaluated pairs per pixel of the orchard scene."""
    g = torch.Generator().manual_seed(spec.seed)
    n = spec.n_gaussians

    def u(lo, hi, m):
        return lo + (hi - lo) * torch.rand(m, generator=g)

    f = 0.6 * spec.width
    K = torch.tensor([[f, 0.0, 0.5 * spec.width + 0.7], [0.0, f, 0.5 * spec.height - 0.4],
                      [0.0, 0.0, 1.0]])
    z = u(2.0, 6.0, n)
    # Centres over the image widened by 5 % so the border is covered as densely as the middle.
    x = u(-0.525, 0.525, n) * spec.width / f * z
    y = u(-0.525, 0.525, n) * spec.height / f * z
    std = DENSE_STD_M * torch.exp(0.3 * torch.randn(n, generator=g))
    tensors = dict(
        means=torch.stack([x, y, z], -1),
        quats=torch.randn(n, 4, generator=g),
        scales=torch.stack([std, std * u(0.5, 1.0, n), 0.2 * std], -1),
        opacities=torch.where(torch.rand(n, generator=g) < 0.5, u(0.6, 0.99, n), u(0.05, 0.6, n)),
        colors=torch.rand(n, 3, generator=g),
        logits=2.0 * torch.randn(n, spec.n_classes, generator=g),
        viewmat=torch.eye(4), K=K)
    return {k: v.to(device) for k, v in tensors.items()}


DENSE_STD_M = 0.05
"""Standard deviation of the dense scene's Gaussians in metres (median)."""


def naive_composite_ms(params: dict, scene: dict, upstream: dict, width: int, height: int,
                       repeats: int, warmup: int, sync) -> dict:
    """Timings of the naive baseline: the "pixels" compositing alone, forward + backward, on the
    scene's projection and binning (computed once, outside the clock)."""
    with torch.no_grad():
        p = project_gaussians(params["means"], params["quats"], params["scales"],
                              params["opacities"], scene["viewmat"].contiguous(),
                              scene["K"].contiguous(), width, height, 0.01, 1e10, 0.3)
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    tile_ids, gauss_ids = isect_tiles(p.rects, p.depths, p.tile_counts, tiles_x)
    offsets = isect_offsets(tile_ids, n_tiles)
    inputs = [t.detach().clone().requires_grad_(True) for t in
              (p.means2d, p.conics, params["opacities"], params["colors"], params["logits"],
               p.depths)]
    background = torch.zeros(3, device=p.depths.device)

    def forward_backward():
        stats = CompositeStats.zeros(gauss_ids.numel(), n_tiles, p.depths.device)
        out = composite(*inputs, p.rects, gauss_ids, offsets, tiles_x, width, height, 0.99,
                        background, "pixels", stats, torch.zeros_like(p.means2d))
        sum((o * upstream[k]).sum() for o, k in zip(out, ("color", "logits", "depth", "alpha"))
            ).backward()
        for t in inputs:
            t.grad = None

    return timings_ms(forward_backward, repeats, warmup, sync)


def bench_scene(spec: SceneSpec, device: torch.device, schedule: str, repeats: int,
                warmup: int, peak_gflops: float | None, naive: bool = False) -> dict:
    """Time one scene; returns its JSON-ready record."""
    scene = (make_dense_scene if spec.kind == "dense" else make_scene)(spec, device)
    params = {k: scene[k].requires_grad_(True) for k in
              ("means", "quats", "scales", "opacities", "colors", "logits")}
    g = torch.Generator().manual_seed(spec.seed + 100)
    h, w = spec.height, spec.width
    upstream = {
        "color": torch.randn(h, w, 3, generator=g).to(device),
        "logits": torch.randn(h, w, spec.n_classes, generator=g).to(device),
        "alpha": torch.randn(h, w, generator=g).to(device),
        "depth": torch.randn(h, w, generator=g).to(device),
    }

    def forward():
        return rasterize(params["means"], params["quats"], params["scales"], params["opacities"],
                         params["colors"], params["logits"], scene["viewmat"], scene["K"], w, h,
                         schedule=schedule)

    def forward_backward():
        out = forward()
        loss = sum((getattr(out, k) * v).sum() for k, v in upstream.items())
        loss.backward()
        for p in params.values():
            p.grad = None
        return out

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    t_fwd = timings_ms(forward, repeats, warmup, sync)
    t_fb = timings_ms(forward_backward, repeats, warmup, sync)
    out = forward_backward()
    stats = out.stats
    n_feat = 3 + spec.n_classes + 1
    fl_f, fl_b = flops_per_pair(n_feat)
    pairs_f, pairs_b = stats.pairs_forward, stats.pairs_backward
    gflops_f = fl_f * pairs_f / (t_fwd["median"] * 1e-3) / 1e9
    gflops_fb = (fl_f * pairs_f + fl_b * pairs_b) / (t_fb["median"] * 1e-3) / 1e9
    t_naive = (naive_composite_ms(params, scene, upstream, w, h, repeats, warmup, sync) if naive
               else None)
    return {
        "scene": spec.name,
        "n_gaussians": spec.n_gaussians,
        "width": w,
        "height": h,
        "n_classes": spec.n_classes,
        "visible": int(out.visible.sum()),
        "intersections": stats.n_intersections,
        "pairs_forward": pairs_f,
        "pairs_backward": pairs_b,
        "pairs_forward_per_pixel": pairs_f / (w * h),
        "mean_alpha": float(out.alpha.detach().mean()),
        "forward_ms": t_fwd,
        "forward_backward_ms": t_fb,
        "pairs_per_s_forward": pairs_f / (t_fwd["median"] * 1e-3),
        "pairs_per_s_forward_backward": (pairs_f + pairs_b) / (t_fb["median"] * 1e-3),
        "gflops_forward": gflops_f,
        "gflops_forward_backward": gflops_fb,
        "peak_share_forward": None if peak_gflops is None else gflops_f / peak_gflops,
        "peak_share_forward_backward": None if peak_gflops is None else gflops_fb / peak_gflops,
        "naive_composite_forward_backward_ms": t_naive,
        "speedup_over_naive": None if t_naive is None else t_naive["median"] / t_fb["median"],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arch", choices=("auto", "cpu", "cuda"), default="auto",
                        help="auto: CUDA when torch sees a GPU, else the CPU")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per measurement")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (compiles)")
    parser.add_argument("--schedule", choices=("auto", "tiles", "pixels"), default="auto",
                        help="compositing loop order (see kernels/raster_composite.py)")
    parser.add_argument("--naive", action="store_true",
                        help="also time the naive per-pixel compositing baseline per scene")
    parser.add_argument("--scenes", nargs="+", choices=[s.name for s in SCENES],
                        default=[s.name for s in SCENES])


def run(args: argparse.Namespace) -> dict:
    load_before = os.getloadavg()[0]  # other jobs on the machine make timings noisy: record it
    backend = select_backend(args.arch)
    machine = cpu_peak_flops() if backend.arch == "cpu" else None
    peak = None if machine is None else machine["peak_gflops"]
    records = [bench_scene(spec, backend.device, args.schedule, args.repeats, args.warmup, peak,
                           args.naive)
               for spec in SCENES if spec.name in args.scenes]
    return {
        "benchmark": "raster",
        "arch": backend.arch,
        "device": torch.cuda.get_device_name(backend.device) if backend.arch == "cuda" else "cpu",
        "schedule": args.schedule,
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_average_1min_before": load_before,
        "taichi_version": ".".join(map(str, ti.__version__)),
        "torch_version": torch.__version__,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "machine_peak": machine,
        "flops_per_pair": FLOPS_PER_PAIR,
        "load_average_1min_after": os.getloadavg()[0],
        "scenes": records,
    }
