"""``tools/bench.py cuda-check``: every kernel on CUDA against the CPU, the benchmarks, one JSON.

Meant for a GPU machine that has Python, PyTorch (CUDA) and numpy but neither Taichi nor the
rest of the project's dependencies (docs/cuda_check.md says what to carry there and how to run it).
On such a machine the CLI itself cannot start (its parser imports every stage), so the same
options also run as ``python -m arborsplat_ti.bench.cuda_check``.

Steps, each in its own process (Taichi runs on one architecture per process):

1. Taichi: imported as installed, else installed offline (``pip --no-index --no-deps``) from the
   wheels in ``--wheels`` (default ``.whl/`` in the repository root) into ``WORK/site``.
2. A CPU worker computes every kernel's outputs and gradients on fixed seeded inputs
   (:func:`kernel_outputs`) and saves them.
3. A worker on ``--arch`` computes the same; each stage after the projection reads the CPU's
   input to that stage, so every comparison sees one stage's error. It compares (integers exactly,
   floats as max |error| / max |reference|), then runs the rasterizer benchmark
   (``bench raster``'s scenes) and the mapper benchmark: ``Mapper.process_keyframe`` at the
   paper's scale on keyframes rendered from a reference orchard (:func:`synthetic_views`; no
   dataset reader, Open3D or odometry needed). The mapper needs scipy and OpenCV (imported by
   ``arborsplat_ti.mapping``); where either is missing the report says so and skips it.

``--arch cpu`` runs the whole check on the CPU (the CPU compared with itself), which is what the
tests do at ``--size tiny``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
TOLERANCE = {"forward": 1e-4, "gradient": 1e-3}
"""|device - cpu| / max |cpu| per float element: forward outputs, gradients (atomics sum in
another order on CUDA). See `compare` for the few elements allowed beyond it."""
OUTLIER_SHARE = 1e-4
"""Share of a tensor's elements allowed beyond TOLERANCE (threshold flips, see `compare`)."""

SIZES = {
    # kernel-check scene (Gaussians, width, height); raster bench scenes; mapper (render size,
    # label size, budget, max active, keyframes, steps per keyframe, reference Gaussians).
    "paper": dict(check=(20_000, 240, 150), raster=None,
                  mapper=((960, 600), (240, 150), 75_000, 3_600_000, 6, 20, 200_000)),
    "tiny": dict(check=(600, 48, 32), raster=(("orchard-1k-64x40", 1_000, 64, 40),),
                 mapper=((64, 40), (64, 40), 500, 20_000, 2, 2, 3_000)),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arch", choices=("cuda", "cpu"), default="cuda",
                        help="device checked against the CPU (cpu: the CPU path, for tests)")
    parser.add_argument("--size", choices=tuple(SIZES), default="paper",
                        help="paper: the issue's scales; tiny: seconds, for tests")
    parser.add_argument("--wheels", type=Path, default=REPO / ".whl",
                        help="folder with the taichi wheel (and its pure-Python dependencies), "
                             "installed offline when taichi is not importable")
    parser.add_argument("--work", type=Path, default=None,
                        help="scratch folder (installed wheels, worker results); default: temporary")
    parser.add_argument("--timeout-s", type=float, default=450.0,
                        help="limit for the whole check (installation and both workers)")
    parser.add_argument("--worker", choices=("cpu", "cuda"), help=argparse.SUPPRESS)
    parser.add_argument("--reference", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--dump", type=Path, help=argparse.SUPPRESS)


# --------------------------------------------------------------------------------------------
# Launcher (no Taichi in this process)

def run(args: argparse.Namespace) -> dict:
    t0 = time.perf_counter()
    deadline = t0 + args.timeout_s
    with tempfile.TemporaryDirectory(prefix="cuda_check_") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        env, install = taichi_environment(args.wheels, work / "site", deadline)
        common = ["--size", args.size]
        _worker(env, ["--worker", "cpu", "--dump", str(work / "cpu.pt"), *common], deadline)
        _worker(env, ["--worker", args.arch, "--reference", str(work / "cpu.pt"),
                      "--dump", str(work / "device.json"), *common], deadline)
        report = json.loads((work / "device.json").read_text())
    report.update(benchmark="cuda-check", size=args.size, taichi_install=install,
                  python=sys.version.split()[0], wall_s=time.perf_counter() - t0)
    return report


def taichi_environment(wheels: Path, site: Path, deadline: float) -> tuple[dict, dict]:
    """Environment for the workers: taichi importable, from the installation or from ``wheels``.

    Returns (env, how taichi was found). Raises FileNotFoundError naming the folder when taichi is
    neither importable nor among the wheels for this Python."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    if importlib.util.find_spec("taichi") is not None:
        return env, {"source": "installed"}
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    found = sorted(wheels.glob(f"taichi-*-{tag}-*.whl")) if wheels.is_dir() else []
    if not found:
        raise FileNotFoundError(f"{wheels}: no taichi wheel for {tag} (taichi is not installed); "
                                "see docs/cuda_check.md")
    # This Python's compiled wheels and the pure-Python ones (a folder may hold several Pythons').
    wheel_files = sorted(w for w in wheels.glob("*.whl") if f"-{tag}-" in w.name or "py3-none" in w.name)
    t0 = time.perf_counter()
    # --no-deps: numpy comes from this machine; taichi's pure-Python dependencies from the folder.
    cmd = [sys.executable, "-m", "pip", "install", "--no-index", "--no-deps", "--quiet",
           "--target", str(site), *map(str, wheel_files)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=_left(deadline))
    if done.returncode != 0:
        raise RuntimeError(f"pip could not install the wheels of {wheels}: {done.stderr.strip()[-400:]}")
    env["PYTHONPATH"] = os.pathsep.join((str(site), env["PYTHONPATH"]))
    return env, {"source": "wheels", "wheels": [w.name for w in wheel_files],
                 "seconds": time.perf_counter() - t0}


def _left(deadline: float) -> float:
    left = deadline - time.perf_counter()
    if left <= 0:
        raise RuntimeError("cuda-check ran out of time (--timeout-s)")
    return left


def _worker(env: dict, options: list[str], deadline: float) -> None:
    cmd = [sys.executable, "-m", "arborsplat_ti.bench.cuda_check", *options]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=_left(deadline))
    if done.returncode != 0:
        raise RuntimeError(f"cuda-check worker {' '.join(options[:2])} failed:\n{done.stderr[-3000:]}")


# --------------------------------------------------------------------------------------------
# Kernel outputs (worker processes)

def _check_scene(size: str, device: torch.device) -> dict:
    from .raster import SceneSpec, make_scene

    n, w, h = SIZES[size]["check"]
    scene = make_scene(SceneSpec(f"check-{n}", n, w, h, 6, 7), torch.device("cpu"))
    return {**{k: v.to(device).contiguous() for k, v in scene.items()}, "width": w, "height": h}


def _upstream(shapes: dict, seed: int, device: torch.device) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g).to(device) for k, s in shapes.items()}


def _grads(outputs: dict, upstream: dict, leaves: dict) -> dict:
    loss = sum((outputs[k] * upstream[k]).sum() for k in upstream)
    loss.backward()
    return {k: v.grad for k, v in leaves.items()}


def kernel_outputs(size: str, device: torch.device, reference: dict | None = None) -> dict:
    """Every kernel's outputs and gradients on the check scene, as CPU tensors named stage/what.

    reference: the CPU's results; when given, the binning and compositing read the CPU's
    projection and binning (so each stage is compared on its own), else this device's own."""
    from kernels import rasterize
    from kernels.raster_bin import isect_offsets, isect_tiles
    from kernels.raster_composite import CompositeStats, composite
    from kernels.raster_project import TILE, project_gaussians

    s = _check_scene(size, device)
    w, h = s["width"], s["height"]
    tiles_x = (w + TILE - 1) // TILE
    n_tiles = tiles_x * ((h + TILE - 1) // TILE)
    out = {}

    def take(name):  # the CPU's input for a stage on the device, else this device's own result
        return out[name] if reference is None else reference[name].to(device)

    leaves = {k: s[k].clone().requires_grad_(True) for k in ("means", "quats", "scales")}
    p = project_gaussians(leaves["means"], leaves["quats"], leaves["scales"], s["opacities"],
                          s["viewmat"], s["K"], w, h, 0.01, 1e10, 0.3)
    diff = {"means2d": p.means2d, "conics": p.conics, "depths": p.depths}
    up = _upstream({k: v.shape for k, v in diff.items()}, 1, device)
    out.update({f"project/{k}": v.detach() for k, v in p._asdict().items()})
    out.update({f"project/grad_{k}": v for k, v in _grads(diff, up, leaves).items()})

    proj = {k: take(f"project/{k}") for k in p._fields}
    tile_ids, gauss_ids = isect_tiles(proj["rects"], proj["depths"], proj["tile_counts"], tiles_x)
    out["bin/tile_ids"] = tile_ids
    out["bin/offsets"] = isect_offsets(tile_ids, n_tiles)
    # Equal depths may sort either way: compare the depth order, not the ids of ties.
    out["bin/sorted_depths"] = proj["depths"][gauss_ids]
    out["bin/gauss_ids"] = gauss_ids
    gauss_ids, offsets = take("bin/gauss_ids"), take("bin/offsets")

    bg = torch.tensor([0.2, 0.5, 0.9], device=device)
    inputs = {"means2d": proj["means2d"], "conics": proj["conics"], "opacities": s["opacities"],
              "colors": s["colors"], "logits": s["logits"], "depths": proj["depths"]}
    img_shapes = {"color": (h, w, 3), "logits": (h, w, 6), "depth": (h, w), "alpha": (h, w)}
    for schedule in ("tiles", "pixels"):
        cl = {k: v.clone().requires_grad_(True) for k, v in inputs.items()}
        stats = CompositeStats.zeros(gauss_ids.numel(), n_tiles, device)
        res = composite(*cl.values(), proj["rects"], gauss_ids, offsets, tiles_x, w, h, 0.99, bg,
                        schedule, stats, torch.zeros_like(proj["means2d"]))
        res = dict(zip(img_shapes, res))
        out.update({f"composite_{schedule}/{k}": v.detach() for k, v in res.items()})
        grads = _grads(res, _upstream(img_shapes, 2, device), cl)
        out.update({f"composite_{schedule}/grad_{k}": v for k, v in grads.items()})

        params = {k: s[k].clone().requires_grad_(True) for k in
                  ("means", "quats", "scales", "opacities", "colors", "logits")}
        r = rasterize(*params.values(), s["viewmat"], s["K"], w, h, background=bg, schedule=schedule)
        res = {k: getattr(r, k) for k in img_shapes}
        out.update({f"rasterize_{schedule}/{k}": v.detach() for k, v in res.items()})
        grads = _grads(res, _upstream(img_shapes, 3, device), params)
        out.update({f"rasterize_{schedule}/grad_{k}": v for k, v in grads.items()})
        out[f"rasterize_{schedule}/means2d_grad"] = r.means2d_grad
    out.update(_voxel_outputs(s["means"], device))
    return {k: v.detach().cpu() for k, v in out.items()}


def _voxel_outputs(means: torch.Tensor, device: torch.device) -> dict:
    """The voxel hash table (insert, lookup, contains) and the vote accumulation on it."""
    from kernels.voxel_hash import VoxelHashTable, voxel_keys
    from kernels.voxel_vote import accumulate_votes

    keys = voxel_keys(means, 0.1)
    table = VoxelHashTable(device, initial_capacity=64)   # small: the inserts rehash
    half = keys.shape[0] // 2
    first = table.insert(keys[:half])
    second = table.insert(keys[half:])
    queries = voxel_keys(means + 0.05, 0.1)
    g = torch.Generator().manual_seed(4)
    m = keys.shape[0]
    probs = torch.softmax(torch.randn(m, 6, generator=g), 1).to(device)
    weights = torch.rand(m, generator=g).to(device)
    offsets = (0.1 * torch.rand(m, 3, generator=g)).to(device)
    slots = torch.cat([first, second])
    evidence, offset_sum, counts = (torch.zeros(table.n, 6, device=device),
                                    torch.zeros(table.n, 3, device=device),
                                    torch.zeros(table.n, dtype=torch.int32, device=device))
    accumulate_votes(evidence, offset_sum, counts, slots, weights, probs, offsets)
    return {"voxel_hash/slots": slots, "voxel_hash/lookup": table.lookup(queries),
            "voxel_hash/contains": table.contains(voxel_keys(means - 0.05, 0.1)),
            "voxel_vote/evidence": evidence, "voxel_vote/offset_sum": offset_sum,
            "voxel_vote/counts": counts}


def compare(reference: dict, got: dict) -> dict:
    """Per tensor: integers and bools equal; floats with |error| / max |reference| within
    TOLERANCE everywhere but at most OUTLIER_SHARE of the elements, and within 100 x TOLERANCE
    there (a pair whose alpha lies at the 1/255 test, or whose transmittance lies at the 1e-4
    stop, can flip with a last-bit difference of exp between devices)."""
    rows = {}
    for name, want in reference.items():
        have = got[name]
        if have.shape != want.shape:
            rows[name] = {"ok": False, "why": f"shape {tuple(have.shape)} != {tuple(want.shape)}"}
        elif not want.is_floating_point():
            rows[name] = {"ok": bool(torch.equal(have, want)), "mismatches": int((have != want).sum())}
        elif want.numel():
            scale = float(want.abs().max())
            rel = (have.double() - want.double()).abs() / (scale if scale > 0 else 1.0)
            tol = TOLERANCE["gradient" if "grad" in name else "forward"]
            worst = float(rel.max())
            beyond = int((rel > tol).sum())
            rows[name] = {"ok": bool(math.isfinite(worst) and worst <= 100 * tol
                                     and beyond <= OUTLIER_SHARE * want.numel()),
                          "max_rel_error": worst, "beyond_tolerance": beyond, "tolerance": tol}
        else:
            rows[name] = {"ok": True, "max_rel_error": 0.0, "beyond_tolerance": 0}
    return rows


# --------------------------------------------------------------------------------------------
# Benchmarks (device worker)

def raster_benchmarks(size: str, device: torch.device, peak: float | None) -> list[dict]:
    from .raster import SCENES, SceneSpec, bench_scene

    extra = SIZES[size]["raster"]
    specs = SCENES if extra is None else tuple(SceneSpec(n, g, w, h, 6, 0) for n, g, w, h in extra)
    repeats, warmup = (7, 2) if size == "paper" else (2, 1)
    return [bench_scene(spec, device, "auto", repeats, warmup, peak) for spec in specs]


def synthetic_views(size: str, device: torch.device, cfg) -> list:
    """Keyframes rendered from a reference orchard row (``bench raster``'s scene) by the rasterizer:
    the camera drives 0.4 m down the lane per keyframe. Image = the render (black where its opacity
    is under 0.5, the sky), labels = ground / trunk / canopy of the Gaussians by position, points =
    the rendered depth back-projected every 4th pixel where the opacity exceeds 0.9."""
    from kernels import rasterize

    from ..classes import CANOPY, GROUND, NUM_CLASSES, SKY, TRUNK
    from ..mapping import KeyframeView
    from .raster import SceneSpec, make_scene

    (rw, rh), (lw, lh), *_, n_kf, _, n_ref = SIZES[size]["mapper"]
    s = make_scene(SceneSpec("mapper-reference", n_ref, rw, rh, NUM_CLASSES, 3), device)
    x, y, z = s["means"].unbind(1)
    cls = torch.full_like(x, CANOPY, dtype=torch.long)
    cls[z < 0.05] = GROUND
    cls[(z < 0.9) & ((y.abs() - 1.8).abs() < 0.15)] = TRUNK
    logits = 10.0 * torch.nn.functional.one_hot(cls, NUM_CLASSES).float()
    views = []
    for k in range(n_kf):
        shift = torch.eye(4, device=device)
        shift[0, 3] = 0.4 * k                        # camera at world x = 0.4 k
        viewmat = s["viewmat"] @ torch.linalg.inv(shift)
        K_label = s["K"].clone()
        K_label[:2] *= lw / rw
        with torch.no_grad():
            img = rasterize(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], None,
                            viewmat, s["K"], rw, rh)
            lab = rasterize(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], logits,
                            viewmat, K_label, lw, lh)
        labels = lab.logits.argmax(-1)
        labels[lab.alpha < 0.5] = SKY
        image = img.color * (img.alpha > 0.5)[..., None]
        v, u = torch.meshgrid(torch.arange(0, rh, 4, device=device),
                              torch.arange(0, rw, 4, device=device), indexing="ij")
        keep = img.alpha[v, u] > 0.9
        u, v = u[keep], v[keep]
        d = img.depth[v, u] / img.alpha[v, u]
        Kf = s["K"]
        cam = torch.stack([(u + 0.5 - Kf[0, 2]) / Kf[0, 0] * d, (v + 0.5 - Kf[1, 2]) / Kf[1, 1] * d, d], 1)
        T_world_cam = torch.linalg.inv(viewmat).double()
        world = cam.double() @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        labels_np = labels.to(torch.uint8).cpu().numpy()
        views.append(KeyframeView(
            stamp_ns=k * 100_000_000, T_world_cam=T_world_cam.cpu().numpy(), viewmat=viewmat,
            K_render=s["K"], K_label=K_label, width=rw, height=rh, label_width=lw, label_height=lh,
            image=image, labels=labels.long(), labels_np=labels_np, posterior=None,
            points_world=world.float(), point_rgb=img.color[v, u].clamp(0, 1),
            point_pixel=torch.stack([u, v], 1).cpu().numpy(), point_depth=d.cpu().numpy(),
            full_size=(rw, rh), gt_labels=labels_np, visible=None))
    return views


def mapper_benchmark(size: str, device: torch.device) -> dict:
    """Mapper.process_keyframe on the synthetic keyframes at the scale of SIZES[size]."""
    missing = [m for m in ("scipy", "cv2", "yaml", "plyfile") if importlib.util.find_spec(m) is None]
    if missing:
        return {"skipped": f"arborsplat_ti.mapping needs {', '.join(missing)}, not installed here"}
    from ..mapping import Mapper, MapperConfig

    (rw, rh), (lw, lh), budget, max_active, _, steps, n_ref = SIZES[size]["mapper"]
    cfg = MapperConfig(render_width=rw, render_height=rh, label_width=lw, label_height=lh,
                       budget=budget, max_active=max_active, far_m=10.0, max_point_depth_m=10.0,
                       max_stereo_depth_m=10.0, steps_per_keyframe=steps)
    views = synthetic_views(size, device, cfg)
    mapper = Mapper(cfg, device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    records = []
    for view in views:
        sync()
        t0 = time.perf_counter()
        r = mapper.process_keyframe(view)
        sync()
        records.append({"wall_s": time.perf_counter() - t0, "steps": r.steps, "psnr_db": r.psnr_db,
                        "n_active": r.n_active, "seconds": r.seconds})
    warm = records[1:] or records   # the first keyframe compiles the kernels
    optimize = sum(r["seconds"]["optimize"] for r in warm)
    return {
        "render_size": [rw, rh], "label_size": [lw, lh], "budget": budget, "max_active": max_active,
        "reference_gaussians": n_ref, "keyframes": len(records), "steps_per_keyframe": steps,
        "ms_per_step": 1e3 * optimize / sum(r["steps"] for r in warm),
        "keyframe_s_median": statistics.median(r["wall_s"] for r in warm),
        "first_keyframe_s": records[0]["wall_s"], "psnr_last_db": records[-1]["psnr_db"],
        "records": records,
    }


def worker(args: argparse.Namespace) -> None:
    """One worker process: kernel outputs on ``args.worker``; with a reference, compare and bench."""
    from ..backend import select_backend
    from . import cpu_peak_flops

    backend = select_backend(args.worker, device_memory_GB=2.0)
    if args.reference is None:
        torch.save(kernel_outputs(args.size, backend.device), args.dump)
        return
    reference = torch.load(args.reference)
    t0 = time.perf_counter()
    rows = compare(reference, kernel_outputs(args.size, backend.device, reference))
    checks_s = time.perf_counter() - t0
    peak = cpu_peak_flops()["peak_gflops"] if backend.arch == "cpu" else None
    report = {
        "arch": backend.arch,
        "device": torch.cuda.get_device_name(0) if backend.arch == "cuda" else "cpu",
        "torch_version": torch.__version__,
        "kernels_ok": all(r["ok"] for r in rows.values()),
        "kernels_failed": sorted(k for k, r in rows.items() if not r["ok"]),
        "kernel_check_s": checks_s,
        "kernels": rows,
        "raster": raster_benchmarks(args.size, backend.device, peak),
        "mapper": mapper_benchmark(args.size, backend.device),
    }
    args.dump.write_text(json.dumps(report, indent=2))


def main(argv: list[str] | None = None) -> int:
    """``python -m arborsplat_ti.bench.cuda_check``: the check where the CLI cannot start."""
    parser = argparse.ArgumentParser(prog="python -m arborsplat_ti.bench.cuda_check",
                                     description=__doc__.strip().splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--out", type=Path, help="write the JSON report here (default: stdout)")
    args = parser.parse_args(argv)
    if args.worker is not None:
        worker(args)
        return 0
    try:
        text = json.dumps(run(args), indent=2)
    except (FileNotFoundError, RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.out is None:
        print(text)
    else:  # written whole, then renamed (data.formats' writer needs OpenCV, absent here)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
