"""Parameters of the 3D label transfer (paper Sec. III-D); defaults are the paper's values."""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class FusionConfig:
    voxel_size_m: float = 0.10            # fixed voting grid (paper: 10 cm)
    # Evidence-weighted voting (eq. 5).
    beta: float = 0.5                     # exponent of the class-share correction pi_c^-beta
    range_ref_m: float = 3.0              # weights decrease with range beyond this
    range_power: float = 2.0              # range term (range_ref / r)^range_power for r > range_ref
    # Overshoot gate.
    overshoot_gate: bool = True
    overshoot_t_m: float = 0.5            # trunk observations this far behind mono depth are dropped
    mono_trim_fraction: float = 0.2       # worst residual share dropped per trimmed-LS iteration
    mono_trim_iterations: int = 3
    mono_min_pixels: int = 50             # fewer pixels with both depths: no fit, no gate
    mono_max_samples: int = 20000         # pixels used for the fit (evenly strided subsample)
    # Height gate (eq. 6).
    height_gate: bool = True
    height_tau_m: float = 0.15            # non-ground voxels lower than this above local ground -> ground
    height_cell_m: float = 1.0            # 1 m^2 horizontal cells
    height_min_ground: int = 10           # cells with fewer ground voxels are left unchanged
    # Range gate (range_gate.py): beyond the depth where the stereo error z^2 sd / (f b) exceeds the
    # tolerance, only LiDAR-backed voxels are published.
    range_gate: bool = True
    stereo_disparity_sigma_px: float = 0.25   # sd: sub-pixel disparity precision of the matcher
    stereo_depth_tolerance_m: float = 0.10    # = the voxel size: a kept voxel holds its surface
    stereo_range_fallback_m: float = 6.0      # the gate when the calibration has no baseline_m
    # Publication (helper.py): the fused cloud is voted over all its voxels and written as PLY, which
    # grows with the route; publications take at most this share of the helper's time (1: after
    # every keyframe). The final cloud is always published.
    publish_share: float = 0.25

    def validate(self) -> "FusionConfig":
        if not 0.0 < self.publish_share <= 1.0:
            raise ValueError(f"fusion: publish_share must be in (0, 1], got {self.publish_share}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)
