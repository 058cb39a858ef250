# TUM RGB-D: room scale, Kinect v1 noise. Paper appendix: s_i = 0.01, s_c = 0.09, 1 cm.
inherit_from: full
tracking:
  init_search_size: 0.01
  scale_coefficient: 0.09
moving_volume:
  voxel_size: 0.01
mapping:
  far: 5.0
