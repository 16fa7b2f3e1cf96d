"""Semantics-aware map refinement (paper Sec. III-C): densification with a class budget, and pruning.

During a keyframe's optimization, `DensifyStats.accumulate` adds, for every Gaussian visible in
the step's render, the norm of its projected-mean gradient in NDC units (pixel gradient times
W/2, H/2, as gsplat; INRIA's threshold 2e-4 applies to it) and counts the step. At the end of the
keyframe `refine`:

1. candidates: visible Gaussians whose mean gradient (accumulated norm / visible steps) exceeds
   the threshold, ranked by it;
2. each candidate's class is read from its projection into the keyframe's corrected label map
   (not from its logits); candidates projecting outside the map or onto ignore pixels are
   "unlabelled" (IGNORE) and compete only in the global pool;
3. `allocate_budget` (eq. 3) picks at most B of them (B limited by the room left under the active
   cap);
4. each selected candidate adds exactly one Gaussian: small ones (largest std dev <= split scale)
   are cloned (an identical copy, INRIA), large ones are split (the parent moves to one sample of
   its own distribution and a child to another, both shrunk by the split factor; the parent's
   moments are reset, the child's start at zero);
5. pruning removes transparent Gaussians (opacity below the minimum), oversized ones (largest std
   dev above the world limit, or a screen radius above a share of the image width during this
   keyframe) and rows with non-finite parameters.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..classes import CLASS_NAMES, IGNORE, NUM_CLASSES
from .gaussians import GaussianStore


# --------------------------------------------------------------------------------------------
# Eq. 3: class-budgeted allocation
# --------------------------------------------------------------------------------------------
def allocate_budget(candidate_classes, candidate_scores, budget: int,
                    caps: dict[int, float] | None = None,
                    floors: dict[int, float] | None = None) -> np.ndarray:
    """Indices of the candidates refined under budget B (paper eq. 3), best score first.

    candidate_classes: (n,) int class ids (any value; ids without a cap or floor, e.g. IGNORE for
    unlabelled candidates, are bounded only by their demand). candidate_scores: (n,) float, higher
    is better (ties: lower index first). caps: class -> kappa_c in [0, 1]; floors: class -> phi_c >= 0.

    1. a_c = min(|D_c|, floor(kappa_c B)) with a cap, else |D_c|; within a capped class the
       highest-scoring candidates are the eligible ones;
    2. q_c = min(floor(B phi_c / sum phi), a_c): the q_c best eligible of class c are reserved;
    3. the remaining B - sum q_c slots go to the other eligible candidates by global rank, so
       unused reservations (floor(B phi_bar_c) > a_c) and rounding remainders return to this pool.
    With neither caps nor floors this is the top-B by score. The result depends only on the ratios
    of the floors (scale invariance)."""
    classes = np.asarray(candidate_classes).astype(np.int64).reshape(-1)
    scores = np.asarray(candidate_scores, dtype=np.float64).reshape(-1)
    if classes.shape != scores.shape:
        raise ValueError(f"{classes.shape[0]} classes but {scores.shape[0]} scores")
    if not np.isfinite(scores).all():
        raise ValueError("candidate scores must be finite")
    budget = int(budget)
    if budget <= 0 or classes.size == 0:
        return np.zeros(0, np.int64)
    caps = dict(caps or {})
    floors = {c: float(f) for c, f in (floors or {}).items()}
    for c, k in caps.items():
        if not 0.0 <= k <= 1.0:
            raise ValueError(f"cap of class {c} must be in [0, 1], got {k}")
    if any(f < 0 for f in floors.values()):
        raise ValueError(f"floor shares must be >= 0, got {floors}")
    order = np.lexsort((np.arange(classes.size), -scores))   # global rank: score desc, index asc
    rank_classes = classes[order]
    eligible = np.ones(classes.size, bool)                    # over ranked positions
    reserved = np.zeros(classes.size, bool)
    phi_total = sum(floors.values())
    for c in np.unique(rank_classes):
        pos = np.nonzero(rank_classes == c)[0]               # this class, best first
        a_c = pos.size
        if c in caps:
            a_c = min(a_c, int(math.floor(caps[c] * budget + 1e-9)))
            eligible[pos[a_c:]] = False
        if phi_total > 0 and floors.get(c, 0.0) > 0:
            q_c = min(int(math.floor(budget * floors[c] / phi_total + 1e-9)), a_c)
            reserved[pos[:q_c]] = True
    left = budget - int(reserved.sum())
    pool = np.nonzero(eligible & ~reserved)[0][:max(left, 0)]
    chosen = np.sort(np.concatenate([np.nonzero(reserved)[0], pool]))
    return order[chosen]


# --------------------------------------------------------------------------------------------
# Densification statistics over one keyframe's steps
# --------------------------------------------------------------------------------------------
@dataclass
class DensifyStats:
    grad_sum: torch.Tensor     # (N,) float32 sum of NDC gradient norms over visible steps
    count: torch.Tensor        # (N,) int32 steps in which the Gaussian was visible
    max_radius: torch.Tensor   # (N,) int32 largest screen radius [px] seen

    BYTES_PER_GAUSSIAN = 12

    @staticmethod
    def zeros(n: int, device) -> "DensifyStats":
        return DensifyStats(torch.zeros(n, device=device), torch.zeros(n, dtype=torch.int32, device=device),
                            torch.zeros(n, dtype=torch.int32, device=device))

    def accumulate(self, means2d_grad: torch.Tensor, visible: torch.Tensor, radii: torch.Tensor,
                   width: int, height: int) -> None:
        g = means2d_grad * torch.tensor([0.5 * width, 0.5 * height], device=means2d_grad.device)
        norm = g.norm(dim=1)
        self.grad_sum += torch.where(visible, norm, torch.zeros_like(norm))
        self.count += visible.to(torch.int32)
        self.max_radius = torch.maximum(self.max_radius, radii.to(torch.int32))

    def mean_grad(self) -> torch.Tensor:
        return self.grad_sum / self.count.clamp_min(1).to(torch.float32)


@dataclass
class RefineStats:
    candidates: int = 0
    selected: int = 0
    cloned: int = 0
    split: int = 0
    pruned: int = 0
    selected_per_class: dict[str, int] = field(default_factory=dict)  # class name (or "unlabelled")


def candidate_classes(means: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor,
                      labels: np.ndarray | None) -> np.ndarray:
    """Class of each mean from its projection into a label map (h, w); IGNORE outside it."""
    n = means.shape[0]
    if labels is None or n == 0:
        return np.full(n, IGNORE, np.int64)
    h, w = labels.shape
    pc = means.detach().double() @ viewmat[:3, :3].T.double().to(means.device) + viewmat[:3, 3].double().to(means.device)
    z = pc[:, 2]
    Kd = K.double().to(means.device)
    u = torch.floor(pc[:, 0] / z.clamp_min(1e-9) * Kd[0, 0] + Kd[0, 2])
    v = torch.floor(pc[:, 1] / z.clamp_min(1e-9) * Kd[1, 1] + Kd[1, 2])
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(n, IGNORE, np.int64)
    idx = torch.nonzero(inside).squeeze(1).cpu().numpy()
    out[idx] = labels[v[inside].long().cpu().numpy(), u[inside].long().cpu().numpy()]
    return out


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz (any norm) -> (N, 3, 3)."""
    q = q / q.norm(dim=1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(-1, 3, 3)


def refine(store: GaussianStore, stats: DensifyStats, *, budget: int, grad_threshold: float,
           split_scale_m: float, split_factor: float, prune_min_opacity: float,
           prune_max_scale_m: float, prune_max_radius_px: float,
           viewmat: torch.Tensor, K_label: torch.Tensor, labels: np.ndarray | None,
           caps: dict[int, float] | None, floors: dict[int, float] | None,
           generator: torch.Generator) -> RefineStats:
    """Densify (class-budgeted) and prune the active set after a keyframe's optimization."""
    out = RefineStats()
    n = store.n_active
    if n == 0:
        return out
    rows = store.active_rows()
    # Prune decisions are taken on the rows as they are now (their radii belong to this keyframe);
    # rows to be pruned are not densified.
    scales = torch.exp(rows.fields["log_scales"])
    finite = torch.stack([torch.isfinite(v.reshape(n, -1)).all(1) for v in rows.fields.values()]).all(0)
    prune_old = ((torch.sigmoid(rows.fields["opacity_logits"]) < prune_min_opacity)
                 | (scales.max(1).values > prune_max_scale_m)
                 | (stats.max_radius.to(torch.float32) > prune_max_radius_px)
                 | ~finite)

    mean_grad = stats.mean_grad()
    cand = torch.nonzero((stats.count > 0) & (mean_grad > grad_threshold) & ~prune_old).squeeze(1)
    out.candidates = int(cand.numel())
    classes = candidate_classes(rows.fields["means"][cand], viewmat, K_label, labels)
    pick = allocate_budget(classes, mean_grad[cand].cpu().numpy(), min(budget, store.room()), caps, floors)
    chosen = cand[torch.as_tensor(pick, dtype=torch.int64, device=cand.device)]
    out.selected = int(chosen.numel())
    for c in np.unique(classes[pick]):
        key = CLASS_NAMES[c] if 0 <= c < NUM_CLASSES else "unlabelled"
        out.selected_per_class[key] = int((classes[pick] == c).sum())

    if out.selected:
        big = scales[chosen].max(1).values > split_scale_m
        split_idx, clone_idx = chosen[big], chosen[~big]
        out.split, out.cloned = int(split_idx.numel()), int(clone_idx.numel())
        new_fields = {k: torch.cat([v[clone_idx], v[split_idx]]) for k, v in rows.fields.items()}
        if out.split:
            # Two samples of each split Gaussian's distribution: one for the parent, one for the child.
            R = quat_to_rotmat(rows.fields["quats"][split_idx])
            s = scales[split_idx]
            eps = torch.randn((2, out.split, 3), generator=generator).to(s.device)
            offsets = torch.einsum("nij,knj->kni", R, eps * s[None])
            parent_mean = rows.fields["means"][split_idx] + offsets[0]
            child_mean = rows.fields["means"][split_idx] + offsets[1]
            shrunk = rows.fields["log_scales"][split_idx] - math.log(split_factor)
            new_fields["means"][out.cloned:] = child_mean
            new_fields["log_scales"][out.cloned:] = shrunk
            store.replace_active_rows(split_idx, {"means": parent_mean, "log_scales": shrunk})
        store.add(new_fields)
    new = store.n_active - n
    prune_new = torch.zeros(new, dtype=torch.bool, device=prune_old.device)
    prune = torch.cat([prune_old, prune_new])
    out.pruned = int(prune.sum())
    if out.pruned:
        store.keep_active(~prune)
    return out
