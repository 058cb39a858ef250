"""RGB-D frames rendered from a coloured triangle mesh along given poses (a Replica-like sequence).

Unlike the rest of :mod:`taichi_remix.synth` this renders with Taichi (:class:`MeshRenderer`): the caller
initialises the backend first. Depth is the mesh's exact z-depth at each pixel centre; colour is the
perspective-correct interpolation of the vertex colours (no lighting, no texture), so it is as good as
the mesh's colours. Write the frames with :func:`taichi_remix.io.export.export_sequence`.
"""

import itertools
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..eval.raster import MeshRenderer
from ..geometry import Intrinsics
from ..io.frame import Frame
from ..io.mesh import read_ply


def mesh_renderer(path: str | Path) -> MeshRenderer:
    """A renderer of the PLY mesh in ``path`` with its vertex colours (grey when it has none).

    Raises:
        UserError: the file is missing, unreadable, or holds no triangles.
    """
    mesh = read_ply(path)
    if not hasattr(mesh, "faces") or not len(mesh.faces):
        raise UserError("PLY holds no triangles (a point cloud cannot be rendered)", path=path)
    return MeshRenderer.from_mesh(mesh)


def render_frames(renderer: MeshRenderer, poses: Iterable[np.ndarray], intrinsics: Intrinsics,
                  timestamps: Iterable[float] | None = None, near: float = 0.01) -> Iterator[Frame]:
    """Render one frame per camera-to-world pose, lazily.

    Args:
        renderer: the mesh (see :func:`mesh_renderer`).
        poses: 4x4 camera-to-world poses; each becomes the frame's ground truth.
        intrinsics: the camera; a dataset's own at a reduced size is ``intrinsics.scaled(factor)``.
        timestamps: one per pose (default: the frame numbers 0, 1, ...); a length mismatch raises.
        near: metres; triangles nearer than this are not drawn (see :mod:`taichi_remix.eval.raster`).

    Yields:
        Frames with uint8 colour, exact float32 depth (0 where no surface is hit) and the pose.
    """
    pairs = zip(poses, itertools.count()) if timestamps is None else zip(poses, timestamps, strict=True)
    for i, (pose, t) in enumerate(pairs):
        depth, rgb = renderer.render(intrinsics, pose, near)
        yield Frame(i, float(t), np.round(rgb * 255.0).astype(np.uint8), depth, intrinsics,
                    np.asarray(pose, dtype=np.float64))
