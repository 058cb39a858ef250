# The built-in synthetic sequences rendered without sensor noise (taichi-remix synth --noise none).
inherit_from: synthetic
# Exact depth: no noise model, so tracked points are not weighted by a sensor they did not come from
# (Kinect v1 weights on exact renders doubled the quick start's ATE, 0.05 -> 0.11 cm).
sensor:
  depth_sigma: [0.0, 0.0, 0.0]
