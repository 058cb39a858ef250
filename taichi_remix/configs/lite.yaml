# RemixFusion-lite (appendix "Setting of the lightweight version"): fewer iterations, same accuracy class.
inherit_from: full
tracking:
  iterations: 11
mapping:
  map_every: 100
  iterations: 3
  # 100 warm-up steps (50 kept the geometry but lost 1.7 dB of colour) and 100 final steps over every
  # keyframe, less the mapping process's background steps (down to final_min_iterations, 25: on the
  # 300-frame room 190-260 of them ran beside the frontend). Quick-start room, the frontend waiting for the warm-up (taichi_remix/slam.py): mesh
  # accuracy 0.57 cm, ratio 99.4 %, F1 0.997 with 150 or 100 final steps, PSNR 26.70 -> 26.30 dB, run 51
  # -> 44 s; 300-frame 640x480 Kinect room: F1 0.986 -> 0.985, PSNR 24.06 -> 23.98 dB, 263 -> 246 ms a
  # frame (one run each; threaded runs of that room vary by 0.1 cm in accuracy).
  warmup_iterations: 100
  final_iterations: 100
  surface_samples: 21
  uniform_samples: 11
ba:
  iterations: 5
