# Pear (paper Sec. IV-D): canopy >= 0.7 m, trunk <= 1.0 m, trellis components reaching >= 0.8 m.
# The segmenter prompts are the fixed table of arborsplat_ti/classes.py (PROMPTS).
include: cpu.yaml
species: pear
height_prior:
  canopy_min_m: 0.7
  trunk_max_m: 1.0
  trellis_min_height_m: 0.8
