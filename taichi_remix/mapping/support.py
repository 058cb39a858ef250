"""Which points of a surface the keyframes support: the observation test that trims the mixed mesh.

The residual network is trained along keyframe rays only, so away from them its zero level set is not
evidence of a surface: marching cubes finds stray sheets in free space (where the coarse grid's 20 cm
truncation bleeds negative values around thin objects and the residual almost, not quite, cancels
them) and closed shells behind walls and inside objects, where no loss reaches.

Each keyframe the coarse grid keeps (at its latest corrected pose) holds per reduced pixel the depth of
its centre pixel and the least and greatest depth of the full-resolution pixels behind it. A point
projected into a keyframe is *near* a depth d when ``d - margin <= z <= d + margin / 2`` (the TSDF
loss's band in front; behind the measured surface only half of it, since a shell a few centimetres
behind the visible surface is what an untrained inside looks like), *free* when it lies in front of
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

:func:`with_ring` then keeps the faces touching a supported one. Measured by ``bench/meshes.py``
(tracked poses) on the quick-start room (60 noise-free frames) and a Kinect-noise apartment (120
frames), against the mixed mesh untrimmed: accuracy 0.67 -> 0.57 cm and 0.69 -> 0.62 cm, the completion
ratio 0.1 points lower.
"""

from collections.abc import Iterable

import numpy as np

from ..geometry import Intrinsics, measured_depth

GRAZING_VIEWS = 3
"""Keyframes whose depth ranges must span a point seen edge-on (see the module note). ``bench/meshes.py``
(tracked) on the quick-start room, whose cameras sit at the height of a board's top: completion ratio at
5 cm 99.349 % without the rule, 99.392 / 99.406 / 99.401 / 99.386 % with 2 / 3 / 4 / 6 views (the fine TSDF
99.423 %); the Kinect hall 89.039 -> 89.114 % at 3; the Kinect apartment unchanged. Not one view: with
the range in place of its ends in every rule, the real 3DMatch and Replica fixtures lost F1 0.003 and
0.0002, since there the ranges of edge cells hold mixed pixels and noise, not surfaces."""

CHUNK = 1 << 18
"""Points classified at a time (bounded temporaries on large meshes)."""

View = tuple[np.ndarray, Intrinsics, np.ndarray]
"""(depth [H, W, 3]: centre, least and greatest depth per pixel in metres, 0 = missing; intrinsics;
camera-to-world pose)."""


def view_counts(points: np.ndarray, views: Iterable[View], margin: float) -> dict[str, np.ndarray]:
    """How many ``views`` see each of ``points`` [N, 3] ``near`` the centre depth, ``near_range`` (near
    either end of the range), ``spanned`` (within the range, near its ends included), ``free``, ``behind``
    and ``unknown`` (int32 [N] each; see the module note)."""
    names = ("near", "near_range", "spanned", "free", "behind", "unknown")
    counts = {k: np.zeros(len(points), np.int32) for k in names}

    def near(z: np.ndarray, d: np.ndarray) -> np.ndarray:
        return (z >= d - margin) & (z <= d + 0.5 * margin)

    for depth, intr, pose in views:
        for i in range(0, len(points), CHUNK):
            part = slice(i, i + CHUNK)
            z, d, inside = measured_depth(points[part], depth, pose, intr)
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


def with_ring(faces: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """[F] bool: the ``keep`` faces of ``faces`` [F, 3] and every face sharing a vertex with one."""
    touched = np.zeros(int(faces.max()) + 1 if len(faces) else 0, bool)
    touched[faces[keep].ravel()] = True
    return keep | touched[faces].any(1)
