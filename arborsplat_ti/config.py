"""The run configuration: one tree composed of the stage configs (configs/*.yaml, `--set a.b=v`).

    cfg = load_run_config("configs/cpu.yaml", ["mapper.budget=2000", "species=apple"])

Sections: `odometry` (OdometryConfig), `height_prior` (field overrides of the species' bands,
`for_species`; the bands themselves live in configs/apple.yaml and configs/pear.yaml), `mapper`
(MapperConfig), `fusion` (FusionConfig), `inventory` (InventoryConfig), and the run's own keys
below. A config file may name others to start from with `include: [other.yaml, ...]` (paths
relative to the file), applied in order before its own keys.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .classes import CLASS_NAMES, PROMPTED_CLASSES, PROMPTS
from .configtree import ConfigError, load_yaml, parse_overrides, to_dict, update
from .data.reader import Sequence
from .fusion.config import FusionConfig
from .inventory.config import InventoryConfig
from .mapping.config import MapperConfig
from .odometry import OdometryConfig
from .segmentation.height_prior import SPECIES_BANDS, HeightPriorConfig, for_species


REPO = Path(__file__).resolve().parents[1]
_CHECKOUT = (REPO / "pyproject.toml").is_file()   # run from a checkout (or an editable install)
# configs/*.yaml: in the checkout, or where `pip install .` puts them (pyproject data-files)
CONFIG_DIR = REPO / "configs" if _CHECKOUT else Path(sys.prefix) / "share" / "arborsplat" / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "cpu.yaml"          # the CPU default every tool starts from
# where the built-in demo sequence is generated (once)
DEMO_ROOT = REPO / "data" if _CHECKOUT else Path.home() / ".cache" / "arborsplat" / "data"


OWN_BANDS = ("canopy_min_m", "trunk_max_m")
"""The height bands a species without built-in ones must give (`--set height_prior.KEY=...`)."""


@dataclass
class RunConfig:
    species: str | None = None              # None: the sequence's (sequence.yaml)
    keyframe_translation_m: float = 1.0     # keyframe selector (paper: 1.0 m / 15 deg)
    keyframe_rotation_deg: float = 15.0
    segmenter: str = "precomputed"          # arborsplat_ti.segmentation.make_segmenter kind, or
                                            # "none": no labels, colour and geometry only (Ours-NS)
    mono_depth: str = "auto"                # frames without depth_anything/: "auto" runs Depth
                                            # Anything live when $ARBORSPLAT_DEPTH_ANYTHING names
                                            # a checkpoint, "depth-anything" always (an error
                                            # without weights), "none" never (no sky, no gate)
    prompts: dict = field(default_factory=lambda: {CLASS_NAMES[c]: t for c, t in PROMPTS.items()})
                                            # class name -> text prompt, one per prompted class
                                            # (paper Sec. IV-D: one set for both species)
    fusion_threads: int = 1                 # threads of the fusion helper process
    cloud_score_radius_m: float = 0.05      # footprint radius when scoring the semantic cloud
    sample_views: int = 3                   # report rows per traversal
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    height_prior: dict = field(default_factory=dict)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    inventory: InventoryConfig = field(default_factory=InventoryConfig)

    def species_of(self, sequence: Sequence) -> str:
        """The species whose height bands label the sequence: the config's, else sequence.yaml's.

        A species without built-in bands needs them in the config (`height_prior.canopy_min_m`,
        `height_prior.trunk_max_m`), or the prior off (`height_prior.enabled=false`, which any
        species, or none, may use); otherwise ConfigError naming the file and the choices."""
        species = self.species or sequence.species
        prior_off = self.height_prior.get("enabled") is False
        if species is None and not prior_off:
            raise ConfigError(f"{sequence.root}/sequence.yaml names no species: set one with --set species="
                              f"{'|'.join(SPECIES_BANDS)} (or your own with its bands, see docs), or turn the "
                              "height prior off with --set height_prior.enabled=false")
        species = str(species or "unknown").lower()
        if species not in SPECIES_BANDS and not prior_off and not set(OWN_BANDS) <= set(self.height_prior):
            raise ConfigError(f"species {species!r} has no built-in height bands (built in: "
                              f"{', '.join(SPECIES_BANDS)}): give them with "
                              + " ".join(f"--set height_prior.{k}=..." for k in OWN_BANDS)
                              + ", or turn the prior off with --set height_prior.enabled=false")
        return species

    def height_prior_config(self, species: str) -> HeightPriorConfig:
        """The species' bands (built in, or from the config) with the config's overrides, at the
        mapper's label resolution; the prior is off for the "no height prior" variant (raw labels
        supervise)."""
        common = dict(enabled=self.mapper.height_prior, label_width=self.mapper.label_width,
                      label_height=self.mapper.label_height)
        hp = for_species(species, **common) if species in SPECIES_BANDS else HeightPriorConfig(species, **common)
        return update(hp, self.height_prior, "height_prior.")

    def prompt_table(self) -> dict[int, str]:
        """{class id: prompt} for the five prompted classes; ConfigError naming what is wrong."""
        names = {CLASS_NAMES[c] for c in PROMPTED_CLASSES}
        unknown, missing = set(self.prompts) - names, names - set(self.prompts)
        if unknown or missing:
            raise ConfigError(f"prompts: need exactly one prompt for each of {sorted(names)}"
                              + (f"; unknown {sorted(unknown)}" if unknown else "")
                              + (f"; missing {sorted(missing)}" if missing else ""))
        empty = sorted(n for n, t in self.prompts.items() if not str(t).strip())
        if empty:
            raise ConfigError(f"prompts: empty prompt for {empty}")
        return {CLASS_NAMES.index(n): str(t) for n, t in self.prompts.items()}

    def to_json(self) -> str:
        return json.dumps(to_dict(self), sort_keys=True)


def _file_layers(path: Path, seen: tuple[Path, ...] = ()) -> list[dict]:
    path = Path(path).resolve()
    if path in seen:
        raise ConfigError(f"{path}: include cycle")
    data = load_yaml(path)
    layers = []
    includes = data.pop("include", []) or []
    for inc in [includes] if isinstance(includes, str) else includes:
        layers += _file_layers(path.parent / inc, seen + (path,))
    return layers + [data]


def load_run_config(path=None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the file (and its includes), then `--set key=value` overrides."""
    cfg = RunConfig()
    layers = _file_layers(Path(path)) if path is not None else []
    layers.append(parse_overrides(list(overrides or [])))
    for data in layers:
        cfg = update(cfg, data)
    cfg.mapper.validate()
    cfg.fusion.validate()
    cfg.prompt_table()
    return cfg
