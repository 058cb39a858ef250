# Building-scale sequences (BS3D, uHumans2, FastCaMo-Large): the paper's large-scene settings.
inherit_from: full
tracking:
  init_search_size: 0.01
  scale_coefficient: 0.09
moving_volume:
  size: [14.0, 14.0, 6.0]
  voxel_size: 0.02
coarse:
  voxel_size: 0.25
  trunc: 0.5
residual:
  hash_log2_table_size: 21
mapping:
  range_d: 0.5
  far: 10.0
  w_smooth: 0.001
ba:
  pose_scale: 1.0
  amplification: 2.0
