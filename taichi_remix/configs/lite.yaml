# RemixFusion-lite (appendix "Setting of the lightweight version"): fewer iterations, same accuracy class.
inherit_from: full
tracking:
  iterations: 11
mapping:
  map_every: 100
  iterations: 3
  surface_samples: 21
  uniform_samples: 11
ba:
  iterations: 5
