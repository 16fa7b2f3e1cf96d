"""Scoring a semantic cloud at reference frames (paper Sec. IV-B, "Semantics").

Voxel centres are projected through each reference frame's camera with a z-buffer, and the
covered pixels are scored against the frame's reference labels with the pooled confusion matrix
of `arborsplat_ti.evaluation.semantic` (structural mIoU over ground, canopy, trunk and trellis;
classes absent from both reference and prediction left out; reference ignore pixels excluded).

Footprint (the paper does not give one): a voxel covers the pixels whose centres lie within
f · r / z of its projected centre, with r = `radius_m` (default half the 10 cm voxel, so the
footprint is the voxel's own apparent size) and f the mean focal length, always including the
pixel its centre falls in; the nearest voxel wins a pixel. `radius_m = 0` gives plain
one-pixel projection of the centres (much lower coverage: a cloud is sparse at 10 cm). Voxels
nearer than `near_m` are skipped and footprints are capped at `max_radius_px`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np
import torch

from ..classes import IGNORE
from .semantic import ConfusionMatrix, structural_miou

_INT64_MAX = torch.iinfo(torch.int64).max
_CHUNK = 1 << 22


@dataclass
class ReferenceView:
    """A reference frame: camera, pose and reference labels at the camera's resolution."""

    name: str
    K: np.ndarray              # (3, 3)
    width: int
    height: int
    T_world_cam: np.ndarray    # (4, 4)
    labels: np.ndarray         # (H, W) uint8, 255 = ignore


@dataclass
class ViewScore:
    """One reference frame's share of a cloud's score (the per-frame records, frames.npz)."""

    name: str
    counts: np.ndarray         # (C, C + 1) confusion counts of its covered pixels
    covered_pixels: int
    total_pixels: int


@dataclass
class CloudScore:
    confusion: ConfusionMatrix
    covered_pixels: int        # pixels covered by a projected voxel (all reference frames)
    total_pixels: int          # all pixels of the reference frames
    views: int
    per_view: list[ViewScore] = field(default_factory=list)   # in scoring order; they sum to the above

    def merged(self, other: "CloudScore") -> "CloudScore":
        return CloudScore(self.confusion.merged(other.confusion), self.covered_pixels + other.covered_pixels,
                          self.total_pixels + other.total_pixels, self.views + other.views,
                          self.per_view + other.per_view)

    @property
    def coverage(self) -> float:
        return self.covered_pixels / self.total_pixels if self.total_pixels else float("nan")

    @property
    def structural_miou(self) -> float:
        return structural_miou(self.confusion)

    def summary(self) -> dict:
        s = self.confusion.summary()
        return {"miou_structural": s["miou_structural"], "miou": s["miou"], "iou": s["iou"],
                "accuracy": s["accuracy"], "evaluated_pixels": s["pixels"],
                "covered_pixels": self.covered_pixels, "coverage": round(self.coverage, 6),
                "views": self.views}


def project_labels(xyz: np.ndarray, labels: np.ndarray, view: ReferenceView, radius_m: float = 0.05,
                   near_m: float = 0.1, max_radius_px: int = 64) -> np.ndarray:
    """(H, W) uint8 label image of the cloud seen from `view` (z-buffered footprints); IGNORE where uncovered."""
    H, W = int(view.height), int(view.width)
    out = np.full((H, W), IGNORE, np.uint8)
    if len(xyz) == 0:
        return out
    T = np.asarray(view.T_world_cam, np.float64)
    K = np.asarray(view.K, np.float64)
    pc = (np.asarray(xyz, np.float64) - T[:3, 3]) @ T[:3, :3]
    z = pc[:, 2]
    front = z > near_m
    idx = np.flatnonzero(front)
    pc, z = pc[front], z[front]
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    r = 0.5 * (K[0, 0] + K[1, 1]) * radius_m / z
    k = np.clip(np.ceil(r - 0.5), 0, max_radius_px).astype(np.int64)
    vis = (u + k + 1 >= 0) & (u - k - 1 < W) & (v + k + 1 >= 0) & (v - k - 1 < H)
    idx, z, u, v, r, k = idx[vis], z[vis], u[vis], v[vis], r[vis], k[vis]
    if len(idx) == 0:
        return out

    best = torch.full((H * W,), _INT64_MAX, dtype=torch.int64)
    zbits = torch.from_numpy(z.astype(np.float32)).view(torch.int32).to(torch.int64)  # z > 0: bits sort as floats
    packed_all = (zbits << 32) | torch.arange(len(idx), dtype=torch.int64)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    for kk in np.unique(k):
        sel_all = np.flatnonzero(k == kk)
        d = np.arange(-kk, kk + 1)
        dj, di = np.meshgrid(d, d, indexing="xy")
        dj, di = dj.reshape(-1), di.reshape(-1)
        step = max(1, _CHUNK // len(dj))
        for s in range(0, len(sel_all), step):
            sel = sel_all[s: s + step]
            j = u0[sel, None] + dj[None]
            i = v0[sel, None] + di[None]
            dist2 = (j + 0.5 - u[sel, None]) ** 2 + (i + 0.5 - v[sel, None]) ** 2
            ok = ((dist2 <= r[sel, None] ** 2) | ((dj == 0) & (di == 0))[None]) & (j >= 0) & (j < W) & (i >= 0) & (i < H)
            rows = np.nonzero(ok)
            pix = torch.from_numpy(i[ok] * W + j[ok])
            best.scatter_reduce_(0, pix, packed_all[torch.from_numpy(sel[rows[0]])], reduce="amin")
    covered = best != _INT64_MAX
    winner = (best[covered] & 0xFFFFFFFF).numpy()
    flat = out.reshape(-1)
    flat[covered.numpy()] = np.asarray(labels)[idx[winner]]
    return out


def score_clouds(clouds: Mapping[str, tuple[np.ndarray, np.ndarray]], views: Iterable[ReferenceView],
                 radius_m: float | Mapping[str, float] = 0.05, near_m: float = 0.1,
                 max_radius_px: int = 64) -> dict[str, CloudScore]:
    """Score several clouds ({name: (xyz (N, 3), labels (N,))}) at the same views, in one pass
    over the views (each view's labels are needed only while it is scored). `radius_m` is one
    footprint radius for all, or one per cloud name."""
    radii = {name: float(radius_m[name] if isinstance(radius_m, Mapping) else radius_m) for name in clouds}
    cms = {name: ConfusionMatrix() for name in clouds}
    covered = {name: 0 for name in clouds}
    per_view: dict[str, list[ViewScore]] = {name: [] for name in clouds}
    total = n_views = 0
    for view in views:
        labels_ref = np.asarray(view.labels)
        if labels_ref.shape != (int(view.height), int(view.width)):
            raise ValueError(f"reference {view.name}: labels {labels_ref.shape} do not match the "
                             f"camera's {view.width}x{view.height}")
        for name, (xyz, labels) in clouds.items():
            pred = project_labels(xyz, labels, view, radii[name], near_m, max_radius_px)
            hit = pred != IGNORE
            view_cm = ConfusionMatrix().update(labels_ref[hit], pred[hit])
            cms[name].counts += view_cm.counts
            covered[name] += int(hit.sum())
            per_view[name].append(ViewScore(view.name, view_cm.counts, int(hit.sum()), labels_ref.size))
        total += labels_ref.size
        n_views += 1
    return {name: CloudScore(cms[name], covered[name], total, n_views, per_view[name]) for name in clouds}


def score_cloud(xyz: np.ndarray, labels: np.ndarray, views: Iterable[ReferenceView], radius_m: float = 0.05,
                near_m: float = 0.1, max_radius_px: int = 64) -> CloudScore:
    """Pooled confusion over the covered pixels of every reference view."""
    return score_clouds({"cloud": (xyz, labels)}, views, radius_m, near_m, max_radius_px)["cloud"]
