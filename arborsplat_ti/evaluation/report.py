"""The run report: `report.md` with the metric tables and three pictures (paper Fig. 3 style).

- `trajectories.png`: top-down trajectories (estimate aligned to the ground truth, SE(3)) over the
  semantic cloud, the highest voxel per 0.1 m cell drawn, as in the paper's Fig. 3, framed on the
  mapped area (the ground-truth route plus `FRAME_MARGIN_M`: far voxels do not set the scale);
- `row.png`: a side view of one tree row (the densest band of tree voxels along the route's
  main direction, inside the frame), drawn as a rectangle on the top-down view;
- `views.png`: a grid of sample views: image, render of the final map, the reference labels the
  semantics are scored against, rendered semantics of the final map;
- `iou.png`: per-class IoU bars, training views and held-out frames;
- `inventory.png`: the inventory top-down over the semantic cloud, trees and posts numbered as in
  inventory/trees.csv and posts.csv, fruit as dots, in the trajectories' frame widened to them.
Pictures are written next to the report and linked from it; every file is written atomically.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..classes import CLASS_COLORS, CLASS_NAMES, TREE_CLASSES, colorize  # noqa: E402
from ..data.formats import atomic_write_bytes, atomic_write_text  # noqa: E402
from .semantic import format_metric  # noqa: E402
from .trajectory import absolute_trajectory_error  # noqa: E402


FRAME_MARGIN_M = 3.0   # beyond the route: about one row spacing, so the rows flanking it are in view
ROW_HALF_WIDTH_M = 0.75  # the side view's band across the row (a canopy is 1-2 m wide)


@dataclass
class SampleView:
    """One row of the view grid: (H, W, 3) uint8 images and (h, w) uint8 label maps."""

    title: str
    image: np.ndarray
    render: np.ndarray
    labels: np.ndarray | None
    rendered_labels: np.ndarray | None


def _save_figure(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def highest_per_cell(xyz: np.ndarray, labels: np.ndarray, cell_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Keep the highest point of each horizontal cell (a top-down view shows what a drone would)."""
    if len(xyz) == 0:
        return xyz, labels
    keys = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    order = np.lexsort((-xyz[:, 2], keys[:, 1], keys[:, 0]))
    k = keys[order]
    first = np.ones(len(k), bool)
    first[1:] = (k[1:] != k[:-1]).any(axis=1)
    sel = order[first]
    return xyz[sel], labels[sel]


def route_frame(trajectories: dict[str, tuple[np.ndarray, np.ndarray]], margin_m: float = FRAME_MARGIN_M
                ) -> tuple[float, float, float, float] | None:
    """(xmin, xmax, ymin, ymax) [m, world] of the ground-truth routes plus `margin_m`; None without poses."""
    xy = [gt[:, :2, 3] for _, gt in trajectories.values() if len(gt)]
    if not xy:
        return None
    xy = np.concatenate(xy)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def route_direction(trajectories: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(2,) unit world xy direction of the routes' longest straight travel (5° heading bins, mod
    180°, weighted by step length): along the alleys, i.e. along the rows."""
    steps = np.concatenate([np.diff(gt[:, :2, 3], axis=0) for _, gt in trajectories.values() if len(gt) > 1]
                           or [np.zeros((0, 2))])
    length = np.linalg.norm(steps, axis=1)
    if not length.sum():
        return np.array([1.0, 0.0])
    heading = np.mod(np.arctan2(steps[:, 1], steps[:, 0]), np.pi)
    hist, edges = np.histogram(heading, bins=36, range=(0, np.pi), weights=length)
    a = 0.5 * (edges[hist.argmax()] + edges[hist.argmax() + 1])
    d = np.array([np.cos(a), np.sin(a)])
    return d if d[np.abs(d).argmax()] > 0 else -d   # pointing up its main axis: the side view reads left to right


def pick_row(xyz: np.ndarray, labels: np.ndarray, direction: np.ndarray,
             frame: tuple[float, float, float, float]) -> float | None:
    """Offset [m] across `direction` (along its left normal) of the row to show: the 0.5 m band
    holding the most tree voxels (canopy, trunk, trellis, fruit) inside `frame`; None without any."""
    inside = ((xyz[:, 0] >= frame[0]) & (xyz[:, 0] <= frame[1]) & (xyz[:, 1] >= frame[2]) & (xyz[:, 1] <= frame[3])
              & np.isin(labels, TREE_CLASSES))
    if not inside.any():
        return None
    across = xyz[inside, :2] @ np.array([-direction[1], direction[0]])
    bins = np.floor(across / 0.5).astype(np.int64)
    values, counts = np.unique(bins, return_counts=True)
    return float((values[counts.argmax()] + 0.5) * 0.5)


def _frame_corners(frame) -> np.ndarray:
    return np.array([[frame[0], frame[2]], [frame[1], frame[2]], [frame[1], frame[3]], [frame[0], frame[3]]])


def plot_trajectories(path: Path, trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                      cloud_xyz: np.ndarray | None = None, cloud_labels: np.ndarray | None = None,
                      row: tuple[np.ndarray, float] | None = None) -> tuple[float, float, float, float] | None:
    """`trajectories`: name -> ((K,4,4) estimate, (K,4,4) ground truth at the same stamps);
    `row`: (direction, offset) of the side view's row, outlined. Returns the frame drawn
    (`route_frame`; None: matplotlib's own limits, when there is no route)."""
    frame = route_frame(trajectories)
    fig, ax = plt.subplots(figsize=(8, 7))
    if cloud_xyz is not None and len(cloud_xyz):
        xyz, lab = highest_per_cell(cloud_xyz, cloud_labels)
        ax.scatter(xyz[:, 0], xyz[:, 1], s=2.0, c=CLASS_COLORS[np.minimum(lab, 5)] / 255.0, linewidths=0)
    styles = {"train": ("tab:blue", "navy"), "val": ("tab:orange", "saddlebrown")}
    for name, (est, gt) in trajectories.items():
        if len(est) == 0:
            continue
        c_est, c_gt = styles.get(name, ("tab:purple", "black"))
        ate = absolute_trajectory_error(est, gt)
        aligned = est[:, :3, 3] @ ate.T_gt_est[:3, :3].T + ate.T_gt_est[:3, 3]
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "--", color=c_gt, lw=1.2, label=f"{name} ground truth")
        ax.plot(aligned[:, 0], aligned[:, 1], "-", color=c_est, lw=1.8, label=f"{name} estimate (ATE {ate.rmse:.3f} m)")
        ax.plot(*aligned[0, :2], "s", color=c_est, ms=7)
        ax.plot(*aligned[-1, :2], "o", color=c_est, ms=6)
    if row is not None and frame is not None:
        d, offset = row
        n = np.array([-d[1], d[0]])
        along = _frame_corners(frame) @ d
        band = [s * d + (offset + o) * n for s, o in ((along.min(), -ROW_HALF_WIDTH_M), (along.max(), -ROW_HALF_WIDTH_M),
                                                      (along.max(), ROW_HALF_WIDTH_M), (along.min(), ROW_HALF_WIDTH_M))]
        ax.add_patch(plt.Polygon(band, fill=False, ec="black", lw=0.8, ls=":", label="row of the side view"))
    handles = [plt.Line2D([], [], ls="", marker="o", color=CLASS_COLORS[c] / 255.0, label=CLASS_NAMES[c])
               for c in range(1, len(CLASS_NAMES))]
    leg = ax.legend(loc="upper left", fontsize=8)
    ax.add_artist(leg)
    ax.legend(handles=handles, loc="lower right", fontsize=7, title="semantic cloud")
    _top_down_axes(ax, frame)
    ax.set_title(f"Trajectories over the semantic cloud (top-down, route + {FRAME_MARGIN_M:g} m; "
                 "squares: start, dots: end)", fontsize=10)
    _save_figure(fig, path)
    return frame


def _top_down_axes(ax, frame: tuple[float, float, float, float] | None) -> None:
    """World x / y in metres at equal scale, limited to `frame` (x0, x1, y0, y1) when given."""
    ax.set_aspect("equal")
    if frame is not None:
        ax.set_xlim(frame[0], frame[1])
        ax.set_ylim(frame[2], frame[3])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_row(path: Path, xyz: np.ndarray, labels: np.ndarray, direction: np.ndarray, offset: float,
             frame: tuple[float, float, float, float]) -> None:
    """Side view of the row at `offset` [m] across `direction` ((2,) unit world xy): the cloud's
    voxels within ROW_HALF_WIDTH_M of the row line and inside `frame`, distance along the row
    against height z [m]."""
    n = np.array([-direction[1], direction[0]])
    along, across = xyz[:, :2] @ direction, xyz[:, :2] @ n
    span = _frame_corners(frame) @ direction
    sel = (np.abs(across - offset) <= ROW_HALF_WIDTH_M) & (along >= span.min()) & (along <= span.max())
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ax.scatter(along[sel], xyz[sel, 2], s=2.0, c=CLASS_COLORS[np.minimum(labels[sel], 5)] / 255.0, linewidths=0)
    ax.set_aspect("equal")
    ax.set_xlim(span.min(), span.max())
    ax.set_xlabel(f"along the row, direction ({direction[0]:.2f}, {direction[1]:.2f}) [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"Side view of one row ({sel.sum()} voxels within {ROW_HALF_WIDTH_M:g} m of the row line)",
                 fontsize=10)
    _save_figure(fig, path)


def plot_inventory(path: Path, tables: dict, frame: tuple[float, float, float, float] | None,
                   cloud_xyz: np.ndarray | None = None, cloud_labels: np.ndarray | None = None) -> None:
    """Top-down inventory (tables of data.inventory_files) over the faded cloud: trees as green
    discs of their trunk foot labelled with their id, posts as blue squares labelled P<id>,
    hanging fruit as orange dots; framed on `frame` (the route's) widened to every tree and post
    plus a metre (None and no objects: matplotlib's limits)."""
    trees, posts, fruit = tables["trees"], tables["posts"], tables["fruit"]
    xy = np.concatenate([np.column_stack([trees["trunk_x"], trees["trunk_y"]]), np.column_stack([posts["x"], posts["y"]])])
    if len(xy):
        lo, hi = xy.min(axis=0) - 1.0, xy.max(axis=0) + 1.0
        frame = (lo[0], hi[0], lo[1], hi[1]) if frame is None else (
            min(frame[0], lo[0]), max(frame[1], hi[0]), min(frame[2], lo[1]), max(frame[3], hi[1]))
    fig, ax = plt.subplots(figsize=(9, 7))
    if cloud_xyz is not None and len(cloud_xyz):
        xyz, lab = highest_per_cell(cloud_xyz, cloud_labels)
        ax.scatter(xyz[:, 0], xyz[:, 1], s=2.0, c=CLASS_COLORS[np.minimum(lab, 5)] / 255.0, linewidths=0, alpha=0.25)
    hanging = fruit["fallen"] == 0
    ax.scatter(fruit["x"][hanging], fruit["y"][hanging], s=4, c="tab:orange", linewidths=0,
               label=f"fruit ({int(hanging.sum())} hanging)")
    ax.scatter(trees["trunk_x"], trees["trunk_y"], s=60, facecolors="none", edgecolors="darkgreen", lw=1.4,
               label=f"trees ({len(trees['tree_id'])})")
    ax.scatter(posts["x"], posts["y"], s=50, marker="s", c="royalblue", label=f"posts ({len(posts['post_id'])})")
    for i, x, y in zip(trees["tree_id"], trees["trunk_x"], trees["trunk_y"]):
        ax.annotate(str(i), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7, color="darkgreen")
    for i, x, y in zip(posts["post_id"], posts["x"], posts["y"]):
        ax.annotate(f"P{i}", (x, y), xytext=(4, -9), textcoords="offset points", fontsize=7, color="royalblue")
    _top_down_axes(ax, frame)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Inventory (top-down): tree ids as in inventory/trees.csv, posts P<id> as in posts.csv", fontsize=10)
    _save_figure(fig, path)


def plot_views(path: Path, views: list[SampleView]) -> None:
    cols = ("image", "render (final map)", "reference labels", "rendered semantics (final map)")
    fig, axes = plt.subplots(len(views), 4, figsize=(13, 2.3 * len(views)), squeeze=False)
    for r, v in enumerate(views):
        panels = (v.image, v.render,
                  colorize(v.labels) if v.labels is not None else None,
                  colorize(v.rendered_labels) if v.rendered_labels is not None else None)
        for c, img in enumerate(panels):
            ax = axes[r, c]
            ax.axis("off")
            if img is not None:
                ax.imshow(img)
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
        axes[r, 0].text(-0.02, 0.5, v.title, transform=axes[r, 0].transAxes, rotation=90,
                        ha="right", va="center", fontsize=8)
    _save_figure(fig, path)


def plot_iou(path: Path, iou_sets: dict[str, dict[str, float]]) -> None:
    """`iou_sets`: set name (e.g. "training views") -> class name -> IoU (NaN/absent = not scored)."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.8 / max(len(iou_sets), 1)
    x = np.arange(len(CLASS_NAMES))
    for k, (name, iou) in enumerate(iou_sets.items()):
        vals = [iou.get(c, np.nan) if iou.get(c) is not None else np.nan for c in CLASS_NAMES]
        ax.bar(x + (k - (len(iou_sets) - 1) / 2) * width, vals, width, label=name)
    ax.set_xticks(x, CLASS_NAMES)
    ax.set_ylim(0, 1)
    ax.set_ylabel("IoU")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Per-class IoU")
    _save_figure(fig, path)


def metrics_tables(m: dict) -> str:
    """The markdown tables of a metrics.json dict (absent keys print as —)."""
    rows = [
        ("ATE [m]", "ate_train_m", "ate_val_m"),
        ("PSNR [dB]", "psnr_train_db", "psnr_val_db"),
        ("SSIM", "ssim_train", "ssim_val"),
        ("LPIPS (AlexNet)", "lpips_train", "lpips_val"),
        ("mIoU (6 classes)", "miou_tv", "miou_ho"),
        ("mIoU rendered from map.ply", "miou_tv_final", "miou_ho"),
        ("structural mIoU", "struct_miou_tv", "struct_miou_ho"),
        ("tree mIoU", "tree_miou_tv", "tree_miou_ho"),
    ]
    out = ["| metric | training | validation / held-out |", "|---|---|---|"]
    out += [f"| {name} | {format_metric(m.get(a))} | {format_metric(m.get(b))} |" for name, a, b in rows]
    out += ["", "| class | IoU training views | IoU held-out |", "|---|---|---|"]
    tv, ho = m.get("iou_tv") or {}, m.get("iou_ho") or {}
    out += [f"| {c} | {format_metric(tv.get(c))} | {format_metric(ho.get(c))} |" for c in CLASS_NAMES]
    out += ["", "| multi-view ceiling (mIoU; ground-truth depth and poses) | training | held-out |", "|---|---|---|",
            f"| the supervision labels | {format_metric(m.get('miou_tv_supervision'))} | — |",
            f"| their vote over the training keyframes that see each pixel | "
            f"{format_metric(m.get('miou_tv_multiview_vote'))} | {format_metric(m.get('miou_ho_multiview_vote'))} |",
            f"| share of held-out pixels a training keyframe sees | — | {format_metric(m.get('ho_multiview_coverage'))} |",
            f"| on those pixels: the map / the vote | — | {format_metric(m.get('miou_ho_seen'))} / "
            f"{format_metric(m.get('miou_ho_seen_vote'))} |"]
    out += ["", "| semantic point cloud | structural mIoU |", "|---|---|",
            f"| naive first-view transfer | {format_metric(m.get('cloud_struct_miou_naive'))} |",
            f"| fused (gates + voting) | {format_metric(m.get('cloud_struct_miou_fused'))} |",
            "", "| inventory (against ground truth, objects the cameras saw) | value |", "|---|---|"]
    out += [f"| {key} | {format_metric(m.get(key))} |" for key in (
        "tree_precision", "tree_recall", "trunk_rmse_m", "tree_height_mae_m", "post_precision", "post_recall",
        "fruit_count_mae", "fruit_f1")]
    out += ["", "| run | value |", "|---|---|"]
    for key in ("n_keyframes_train", "n_keyframes_val", "n_gaussians", "max_active_gaussians",
                "steps_per_keyframe_median", "wall_s"):
        out.append(f"| {key} | {format_metric(m.get(key))} |")
    return "\n".join(out)


def write_report(run_dir: Path, metrics: dict, trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                 cloud_xyz: np.ndarray | None, cloud_labels: np.ndarray | None,
                 views: list[SampleView], inventory: dict | None = None, title: str = "ArborSplat-TI run") -> Path:
    run_dir = Path(run_dir)
    frame = route_frame(trajectories)
    row = None
    if frame is not None and cloud_xyz is not None and len(cloud_xyz):
        direction = route_direction(trajectories)
        offset = pick_row(cloud_xyz, cloud_labels, direction, frame)
        row = None if offset is None else (direction, offset)
    plot_trajectories(run_dir / "trajectories.png", trajectories, cloud_xyz, cloud_labels, row)
    if row is not None:
        plot_row(run_dir / "row.png", cloud_xyz, cloud_labels, *row, frame)
    if views:
        plot_views(run_dir / "views.png", views)
    if inventory is not None:
        plot_inventory(run_dir / "inventory.png", inventory, frame, cloud_xyz, cloud_labels)
    plot_iou(run_dir / "iou.png", {"training views": metrics.get("iou_tv") or {},
                                   "held-out frames": metrics.get("iou_ho") or {}})
    text = [f"# {title}", "",
            "Protocol (paper Sec. IV-B): ATE = RMSE of keyframe robot positions after SE(3) Umeyama "
            "alignment without scale, per traversal; PSNR/SSIM over the full image with sky black in "
            "the target; labels = argmax of the rendered semantic channels, opacity < 0.1 → sky; IoU "
            "from one confusion matrix pooled over all evaluated pixels, ignore pixels excluded, "
            "classes absent from both reference and prediction left out. LPIPS: "
            f"{metrics.get('lpips_status', 'not computed')}.", "",
            metrics_tables(metrics), "",
            "## Trajectories", "", "![trajectories](trajectories.png)", ""]
    if row is not None:
        text += ["## One row, from the side", "", "![row](row.png)", ""]
    if inventory is not None:
        text += ["## Inventory", "", f"{len(inventory['trees']['tree_id'])} trees, {len(inventory['posts']['post_id'])} "
                 f"posts, {int((inventory['fruit']['fallen'] == 0).sum())} hanging fruit (inventory/trees.csv, "
                 "posts.csv, fruit.csv).", "", "![inventory](inventory.png)", ""]
    if views:
        text += ["## Sample views", "", "![views](views.png)", ""]
    text += ["## Per-class IoU", "", "![iou](iou.png)", ""]
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(text))
    return path
