# ScanNet: room scale, noisy depth and motion blur. Paper appendix: s_i = 0.09, s_c = 0.5, 4 cm.
inherit_from: full
# Structure sensor: usable from about 0.4 m to about 6 m.
sensor:
  min_depth: 0.3
  max_depth: 6.0
tracking:
  init_search_size: 0.09
  scale_coefficient: 0.5
moving_volume:
  voxel_size: 0.04
