"""Procedural RGB-D sequences with exact ground truth (numpy; ``mesh_sequence`` renders meshes with Taichi).

``generate(out, scene, frames, ...)`` writes a TUM RGB-D folder rendered from the analytic scenes in
:data:`SCENES`. Modules: ``primitives`` (boxes, spheres, cylinders: ray hits, distances, meshes),
``texture`` (procedural, view-independent colours), ``scene`` (scene type and building blocks),
``layouts`` (the named scenes), ``trajectory`` (camera paths), ``raycast`` (rendering), ``noise``
(Kinect-like sensor model), ``groundtruth`` (scene mesh, observed surface points), ``generate``,
``mesh_sequence`` (frames rasterised from a coloured mesh along given poses: Replica-like sequences).
World frame: z up, floor at z = 0, metres; poses camera-to-world with OpenCV camera axes.
"""

from .generate import generate, rebuild_scene
from .layouts import SCENES

__all__ = ["SCENES", "generate", "rebuild_scene"]
