# CPU-scale default (2 cores): the mapper's CPU defaults (240x150 colour = label resolution,
# one rasterizer pass; B = 4000 per refinement; 400k active cap), 40 steps per keyframe in the
# deterministic mode (with `--variant replay`, 60: 40 on the new keyframe, 20 replaying past ones).
# `python tools/map.py` uses this file when --config is not given.
mapper:
  render_width: 240
  render_height: 150
  label_width: 240
  label_height: 150
  budget: 4000
  max_active: 400000
  steps_per_keyframe: 40
fusion_threads: 1
