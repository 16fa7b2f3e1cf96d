"""Generator options beyond the preset, for orchards the odometry was not tuned on.

`SimOptions()` (every default) reproduces the presets byte for byte; each field changes one thing:

- LiDAR: `lidar_beams` (16/32/64/128) over `lidar_elevation_deg` (top, bottom beam) of vertical FOV.
- Rows: `row_spacing_m` (default: the species'), which also moves the alleys and the U-turn.
- Driving: `speed_mps` (nominal, both traversals) and `turn_radius_m` of the U-turn's arcs
  (default and at most half the row spacing; smaller: quarter arc, straight, quarter arc).
- Route: `alleys` the train traversal drives (default 2: out along one, back along the next; more:
  a serpentine over that many alleys with turns at both row ends, for long routes; sim/layout.py).
- Trees: `crown="ellipsoid"` draws each crown as one rough blob on the trunk (as simpler orchard
  simulators do) with `crown_roughness_m` of surface relief, instead of branches and leaves.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from .layout import SPEED_MPS
from .lidar import LidarModel
from .presets import Preset

CROWNS = ("branches", "ellipsoid")


@dataclass(frozen=True)
class SimOptions:
    lidar_beams: int = 64
    lidar_elevation_deg: tuple[float, float] = (22.5, -22.5)
    row_spacing_m: float | None = None
    speed_mps: float = SPEED_MPS
    turn_radius_m: float | None = None
    alleys: int = 2
    crown: str = "branches"
    crown_roughness_m: float = 0.15

    def __post_init__(self):
        if self.lidar_beams < 2:
            raise ValueError(f"lidar_beams must be >= 2, got {self.lidar_beams}")
        if self.crown not in CROWNS:
            raise ValueError(f"crown must be one of {CROWNS}, got {self.crown!r}")

    def apply(self, preset: Preset) -> Preset:
        """The preset with these options' row spacing and crown (the preset itself when default)."""
        sp = preset.species
        changes = {}
        if self.row_spacing_m is not None:
            changes["row_spacing_m"] = float(self.row_spacing_m)
        if self.crown != "branches":
            changes.update(crown=self.crown, crown_roughness_m=float(self.crown_roughness_m))
        return replace(preset, species=replace(sp, **changes)) if changes else preset

    def lidar_model(self) -> LidarModel:
        return LidarModel(beams=int(self.lidar_beams), elevation_deg=tuple(map(float, self.lidar_elevation_deg)))

    def changed(self) -> dict:
        """The fields that differ from the defaults (what sequence.yaml records)."""
        default = SimOptions()
        return {f.name: v for f, v in zip(fields(self), asdict(self).values()) if v != getattr(default, f.name)}
