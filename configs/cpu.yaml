# CPU-scale default (2 cores): the mapper's CPU defaults (240x150 colour = label resolution,
# one rasterizer pass; B = 4000 per refinement; 400k active cap), 60 steps per keyframe in the
# deterministic mode: 40 on the new keyframe and 20 replaying past ones (mapper.replay_share_current
# = 2/3; `--variant no-replay` puts all 60 on the new keyframe). `python tools/map.py` uses this
# file when --config is not given.
mapper:
  render_width: 240
  render_height: 150
  label_width: 240
  label_height: 150
  budget: 4000
  max_active: 400000
  steps_per_keyframe: 60
fusion_threads: 1
