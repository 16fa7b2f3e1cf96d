# Pear (paper Sec. IV-D): canopy >= 0.7 m, trunk <= 1.0 m, trellis components reaching >= 0.8 m.
# Prompts: one text prompt per class, the same set for both species and all stages (Sec. IV-D).
include: cpu.yaml
species: pear
height_prior:
  canopy_min_m: 0.7
  trunk_max_m: 1.0
  trellis_min_height_m: 0.8
prompts:
  ground: grassy orchard ground
  canopy: tree branches and leaves
  trunk: tree trunk
  trellis: vertical pole and wire
  fruit: round fruit
