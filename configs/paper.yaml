# Paper scale (Sec. IV-D), for CUDA: 960x600 colour, 240x150 semantics (second pass),
# B = 75k per refinement, 3.6 M active Gaussians, AgriGS-SLAM's 10 m far plane.
mapper:
  render_width: 960
  render_height: 600
  label_width: 240
  label_height: 150
  budget: 75000
  max_active: 3600000
  far_m: 10.0
  max_point_depth_m: 10.0
  max_stereo_depth_m: 10.0
fusion_threads: 2
