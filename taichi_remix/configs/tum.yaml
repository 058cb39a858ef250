# TUM RGB-D: room scale, Kinect v1 noise. Paper appendix: s_i = 0.01, s_c = 0.09, 1 cm.
inherit_from: full
# Kinect v1: usable to about 6 m; beyond, sigma exceeds 6 cm (two truncations) and TUM frames hold
# stray far readings. The authors cut tracking at 2 m (cut_dist); a 2.5-3 m cut (tracking.max_depth) made
# the noisy deep hall worse here, so tracking keeps every pixel within the sensor range.
# Its minimum range is about 0.5 m (nearer pixels read 0).
sensor:
  min_depth: 0.3
  max_depth: 6.0
  depth_sigma: [0.0012, 0.0019, 0.4]
tracking:
  init_search_size: 0.01
  scale_coefficient: 0.09
moving_volume:
  voxel_size: 0.01
mapping:
  far: 5.0
