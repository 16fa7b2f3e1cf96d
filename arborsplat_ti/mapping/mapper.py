"""The semantic Gaussian mapper: one call per keyframe, Fig. 1 steps 5-7 and the refinement.

    mapper = Mapper(cfg, device)
    result = mapper.process_keyframe(view)                         # fixed N steps
    result = mapper.process_keyframe(view, should_stop=arrived)    # until the next keyframe

Every step renders the active set from the keyframe with kernels.rasterize: colour from SH (degree
0 = RGB), semantic logits as extra channels. When the render and label resolutions agree (the CPU
default) one pass yields both; otherwise the class field is a second pass at the label resolution
over the same positions, covariances and opacities, without SH (paper Sec. III-B). The semantic
logits are not an input of the colour output, so L_c never reaches them; L_sem reaches them and,
through S and A, the geometry. Rows not visible in the step's render are left untouched by the
optimizer step (GaussianStore.step), so logits change only while active and visible.

Multi-view consistency (issue 15): a share of each keyframe's steps goes to past keyframes that
see the same place (`replay_*`, mapping/replay.py), by default on their semantic logits only; each
pixel's cross-entropy is weighted by its label's confidence (`label_confidence`), in which the
map's render before the keyframe is seeded votes; `refine_steps` adds a final pass over all
keyframes after the traversal, and `consolidate_epochs` a label consolidation: the semantic logits
alone fit to all keyframes' labels together on the final geometry.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from kernels.rasterize import rasterize

from ..classes import IGNORE, SKY
from .config import MapperConfig
from .gaussians import GaussianStore, SwapStats
from .losses import (LossBalancer, depth_loss, gaussian_window, normalized_logits, photometric_loss,
                     semantic_loss, sky_opacity_loss)
from .refinement import DensifyStats, RefineStats, refine
from .replay import KeyframeMemory, ReplayView, VisibleUnion
from .seeding import seed_gaussians
from .sh import eval_colors
from .views import KeyframeView, synthetic_view


def warm_up(cfg: MapperConfig, device: torch.device | str) -> float:
    """Map a synthetic keyframe (`views.synthetic_view`) with one step on a scratch mapper, so
    that every kernel a keyframe runs has run once: Taichi compiles (or loads from its cache)
    each kernel at its first call, about 3 s on the development CPU, which the first keyframe of
    the "until next" schedule would otherwise pay out of its time. Returns the seconds it took."""
    t0 = time.perf_counter()
    Mapper(cfg, device).process_keyframe(synthetic_view(cfg, device), should_stop=lambda: True)
    return time.perf_counter() - t0


@dataclass
class KeyframeResult:
    stamp_ns: int
    steps: int
    swap: SwapStats
    seeded: int
    refine: RefineStats
    loss_first: dict[str, float]
    loss_last: dict[str, float]
    psnr_db: float                      # training view right after its last step
    labels: np.ndarray | None           # (h, w) uint8 rendered labels right after the last step
    render: torch.Tensor                # (H, W, 3) float32 colour in [0, 1] right after the last step
    n_active_peak: int                  # most active Gaussians during this keyframe (after seeding or refinement)
    n_active: int                       # after refinement
    n_dormant: int
    weights: dict[str, float]           # loss weights 0.5 exp(-v_k) after the keyframe
    seconds: dict[str, float] = field(default_factory=dict)  # activate, confidence, seed, optimize, evaluate, refine
    replayed: int = 0                   # of the steps, those on past keyframes (replay)
    pairs: int = 0                      # Gaussian-pixel pairs its steps composited (forward + backward)


def store_lrs(cfg: MapperConfig) -> dict[str, float]:
    """Adam learning rate of each trainable field (semantic logits only when they are learned)."""
    lrs = {"means": cfg.lr_means * cfg.spatial_lr_scale_m, "log_scales": cfg.lr_log_scales,
           "quats": cfg.lr_quats, "opacity_logits": cfg.lr_opacity, "sh_dc": cfg.lr_sh_dc,
           "sh_rest": cfg.lr_sh_rest}
    if cfg.learns_semantics:
        lrs["sem_logits"] = cfg.lr_semantics
    return lrs


def psnr_db(render: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((render.clamp(0, 1) - target) ** 2).mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


class Mapper:
    def __init__(self, cfg: MapperConfig, device: torch.device | str = "cpu", spill_dir: Path | None = None):
        """`spill_dir`: where dormant Gaussians past cfg.dormant_ram_mb go (None: all stay in RAM)."""
        self.cfg = cfg.validate()
        self.device = torch.device(device)
        self.store = GaussianStore(self.device, cfg.sh_degree, lrs=store_lrs(cfg), adam_eps=cfg.adam_eps,
                                   voxel_size_m=cfg.voxel_size_m, max_active=cfg.max_active, spill_dir=spill_dir,
                                   dormant_ram_bytes=cfg.dormant_ram_mb * 2**20)
        self.balancer = LossBalancer(cfg.v_photo_init, cfg.v_sem, cfg.learn_v_sem)
        self.balancer_opt = torch.optim.Adam(self.balancer.parameters(), lr=cfg.lr_log_variance)
        self.window = gaussian_window(cfg.ssim_window, cfg.ssim_sigma).to(self.device)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.caps = cfg.class_ids(cfg.class_caps, "class_caps")
        self.floors = cfg.class_ids(cfg.class_floors, "class_floors")
        self.memory = KeyframeMemory(cfg.replay_voxel_m, cfg.replay_min_overlap, cfg.replay_views,
                                     keep_images=cfg.replay_geometry or cfg.refine_steps > 0)
        self.keyframes_done = 0
        self.final_pass_done = False
        self.pairs_composited = 0         # Gaussian-pixel pairs the optimisation steps composited,
                                          # forward + backward: the work a step's time follows

    # ------------------------------------------------------------------------------------------
    def process_keyframe(self, view: KeyframeView,
                         should_stop: Callable[[], bool] | None = None) -> KeyframeResult:
        """Map one keyframe: `should_stop` None = the fixed schedule (cfg.steps_per_keyframe steps),
        else optimize until it returns True (checked after each step; at least one step)."""
        t = {}
        t0 = time.perf_counter()
        replays = self.replay_set(view)                               # past keyframes that see this place
        swap = self.store.activate(view.points_world, self.visible_space(view, replays))  # 5. active/dormant swap
        t["activate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        confidence = self.label_confidence(view)                      # label weights, the map so far voting
        t["confidence"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        seeded = seed_gaussians(self.store, view, self.cfg)           # new Gaussians in voxels no active one holds
        t["seed"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        peak, pairs = self.store.n_active, self.pairs_composited
        stats = DensifyStats.zeros(peak, self.device)
        first, last, steps, replayed, refined, t["refine"] = None, None, 0, 0, None, 0.0
        refine_at = self.cfg.steps_per_keyframe - self.cfg.steps_after_refine
        while True:                                                   # 7. optimize until next / N steps
            if replays and self.replay_turn(steps):                   # a past keyframe, in turn
                self.replay_step(replays[replayed % len(replays)])
                replayed += 1
            else:                                                     # the new keyframe
                last = self.optimize_step(view, stats, confidence)
                first = first or last
            steps += 1
            if steps == refine_at and self.cfg.steps_after_refine:    # refine, the last steps to correct it
                t_refine = time.perf_counter()
                refined, stats = self.refine(view, stats), None
                t["refine"] = time.perf_counter() - t_refine
            if (steps >= self.cfg.steps_per_keyframe) if should_stop is None else should_stop():
                break
        t["optimize"] = time.perf_counter() - t0 - t["refine"]
        t0 = time.perf_counter()
        psnr, labels, render = self.evaluate(view)                    # training view right after its last step
        t["evaluate"] = time.perf_counter() - t0
        if refined is None:
            t0 = time.perf_counter()
            refined = self.refine(view, stats)                        # class-budgeted densification + pruning
            t["refine"] = time.perf_counter() - t0
        if self.remembers:
            self.memory.add(view, confidence)                         # for the keyframes to come
        self.keyframes_done += 1
        peak = max(peak, self.store.n_active)
        return KeyframeResult(view.stamp_ns, steps, swap, seeded, refined, first, last, psnr, labels, render, peak,
                              self.store.n_active, self.store.n_dormant, self.balancer.weights(), t, replayed,
                              self.pairs_composited - pairs)

    def final_pass(self) -> dict[str, float]:
        """The optional passes over all keyframes after the traversal, once: `refine_steps` steps
        of L_c + L_sem on every field (as the GS-SLAM systems report separately; keyframe by
        keyframe in mapping order, each its share with what it sees active), then
        `consolidate_epochs` rounds of label consolidation (`consolidate_labels`). Returns the
        steps and seconds of each."""
        if self.final_pass_done:                            # once (a resumed run may end twice)
            return {"steps": 0, "seconds": 0.0, "consolidation_steps": 0, "consolidation_seconds": 0.0}
        self.final_pass_done = True
        n, k = self.cfg.refine_steps, len(self.memory)
        t0 = time.perf_counter()
        for i in range(k if n else 0):
            replay = self.recall(i)
            self.store.activate(replay.view.points_world, replay.view.visible)
            for _ in range(n // k + (i < n % k)):
                self.optimize_step(replay.view, None, replay.confidence)
        t1 = time.perf_counter()
        consolidated = self.consolidate_labels()
        return {"steps": n if k else 0, "seconds": t1 - t0, "consolidation_steps": consolidated,
                "consolidation_seconds": time.perf_counter() - t1}

    def consolidate_labels(self) -> int:
        """Label consolidation: the semantic logits alone are fit to all keyframes' labels at
        once, geometry and colour frozen, so a Gaussian's class is what the views that see it
        say together instead of what the last of them said. With the geometry fixed, a pixel's
        normalised logits S / A are a fixed convex combination of its Gaussians' logits, so
        this is a convex problem (cross-entropy of a linear map) that round-robin Adam steps
        solve. Keyframes go in windows of `consolidate_window` consecutive ones, half
        overlapping, each window's visible space activated at once (the active set stays a few
        keyframes' on a long route); `consolidate_epochs` rounds per window, its keyframes in
        random order each round. Returns the steps taken."""
        k, w, cfg = len(self.memory), self.cfg.consolidate_window, self.cfg
        if cfg.consolidate_epochs == 0 or k == 0 or not cfg.learns_semantics:
            return 0
        starts = list(range(0, max(k - w, 0) + 1, w // 2))
        if starts[-1] + w < k:                              # the last window ends at the last keyframe
            starts.append(k - w)
        steps = 0
        for s in starts:
            window = [self.recall(i) for i in range(s, min(s + w, k))]
            self.store.activate(window[0].view.points_world, VisibleUnion.of([r.view.visible for r in window]))
            for _ in range(cfg.consolidate_epochs):
                for j in torch.randperm(len(window), generator=self.generator).tolist():
                    self.optimize_step(window[j].view, None, window[j].confidence, geometry=False)
                    steps += 1
        return steps

    # ------------------------------------------------------------------------------------------
    # Multi-view consistency: replay and label confidence
    # ------------------------------------------------------------------------------------------
    @property
    def replays(self) -> bool:
        """Replay runs: semantics-only replay needs a semantic field."""
        return self.cfg.replay and self.cfg.replay_views > 0 and (self.cfg.replay_geometry or self.cfg.learns_semantics)

    @property
    def remembers(self) -> bool:
        """Keyframes are kept for later: for replay or for the final pass."""
        return self.replays or self.cfg.refine_steps > 0 or self.cfg.consolidate_epochs > 0

    def replay_set(self, view: KeyframeView) -> list[ReplayView]:
        """The past keyframes replayed with this one, on the device (see mapping/replay.py)."""
        if not self.replays:
            return []
        return [self.recall(i) for i in self.memory.select(view.points_world, self.generator)]

    def recall(self, index: int) -> ReplayView:
        """The memory's keyframe `index` on the device, at the mapper's render size."""
        cfg = self.cfg
        return self.memory.materialise(index, self.device, cfg.render_width, cfg.render_height, cfg.near_m, cfg.far_m)

    def visible_space(self, view: KeyframeView, replays: list[ReplayView]):
        """What activation keeps besides the voxel rule: the keyframe's visible space, and with
        `replay_activate` the replayed keyframes' too."""
        return VisibleUnion.of([view.visible] + [r.view.visible for r in replays if self.cfg.replay_activate])

    def replay_turn(self, step: int) -> bool:
        """Whether step `step` goes to a replayed keyframe: 1 - replay_share_current of the steps,
        spread evenly, the first on the new keyframe."""
        r = 1.0 - self.cfg.replay_share_current
        return math.floor((step + 1) * r + 1e-9) > math.floor(step * r + 1e-9)

    def replay_step(self, replay: ReplayView) -> None:
        """One step on a past keyframe: L_sem where the active set covers it (and L_c with
        `replay_geometry`); semantic logits only, unless `replay_geometry`."""
        self.memory.keyframes[replay.index].uses += 1
        self.optimize_step(replay.view, None, replay.confidence, geometry=self.cfg.replay_geometry,
                           min_alpha=self.cfg.replay_min_alpha)

    @torch.no_grad()
    def label_confidence(self, view: KeyframeView) -> torch.Tensor | None:
        """(h, w) float32 weight of each pixel's cross-entropy, or None (`label_confidence` off):
        the target posterior's peak (the segmenter's relative score after the height prior's
        vetoes; 1 on sky), times `confidence_veto_weight` where the prior replaced the segmenter's
        class, times the map's agreement where the Gaussians of earlier keyframes cover the pixel
        (rendered opacity >= 0.5): 1 - s + s p(label) / max_c p(c) of their rendered class
        probabilities, s = `confidence_agreement`."""
        cfg = self.cfg
        if not cfg.label_confidence or view.labels is None or not cfg.learns_semantics:
            return None
        h, w = view.labels.shape
        conf = torch.ones((h, w), device=self.device)
        if view.posterior is not None:
            peak = torch.from_numpy(view.posterior).to(self.device).max(dim=0).values
            conf = torch.where(peak > 0, peak, conf)
        if view.vetoed is not None:
            conf[torch.from_numpy(view.vetoed).to(self.device)] *= cfg.confidence_veto_weight
        if self.store.n_active and cfg.confidence_agreement > 0:
            _, sem = self.render(view)
            prob = torch.softmax(normalized_logits(sem.logits, sem.alpha, cfg.opacity_norm, cfg.opacity_eps), dim=-1)
            lab = view.labels.clamp_max(prob.shape[-1] - 1)
            agree = prob.gather(-1, lab[..., None])[..., 0] / prob.max(dim=-1).values
            covered = (sem.alpha >= 0.5) & (view.labels != IGNORE) & (view.labels != SKY)
            s = cfg.confidence_agreement
            conf = torch.where(covered, conf * (1.0 - s + s * agree), conf)
        return conf

    # ------------------------------------------------------------------------------------------
    def render(self, view: KeyframeView):
        """Render the active set from the keyframe: (colour pass, semantic pass or None).

        The semantic pass is the colour pass itself when the resolutions agree."""
        cfg, a = self.cfg, self.store.active
        means, quats = a["means"], a["quats"]
        scales = torch.exp(a["log_scales"])
        opac = torch.sigmoid(a["opacity_logits"])
        colors = eval_colors(a["sh_dc"], a["sh_rest"], means, view.cam_center)
        logits = a["sem_logits"] if cfg.learns_semantics else None
        common = dict(near=cfg.near_m, far=cfg.far_m, alpha_max=cfg.alpha_max, eps2d=cfg.eps2d)
        if cfg.single_pass or logits is None:
            out = rasterize(means, quats, scales, opac, colors, logits, view.viewmat, view.K_render,
                            view.width, view.height, **common)
            return out, (out if logits is not None else None)
        out = rasterize(means, quats, scales, opac, colors, None, view.viewmat, view.K_render,
                        view.width, view.height, **common)
        if not cfg.semantic_moves_geometry:     # L_sem reaches the logits only
            means, quats, scales, opac = (t.detach() for t in (means, quats, scales, opac))
        sem = rasterize(means, quats, scales, opac, torch.zeros_like(colors), logits, view.viewmat,
                        view.K_label, view.label_width, view.label_height, **common)
        return out, sem

    def optimize_step(self, view: KeyframeView, stats: DensifyStats | None, confidence: torch.Tensor | None = None,
                      geometry: bool = True, min_alpha: float | None = None) -> dict[str, float]:
        """One Adam step on the keyframe; returns the loss values.

        stats: densification statistics to accumulate (None: not counted, a replayed view);
        confidence: (h, w) weights of the cross-entropy; geometry False: L_sem only and only the
        semantic logits step; min_alpha: supervise semantics only where the render's opacity
        reaches it (a replayed view, whose surface may be dormant)."""
        cfg = self.cfg
        self.store.zero_grad()
        self.balancer_opt.zero_grad(set_to_none=True)
        out, sem = self.render(view)
        l_photo = photometric_loss(out.color, view.image, self.window, cfg.ssim_weight) if geometry else None
        l_sem = None
        if cfg.learns_semantics and view.labels is not None:
            weights = confidence
            if min_alpha is not None:
                covered = (sem.alpha.detach() >= min_alpha).to(torch.float32)
                weights = covered if weights is None else weights * covered
            l_sem = semantic_loss(sem.logits, sem.alpha, view.labels, cfg.opacity_norm, cfg.opacity_eps, weights)
        if l_photo is None and l_sem is None:
            return {}
        total = self.balancer(l_photo, l_sem)
        if geometry and cfg.depth_weight > 0 and view.depth_m is not None:
            total = total + cfg.depth_weight * depth_loss(out.depth, out.alpha, view.depth_m)
        if geometry and cfg.sky_opacity_weight > 0 and view.sky is not None:
            total = total + cfg.sky_opacity_weight * sky_opacity_loss(out.alpha, view.sky)
        total.backward()
        if stats is not None:
            stats.accumulate(out.means2d_grad, out.visible, out.radii, view.width, view.height)
        passes = [out] if sem is None or sem is out else [out, sem]
        visible = out.visible if len(passes) == 1 else (out.visible | sem.visible)
        self.pairs_composited += sum(r.stats.pairs_forward + r.stats.pairs_backward for r in passes)
        self.store.step(visible, None if geometry else ("sem_logits",))
        if geometry:
            self.balancer_opt.step()
        nan = float("nan")
        return {"photo": float(l_photo.detach()) if l_photo is not None else nan,
                "sem": float(l_sem.detach()) if l_sem is not None else nan, "total": float(total.detach())}

    @torch.no_grad()
    def evaluate(self, view: KeyframeView) -> tuple[float, np.ndarray | None, torch.Tensor]:
        """PSNR of the colour render against the photometric target, the rendered labels (argmax
        of the semantic channels, sky where the accumulated opacity is below sky_alpha) and the
        (H, W, 3) colour render clamped to [0, 1] (black when nothing is active)."""
        if self.store.n_active == 0:
            color = torch.zeros_like(view.image)
            return psnr_db(color, view.image), None, color
        out, sem = self.render(view)
        color = out.color.clamp(0, 1)
        psnr = psnr_db(out.color, view.image)
        if sem is None:
            return psnr, None, color
        labels = torch.argmax(sem.logits, dim=-1)
        labels[sem.alpha < self.cfg.sky_alpha] = SKY
        return psnr, labels.to(torch.uint8).cpu().numpy(), color

    def refine(self, view: KeyframeView, stats: DensifyStats) -> RefineStats:
        cfg = self.cfg
        return refine(self.store, stats, budget=cfg.budget, grad_threshold=cfg.densify_grad_threshold,
                      split_scale_m=cfg.split_scale_m, split_factor=cfg.split_factor,
                      prune_min_opacity=cfg.prune_min_opacity, prune_max_scale_m=cfg.prune_max_scale_m,
                      prune_max_radius_px=cfg.prune_max_screen_frac * view.width,
                      viewmat=view.viewmat, K_label=view.K_label, labels=view.labels_np,
                      caps=self.caps, floors=self.floors, generator=self.generator)

    # ------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"store": self.store.state_dict(), "balancer": self.balancer.state_dict(),
                "balancer_opt": self.balancer_opt.state_dict(), "generator": self.generator.get_state(),
                "keyframes_done": self.keyframes_done, "memory": self.memory.state_dict(),
                "final_pass_done": self.final_pass_done}

    def load_state_dict(self, state: dict) -> None:
        self.store.load_state_dict(state["store"])
        self.balancer.load_state_dict(state["balancer"])
        self.balancer_opt.load_state_dict(state["balancer_opt"])
        self.generator.set_state(state["generator"])
        self.keyframes_done = int(state["keyframes_done"])
        self.memory.load_state_dict(state["memory"])
        self.final_pass_done = bool(state["final_pass_done"])
