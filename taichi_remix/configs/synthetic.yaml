# The built-in synthetic sequences (taichi-remix synth): rooms, noise-free or Kinect-like depth.
inherit_from: full
tracking:
  init_search_size: 0.02
moving_volume:
  voxel_size: 0.01
