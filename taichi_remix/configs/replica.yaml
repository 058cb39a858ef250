# Replica (NICE-SLAM renders): room scale, noise-free depth. Paper appendix: s_i = 0.02, s_c = 0.09, 1 cm.
inherit_from: full
# Rendered depth is exact: no cut-off at either end, no noise model.
sensor:
  min_depth: 0.0
  max_depth: 0.0
  depth_sigma: [0.0, 0.0, 0.0]
tracking:
  init_search_size: 0.02
  scale_coefficient: 0.09
moving_volume:
  size: [8.0, 8.0, 6.0]
  voxel_size: 0.01
