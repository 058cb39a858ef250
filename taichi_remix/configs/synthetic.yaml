# The built-in synthetic sequences (taichi-remix synth): rooms, noise-free or Kinect-like depth.
inherit_from: full
tracking:
  init_search_size: 0.02
moving_volume:
  voxel_size: 0.01
mapping:
  # Kinect-like depth: the band as heavy as free space (see tum.yaml).
  w_sdf: 4000.0
