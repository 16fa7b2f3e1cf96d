"""The run config tree: the shipped files load, overrides and includes apply in order, and bad
keys, values and prompt tables end with a message that names them."""
import pytest

from arborsplat_ti.classes import PROMPTS, TRUNK
from arborsplat_ti.config import load_run_config
from arborsplat_ti.configtree import ConfigError
from arborsplat_ti.mapping.config import MapperConfig

CONFIGS = "configs"


@pytest.mark.parametrize("name", ["cpu", "apple", "pear", "paper"])
def test_shipped_configs_load(name):
    cfg = load_run_config(f"{CONFIGS}/{name}.yaml")
    assert cfg.prompt_table() == PROMPTS            # one prompt set for both species (Sec. IV-D)
    if name == "paper":
        assert (cfg.mapper.render_width, cfg.mapper.budget, cfg.mapper.max_active) == (960, 75_000, 3_600_000)
        assert cfg.mapper.far_m == cfg.mapper.max_point_depth_m == cfg.mapper.max_stereo_depth_m == 10.0
    else:
        assert cfg.mapper.steps_per_keyframe == MapperConfig().steps_per_keyframe  # one CPU default


def test_species_files_set_the_paper_bands_over_the_cpu_scale():
    apple, pear = load_run_config(f"{CONFIGS}/apple.yaml"), load_run_config(f"{CONFIGS}/pear.yaml")
    assert (apple.species, pear.species) == ("apple", "pear")
    a, p = apple.height_prior_config("apple"), pear.height_prior_config("pear")
    assert (a.canopy_min_m, a.trunk_max_m, p.canopy_min_m, p.trunk_max_m) == (0.6, 0.9, 0.7, 1.0)
    assert apple.mapper.render_width == pear.mapper.render_width == 240   # included cpu.yaml


def test_overrides_apply_last_and_are_typed():
    cfg = load_run_config(f"{CONFIGS}/apple.yaml", ["mapper.budget=2000", "species=pear",
                                                   "mapper.activate_visible=false"])
    assert (cfg.mapper.budget, cfg.species, cfg.mapper.activate_visible) == (2000, "pear", False)


def test_prompts_can_be_replaced():
    prompts = {"ground": "grass", "canopy": "leaves", "trunk": "bark of a tree trunk", "trellis": "post",
               "fruit": "pear"}
    cfg = load_run_config(None, [f"prompts={prompts}".replace("'", '"')])
    assert cfg.prompt_table()[TRUNK] == "bark of a tree trunk"


@pytest.mark.parametrize("override, words", [
    ('prompts={"ground": "grass"}', "missing"),
    ('prompts={"ground": "g", "canopy": "c", "trunk": "t", "trellis": "p", "fruit": "f", "sky": "s"}', "unknown"),
    ('prompts={"ground": " ", "canopy": "c", "trunk": "t", "trellis": "p", "fruit": "f"}', "empty"),
    ("mapper.budgett=3", "budgett"),
    ("mapper.budget=many", "mapper.budget"),
])
def test_bad_values_are_named(override, words):
    with pytest.raises(ConfigError, match=words):
        load_run_config(None, [override])
