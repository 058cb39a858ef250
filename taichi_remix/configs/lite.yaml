# RemixFusion-lite (appendix "Setting of the lightweight version"): fewer iterations, same accuracy class.
inherit_from: full
tracking:
  iterations: 11
mapping:
  map_every: 100
  iterations: 3
  # Steps moved from the first frame's warm-up to the final pass over every keyframe: the same mixed mesh
  # in 5/6 of the steps (deterministic quick-start room: accuracy 0.57 cm, ratio 99.2 %, F1 0.996 either
  # way, PSNR 26.44 -> 26.24 dB, run 42 -> 34 s; bench/meshes.py, Kinect apartment: 0.62 -> 0.64 cm,
  # ratio 99.7 %, 53 -> 46 s). 50 warm-up steps kept the geometry but lost 1.7 dB of colour (24.75 dB).
  warmup_iterations: 100
  final_iterations: 150
  surface_samples: 21
  uniform_samples: 11
ba:
  iterations: 5
