"""The mixed map of RemixFusion: keyframe ray database, coarse + residual field, mapper, meshes.

- `keyframes`: :class:`KeyframeDatabase` (a fifth of each keyframe's pixels as rays, and of what the frames
  attached to it add; poses kept apart).
- `field`: :class:`MixedField` (coarse trilinear TSDF/RGB + residual network, differentiable in points).
- `mapper`: :class:`Mapper` (one Adam step of the map over rays).
- `ba`: :class:`BundleAdjuster` (one Adam step of the keyframe poses: residual pose MLP or free poses).
- `optimiser_state`: :class:`OptimiserState` (mapper and BA pickle their optimisers as state_dicts and
  their generators device-free).
- `online`: :class:`OnlineMap` (the run's schedule: keyframes, mapping, BA, corrections, re-integration).
- `mesh`: :func:`mixed_mesh` (marching cubes near the coarse surface) and :func:`render_view`.
"""
