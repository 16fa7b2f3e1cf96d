# Apple (paper Sec. IV-D): canopy >= 0.6 m, trunk <= 0.9 m, trellis components reaching >= 0.8 m.
# The segmenter prompts are the fixed table of arborsplat_ti/classes.py (PROMPTS).
include: cpu.yaml
species: apple
height_prior:
  canopy_min_m: 0.6
  trunk_max_m: 0.9
  trellis_min_height_m: 0.8
