"""Which points of a surface the keyframes support: the observation test that trims the mixed mesh.

The residual network is trained along keyframe rays only, so away from them its zero level set is not
evidence of a surface: marching cubes finds stray sheets in free space (where the coarse grid's 20 cm
truncation bleeds negative values around thin objects and the residual almost, not quite, cancels
them) and closed shells behind walls and inside objects, where no loss reaches.

Each keyframe the coarse grid keeps (at its latest corrected pose) holds per reduced pixel the depth of
its centre pixel and the least and greatest depth of the full-resolution pixels behind it; a point
reads the reduced pixel whose cell holds its nearest full-resolution pixel. A point projected into a
keyframe is *near* a depth d when ``d - margin <= z <= d + margin / 2`` (the TSDF loss's band in front;
behind the measured surface only half of it, since a shell a few centimetres behind the visible
surface is what an untrained inside looks like), *free* when it lies in front of
the whole range (every ray of the pixel passed through it), *behind* when it lies behind the whole
range, *unknown* when the pixel has no depth. A point is supported when

- some keyframe sees it near its centre depth and no more keyframes see it free than near either end
  of their ranges (a majority, so that a depth edge seen from one side does not cut a surface others
  observed); or
- some keyframe sees it near an end of its range (a structure thinner than the reduction) and none
  sees it free or behind; or
- it lies within the range of :data:`GRAZING_VIEWS` or more keyframes' pixels and none sees it free or
  behind: a surface seen edge-on. A board top at the cameras' height spans the depths of the pixels that
  graze it, so no pixel's centre or range end need lie on it (a stray sheet across a depth edge is
  spanned too, but the keyframes that look past the edge see it free); or
- it lies in a hole: unknown to some keyframe, free, behind and near in none.

:func:`with_ring` then keeps the faces within :data:`RINGS` rings of a supported one. Measured by
``bench/meshes.py`` (tracked poses) on the quick-start room (60 noise-free frames) and a Kinect-noise
apartment (120 frames), against the mixed mesh untrimmed: accuracy 0.67 -> 0.57 cm and 0.69 -> 0.62 cm,
the completion ratio 0.1 points lower (one ring).
"""

from collections.abc import Iterable
from typing import NamedTuple

import numpy as np

from ..geometry import Intrinsics, measured_depth

GRAZING_VIEWS = 3
"""Keyframes whose depth ranges must span a point seen edge-on (see the module note). ``bench/meshes.py``
(tracked) on the quick-start room, whose cameras sit at the height of a board's top: completion ratio at
5 cm 99.349 % without the rule, 99.392 / 99.406 / 99.401 / 99.386 % with 2 / 3 / 4 / 6 views (the fine TSDF
99.423 %); the Kinect hall 89.039 -> 89.114 % at 3; the Kinect apartment unchanged. Not one view: with
the range in place of its ends in every rule, the real 3DMatch and Replica fixtures lost F1 0.003 and
0.0002, since there the ranges of edge cells hold mixed pixels and noise, not surfaces."""

RINGS = 2
"""Rings of faces kept around the supported ones: the test reads a keyframe's cells of 4 x 4 pixels, about
4 cm at 3 m in a 320 x 240 frame, two rings of the 2 cm mesh. ``bench/meshes.py`` (tracked), F1 with 1 / 2
/ 3 rings: quick-start room 0.99703 / 0.99715 / 0.99711 (ratio 99.415 / 99.443 / 99.451 %; the fine TSDF
0.99710, 99.423 %), Kinect apartment 0.99919 / 0.99922 / 0.99934, Kinect hall 0.9304 / 0.9337 / 0.9356,
Replica (4 frames) 0.99991 / 0.99992 / 0.99987, 3DMatch (3 real frames, 640 x 480) 0.9910 / 0.9908 /
0.9901: on real frames the rings past the supported faces reach noise at depth edges more than surface."""

CHUNK = 1 << 18
"""Points classified at a time (bounded temporaries on large meshes)."""


class View(NamedTuple):
    """What one keyframe saw, as the support test reads it."""

    depth: np.ndarray
    """[h, w, 3] per cell of ``cell`` x ``cell`` pixels: the depth of its centre pixel and the least and
    greatest depth of its pixels in metres (0 = missing)."""
    intrinsics: Intrinsics
    """The camera's, at full resolution: a point reads the cell its nearest pixel lies in."""
    pose: np.ndarray
    """Camera-to-world."""
    cell: int = 1
    """Pixels per side of a cell (1: ``depth`` is the full-resolution image)."""


def view_counts(points: np.ndarray, views: Iterable[View], margin: float) -> dict[str, np.ndarray]:
    """How many ``views`` see each of ``points`` [N, 3] ``near`` the centre depth, ``near_range`` (near
    either end of the range), ``spanned`` (within the range, near its ends included), ``free``, ``behind``
    and ``unknown`` (int32 [N] each; see the module note)."""
    names = ("near", "near_range", "spanned", "free", "behind", "unknown")
    counts = {k: np.zeros(len(points), np.int32) for k in names}

    def near(z: np.ndarray, d: np.ndarray) -> np.ndarray:
        return (z >= d - margin) & (z <= d + 0.5 * margin)

    for depth, intr, pose, cell in views:
        for i in range(0, len(points), CHUNK):
            part = slice(i, i + CHUNK)
            z, d, inside = measured_depth(points[part], depth, pose, intr, cell)
            centre, lo, hi = d[:, 0], d[:, 1], d[:, 2]
            has = hi > 0
            counts["near"][part] += has & (centre > 0) & near(z, centre)
            counts["near_range"][part] += has & (near(z, lo) | near(z, hi))
            free, behind = has & (z < lo - margin), has & (z > hi + 0.5 * margin)
            counts["spanned"][part] += has & ~free & ~behind
            counts["free"][part] += free
            counts["behind"][part] += behind
            counts["unknown"][part] += inside & ~has
    return counts


def supported(points: np.ndarray, views: Iterable[View], margin: float) -> np.ndarray:
    """[N] bool: the keyframes support the surface points (see the module note)."""
    c = view_counts(points, views, margin)
    observed = (c["near"] > 0) & (c["free"] <= c["near_range"])
    unopposed = (c["free"] == 0) & (c["behind"] == 0)
    thin = (c["near_range"] > 0) & unopposed
    grazing = (c["spanned"] >= GRAZING_VIEWS) & unopposed
    hole = (c["near_range"] == 0) & (c["unknown"] > 0) & unopposed
    return observed | thin | grazing | hole


def with_ring(faces: np.ndarray, keep: np.ndarray, rings: int = 1) -> np.ndarray:
    """[F] bool: the ``keep`` faces of ``faces`` [F, 3] and every face sharing a vertex with one, ``rings``
    times over."""
    touched = np.zeros(int(faces.max()) + 1 if len(faces) else 0, bool)
    for _ in range(rings):
        touched[faces[keep].ravel()] = True
        keep = keep | touched[faces].any(1)
    return keep
