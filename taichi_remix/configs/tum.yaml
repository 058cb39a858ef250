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
  # The TSDF band as heavy as free space per truncation unit (see MappingConfig.w_sdf): Kinect noise
  # exceeds the 5 cm truncation beyond about 4 m, and at 1000 the deeper readings of a surface erased
  # it. bench/meshes.py (deterministic, lite, tracked poses), 1000 -> 4000: deep hall (120 frames)
  # F1 0.914 -> 0.926, accuracy 1.73 -> 1.62 cm, completion 2.69 -> 2.32 cm; the 640x480 Kinect room
  # (300 frames, `fuse --preset lite` then `eval`) F1 0.979 -> 0.982; rendered PSNR 0.25-0.4 dB lower.
  w_sdf: 4000.0
