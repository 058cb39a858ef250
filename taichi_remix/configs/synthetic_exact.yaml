# The built-in synthetic sequences rendered without sensor noise (taichi-remix synth --noise none).
inherit_from: synthetic
# Exact depth: no noise model, so tracked points are not weighted by a sensor they did not come from
# (Kinect v1 weights on exact renders doubled the quick start's ATE, 0.05 -> 0.11 cm).
sensor:
  depth_sigma: [0.0, 0.0, 0.0]
mapping:
  # Exact depth: free space four times the band per truncation unit (the default) keeps silhouettes
  # sharp; 4000 cost the quick start 2.8 dB of rendered PSNR (26.35 -> 23.60) at the same mesh F1.
  w_sdf: 1000.0
