"""Mapper configuration: every value of the paper (Sec. III-B, III-C, IV-D) named and documented.

Defaults are the CPU scale (2 cores, no GPU), chosen by measurement on generated pear and apple
harvesting sequences (see `MapperConfig` field comments and the mapping README section); `paper()`
returns the paper's full scale. Ablation switches (Table IV) are plain fields; `apply_variant`
maps the variant names of tools/map.py onto them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..classes import CLASS_NAMES


@dataclass
class MapperConfig:
    # ---- Memory management (Sec. III-B, after AgriGS-SLAM) -----------------------------------
    voxel_size_m: float = 0.1            # paper: fixed 0.1 m voxels for the active/dormant split
    max_active: int = 400_000            # active cap; growth (seeding, densification) stops at it.
                                         # Paper: 3.6e6 (a 24 GB RTX 4090); CPU: 4e5 keeps the
                                         # per-step cost bounded on 2 cores
    dormant_ram_mb: float = 256.0        # dormant Gaussians kept in host RAM (256 B each with RGB
                                         # colour: 1 M); past it the blocks the robot met longest
                                         # ago go to RUN_DIR/dormant/ (a long route's map on disk),
                                         # never those the latest keyframe met (its working set)
    max_point_depth_m: float = 20.0      # LiDAR returns beyond this depth are not used (= far_m)
    max_stereo_depth_m: float = 6.0      # stereo points beyond this depth are not used: the
                                         # generated stereo's median |error| is 0.07 m at 2-4 m,
                                         # 0.24 m at 4-6 m, 0.76 m at 6-8 m, 2-3 m beyond 10 m
                                         # (vs depth_gt, pear harvesting 320x200), and a Gaussian seeded off its
                                         # surface is a floater in every other view. LiDAR covers
                                         # the far range
    activate_visible: bool = True        # besides the paper's voxel rule, activate what the keyframe
                                         # sees: Gaussians in front of (or within noise of) its stereo
                                         # surface or against its sky. With the voxel rule alone, a
                                         # Gaussian off every later keyframe's surface voxels (a
                                         # floater, one seeded from noisy depth, a crown edge over
                                         # the sky) is never active again, so no view corrects it,
                                         # and the final map renders it everywhere (measured: the
                                         # final map at the training poses scored 0.31 mIoU against
                                         # 0.61 right after each keyframe's optimization)
    lidar_points: bool = True            # LiDAR returns in the camera's view join the keyframe's
                                         # points (activation and seeding), sky returns discarded
                                         # (paper Sec. IV-A); False: stereo points only
    background_block_px: int = 8         # background shell: render-grid blocks of this size that
    background_min_share: float = 0.25   # hold no point and are not sky; when at least this share
    background_depth_m: float = 15.0     # of the non-sky blocks is empty (a depth sensor that sees
    background_stride_px: int = 2        # only part of the image), each empty block gets points
                                         # at this depth, one per stride x stride render pixels, so
                                         # the view renders them instead of black. Generated
                                         # orchards leave 3-12 % empty (stereo to 6 m + LiDAR; 3 sequences,
                                         # 160x100 to 480x300): none;
                                         # stereo over the lower half only: 46-52 %

    # ---- Rendering -----------------------------------------------------------------------------
    render_width: int = 240              # colour render / photometric target resolution.
    render_height: int = 150             # Paper: 960x600. CPU: 240x150 = the label resolution, so
                                         # colour and semantics come out of one rasterizer pass
    label_width: int = 240               # semantic supervision resolution (paper: 240x150)
    label_height: int = 150
    near_m: float = 0.01                 # near plane (ARCHITECTURE "Image formation")
    far_m: float = 20.0                  # far plane. AgriGS-SLAM: 10 m; the generated orchards put
                                         # 15-30 % of the non-sky pixels beyond 10 m (rows seen
                                         # end-on), which would render black: measured PSNR bound
                                         # 18 dB at 10 m, 23 dB at 20 m (with LiDAR points)
    alpha_max: float = 0.99              # per-Gaussian alpha clamp (INRIA 3DGS, gsplat master)
    eps2d: float = 0.3                   # 2D covariance dilation [px^2]
    sh_degree: int = 0                   # colour SH degree 0..3 (0 = RGB only). The paper renders
                                         # the semantic pass without SH; its colour degree is not
                                         # stated. 0 at the CPU scale: each keyframe is optimized
                                         # from one view only, so view dependence is unconstrained

    # ---- Seeding (new Gaussians from the keyframe's stereo points) -----------------------------
    seed_pixel_stride: int = 1           # one candidate point per stride x stride render pixels
    init_opacity: float = 0.1            # AgriGS-SLAM: new Gaussians at opacity 0.1
    seed_knn: int = 3                    # scale = mean distance to this many nearest neighbours
    seed_scale_factor: float = 0.5       # initial std dev = factor x mean neighbour distance. 0.5:
                                         # less bleed across silhouettes (sky, thin structures);
                                         # 1.0 / 0.5 / 0.3 measured 0.670 / 0.682 / 0.684 mIoU, the
                                         # last with holes in the ground (pear, keyframes 5-9)
    seed_scale_min_m: float = 0.002      # clamp of the initial scale
    seed_scale_max_m: float = 0.2
    seed_semantics: str = "posterior"    # "posterior": log of the keyframe's target posterior at
                                         # the seed's pixel (floored at 1e-2), then learned through
                                         # L_sem; "zero": uniform start. Posterior measured +0.01
                                         # mIoU and +1.3 dB (pear, keyframes 5-9, 30 steps). Without
                                         # the semantic loss seeds always start at zero (no semantic
                                         # field is learned, Table IV)

    # ---- Optimization (Sec. III-B, eq. 4) -------------------------------------------------------
    steps_per_keyframe: int = 40         # the "fixed N steps per keyframe" schedule (tests, CPU
                                         # comparisons). The online schedule ("until next") runs
                                         # until the next keyframe arrives; paper medians 9-15
    lr_means: float = 1.6e-4             # INRIA 3DGS position lr, times spatial_lr_scale_m
    spatial_lr_scale_m: float = 5.0      # scene scale for the position lr (one orchard alley view)
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh_dc: float = 1e-2               # 4x INRIA's 2.5e-3: ~30 steps per keyframe, not 30k
                                         # iterations (+1.3 dB measured)
    lr_sh_rest: float = 2.5e-3 / 20.0
    lr_semantics: float = 0.1            # semantic logits (0.01 / 0.02 / 0.05 / 0.1 measured 0.60 /
                                         # 0.63 / 0.65 / 0.67 mIoU)
    lr_log_variance: float = 1e-2        # v_photo (and v_sem when learned)
    adam_eps: float = 1e-15              # INRIA 3DGS
    ssim_weight: float = 0.2             # L_c = 0.8 L1 + 0.2 (1 - SSIM) (AgriGS-SLAM)
    ssim_window: int = 11                # Gaussian SSIM window (INRIA 3DGS)
    ssim_sigma: float = 1.5
    v_sem: float = -2.5                  # pinned semantic log-variance: weight 0.5 e^2.5 = 6.09
    v_photo_init: float = 0.0            # learnable photometric log-variance, from 0
    opacity_eps: float = 1e-3            # eq. 2: softmax(S / max(A, eps))
    depth_weight: float = 0.0            # weight of L_d, the rendered depth against the stereo
                                         # depth (beyond the paper; mapping/losses.depth_loss),
                                         # added to eq. 4's sum; 0 = none
    sky_opacity_weight: float = 1.0      # weight of L_sky, the rendered opacity on the depth model's
                                         # sky (beyond the paper; mapping/losses.sky_opacity_loss):
                                         # the photometric target is black there, so a Gaussian over
                                         # the sky can turn black instead of transparent and then
                                         # hides what other views see behind it (the demo, two seeds,
                                         # footprint activation: HO PSNR 15.39 -> 15.87 dB; README); 0 = none
    sky_alpha: float = 0.1               # evaluation: rendered opacity below this -> sky (Sec. IV-B)

    # ---- Refinement (Sec. III-C) ---------------------------------------------------------------
    budget: int = 4000                   # B new Gaussians per refinement. Paper: 75k
    densify_grad_threshold: float = 2e-4 # mean NDC-space gradient norm of a candidate (INRIA 3DGS)
    split_scale_m: float = 0.03          # candidates larger than this are split, smaller cloned
    split_factor: float = 1.6            # split children shrink by this factor (INRIA 3DGS)
    prune_min_opacity: float = 0.005     # transparent: opacity below this (INRIA 3DGS)
    prune_max_scale_m: float = 0.5       # oversized in the world: largest std dev above this
    prune_max_screen_frac: float = 0.25  # oversized on screen: radius above this share of the width
    steps_after_refine: int = 0          # the keyframe's last steps come after its refinement, so its
                                         # own view corrects the clones and splits (a clone doubles the
                                         # opacity where it sits); 0 = the paper: refine after the last
                                         # step, and the next keyframe corrects them from its pose.
                                         # A keyframe given fewer steps (--realtime) refines at its end
    class_caps: dict[str, float] = field(default_factory=dict)    # kappa_c in [0, 1] by class name
    class_floors: dict[str, float] = field(default_factory=dict)  # phi_c >= 0 by class name

    # ---- Multi-view consistency (issue 15; mapping/replay.py) -----------------------------------
    # Off by default (`--variant replay` turns on replay and label confidence): measured with 60
    # steps per keyframe (40 on the new one) against the mapper without them at 40, TV mIoU moved
    # -0.001 to +0.004 and HO mIoU +0.000 (demo, a pear sequence, a held-out generator seed), PSNR
    # train +0.4-0.5 dB, for 1.5x the steps; confidence alone moved TV by -0.001.
    replay: bool = False                 # keyframe replay: past keyframes that see the new one's
                                         # surroundings are optimised again while it is mapped
    replay_share_current: float = 2 / 3  # share of a keyframe's steps on the new keyframe; the
                                         # others go to replayed ones, in turn (Gaussian-SLAM: 0.4).
                                         # 2/3 with 60 steps keeps 40 on the new keyframe; 0.5 with
                                         # 40 steps measured PSNR train -3.5 dB, TV mIoU -0.02 (pear,
                                         # 100 frames at 240x150, ground-truth poses)
    replay_views: int = 4                # at most this many past keyframes per new keyframe
    replay_voxel_m: float = 0.5          # covisibility voxels: a past keyframe is covisible when it
    replay_min_overlap: float = 0.2      # shares this share of the new keyframe's voxels
    replay_geometry: bool = False        # replayed views update every field (L_c + L_sem); False:
                                         # semantic logits only (L_sem), geometry and colour stay the
                                         # new keyframe's
    replay_activate: bool = False        # dormant Gaussians the replayed keyframes see are activated
    replay_min_alpha: float = 0.5        # a replayed view's pixel is supervised only where the
                                         # active set covers it (rendered opacity at least this):
                                         # elsewhere its surface is dormant and not in the render
    label_confidence: bool = False       # weight each pixel's cross-entropy by its label's confidence
    confidence_agreement: float = 0.8    # strength of the map's vote: weight x (1 - s + s p(label) /
                                         # max p) where the map so far covers the pixel (opacity >=
                                         # 0.5; before seeding, so only earlier views speak)
    confidence_veto_weight: float = 0.5  # weight of pixels whose class the height prior vetoed (its
                                         # label is the segmenter's second choice)
    semantic_moves_geometry: bool = True # L_sem's gradient reaches means, scales, rotations and
                                         # opacities (the paper); False: only the logits (Panoptic
                                         # Lifting's stop-gradient), semantics rendered on a detached
                                         # copy of the geometry (a second render per step)
    refine_steps: int = 0                # final pass: this many steps over all keyframes after the
                                         # training traversal (`--refine-steps N`; 0 = none)
    consolidate_epochs: int = 0          # label consolidation after the traversal (and the final
                                         # pass): this many rounds over all keyframes fitting the
                                         # semantic logits alone to every keyframe's labels, geometry
                                         # and colour frozen (0 = none). 5 on the six presets: the
                                         # final map's training views +0.022..+0.031 mIoU, held-out
                                         # -0.004..-0.006 (README), so off
    consolidate_window: int = 16         # keyframes activated together in consolidation: windows of
                                         # this many consecutive keyframes, half overlapping

    # ---- Ablation switches (Table IV) ----------------------------------------------------------
    height_prior: bool = True            # False: raw segmenter labels (with sky) supervise
    opacity_norm: bool = True            # False: softmax(S) instead of softmax(S / max(A, eps))
    learn_v_sem: bool = False            # True: v_sem learnable from 0 like v_photo
    semantic_loss: bool = True           # False: no L_sem (segmentation still runs, logits frozen;
                                         # no semantic field is rendered or scored)
    semantics: bool = True               # False: Ours-NS (no segmentation, no semantic field)

    seed: int = 0                        # torch seed (split sampling); same seed -> same map

    @staticmethod
    def paper() -> "MapperConfig":
        """The paper's full scale (Sec. IV-D): 960x600 colour, B = 75k, 3.6 M active Gaussians,
        AgriGS-SLAM's 10 m far plane."""
        return MapperConfig(render_width=960, render_height=600, budget=75_000, max_active=3_600_000,
                            far_m=10.0, max_point_depth_m=10.0, max_stereo_depth_m=10.0)

    def class_ids(self, table: dict[str, float], what: str) -> dict[int, float]:
        """{"trunk": 0.25} -> {3: 0.25}; unknown names raise ValueError."""
        out = {}
        for name, value in table.items():
            if name not in CLASS_NAMES:
                raise ValueError(f"{what}: unknown class {name!r} (classes: {list(CLASS_NAMES)})")
            out[CLASS_NAMES.index(name)] = float(value)
        return out

    def validate(self) -> "MapperConfig":
        for name in ("render_width", "render_height", "label_width", "label_height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"mapper.{name} must be positive, got {getattr(self, name)}")
        if abs(self.render_width / self.render_height - self.label_width / self.label_height) > 0.02:
            raise ValueError("mapper: render and label resolutions must have the same aspect, got "
                             f"{self.render_width}x{self.render_height} and {self.label_width}x{self.label_height}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if self.seed_semantics not in ("zero", "posterior"):
            raise ValueError(f"seed_semantics must be 'zero' or 'posterior', got {self.seed_semantics!r}")
        if not 0 < self.init_opacity < 1:
            raise ValueError(f"init_opacity must be in (0, 1), got {self.init_opacity}")
        if not self.dormant_ram_mb >= 0:
            raise ValueError(f"mapper: dormant_ram_mb must be >= 0, got {self.dormant_ram_mb}")
        if self.budget < 0 or self.max_active <= 0 or self.steps_per_keyframe < 1:
            raise ValueError(f"mapper: budget must be >= 0 (got {self.budget}), max_active > 0 (got "
                             f"{self.max_active}) and steps_per_keyframe >= 1 (got {self.steps_per_keyframe})")
        if not 0 <= self.steps_after_refine < self.steps_per_keyframe:
            raise ValueError(f"mapper.steps_after_refine must be in [0, steps_per_keyframe), got {self.steps_after_refine}")
        if not (0 < self.replay_share_current <= 1 and self.replay_views >= 0 and self.replay_voxel_m > 0
                and 0 <= self.replay_min_overlap <= 1 and 0 <= self.confidence_agreement <= 1
                and 0 <= self.confidence_veto_weight <= 1 and 0 <= self.replay_min_alpha < 1
                and self.refine_steps >= 0 and self.consolidate_epochs >= 0 and self.consolidate_window >= 2):
            raise ValueError("mapper: replay_share_current must be in (0, 1], replay_views >= 0, replay_voxel_m > 0, "
                             "replay_min_overlap, confidence_agreement and confidence_veto_weight in [0, 1], "
                             "replay_min_alpha in [0, 1), refine_steps >= 0, consolidate_epochs >= 0, "
                             "consolidate_window >= 2")
        for c, k in self.class_ids(self.class_caps, "class_caps").items():
            if not 0.0 <= k <= 1.0:
                raise ValueError(f"class_caps[{CLASS_NAMES[c]}] must be in [0, 1], got {k}")
        for c, f in self.class_ids(self.class_floors, "class_floors").items():
            if f < 0:
                raise ValueError(f"class_floors[{CLASS_NAMES[c]}] must be >= 0, got {f}")
        return self

    @property
    def learns_semantics(self) -> bool:
        """A semantic field is learned: neither Ours-NS nor "no semantic loss" learns one (Table IV),
        so neither renders nor scores semantics (the latter's logits stay at their zero start)."""
        return self.semantics and self.semantic_loss

    @property
    def single_pass(self) -> bool:
        """Colour and semantics share one render (the render and label resolutions agree)."""
        return ((self.render_width, self.render_height) == (self.label_width, self.label_height)
                and self.semantic_moves_geometry)


# Table IV rows and Sec. IV-C class-budget runs, by the names tools/map.py accepts.
FLOOR_SHARES = {"ground": 0.17, "canopy": 0.35, "trunk": 0.25, "trellis": 0.17, "fruit": 0.06}
VARIANTS: dict[str, dict] = {
    "full": {},                                          # ArborSplat's main configuration
    "no-height-prior": {"height_prior": False},
    "no-opacity-norm": {"opacity_norm": False},
    "learned-vsem": {"learn_v_sem": True},
    "no-sem-loss": {"semantic_loss": False},
    "ns": {"semantics": False},                          # Ours-NS
    "ground-cap": {"class_caps": {"ground": 0.15}},      # at the full budget: 15 % ground cap
    "sky-cap": {"class_caps": {"sky": 0.02}},            # reduced budgets: 2 % sky cap ...
    "floors": {"class_caps": {"sky": 0.02}, "class_floors": dict(FLOOR_SHARES)},  # ... with floors
    # issue 15 (off in "full"): run with --steps-per-keyframe 60 to keep 40 on the new keyframe
    "replay": {"replay": True, "label_confidence": True},         # replay (semantics) + confidence
    "replay-only": {"replay": True},                              # without the confidence weights
    "confidence": {"label_confidence": True},                     # confidence without replay
    "replay-geometry": {"replay": True, "label_confidence": True, "replay_geometry": True},
    "replay-activate": {"replay": True, "label_confidence": True, "replay_activate": True},
    "depth": {"depth_weight": 2.0},                               # L_d on the stereo depth (off in "full")
    "sem-logits-only": {"semantic_moves_geometry": False},        # L_sem steps the logits alone
    "no-sky-opacity": {"sky_opacity_weight": 0.0},                # no L_sky (the paper's losses)
    "consolidate": {"consolidate_epochs": 5},                     # label consolidation after the traversal
}


def apply_variant(cfg: MapperConfig, name: str) -> MapperConfig:
    """The config of a named variant (unknown names raise ValueError listing the known ones)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; known: {sorted(VARIANTS)}")
    return dataclasses.replace(cfg, **VARIANTS[name]).validate()
