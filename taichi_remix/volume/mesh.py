"""Mesh extraction: marching cubes (scikit-image) over a volume's allocated blocks.

Blocks are pasted into dense chunks of 16^3 blocks with a one-voxel border shared with the next chunk,
so the chunk meshes meet exactly; a triangle is kept only when all 8 voxels of its cube are observed
(no surfaces between observed and unobserved space) and some frame measured one of them inside the
truncation band (its colour weight; for a geometry-only volume, ``|tsdf| <`` :data:`SATURATED`). A real
surface lies within a voxel diagonal of a voxel, well inside the band; a cube no frame saw in the band
is the seam at an occluding edge, where free space (+1) from some frames meets the band fused behind
a nearer surface (-1) from others, averaging to a false zero crossing. Those seams were the black
vertices of the mesh (colour is fused inside the band only). A vertex lies on a cube edge between two voxels;
its colour is their colours interpolated along that edge, from the observed one alone when the other is
not (a trilinear read would mix in the black of unobserved voxels: the fringes along open borders).
Vertex normals are the TSDF's negated gradient as marching cubes estimates it: towards free space,
i.e. towards the cameras that saw the surface.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from skimage.measure import marching_cubes

from .layout import BLOCK
from .blocks import BlockData
from .sparse import SparseVolume

CHUNK_BLOCKS = 16
SATURATED = 0.999
"""|TSDF| at which a voxel of a geometry-only volume counts as outside the truncation band."""


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in world metres."""

    vertices: np.ndarray
    """[V, 3] float64."""
    faces: np.ndarray
    """[F, 3] int64."""
    colors: np.ndarray | None
    """[V, 3] float32 RGB in [0, 1], or None."""
    normals: np.ndarray | None = None
    """[V, 3] float32 unit normals pointing to the observed (free) side, or None."""

    def save(self, path: str | Path) -> None:
        """Write the mesh as a binary PLY with its colours and normals, atomically."""
        from ..io.mesh import write_ply

        write_ply(path, self.vertices, self.faces, self.colors, self.normals)

    def subset(self, faces: np.ndarray) -> "Mesh":
        """The mesh of the faces selected by the bool mask ``faces`` [F], its unused vertices dropped."""
        used, inverse = np.unique(self.faces[faces], return_inverse=True)
        pick = (lambda a: None if a is None else a[used])
        return Mesh(self.vertices[used], inverse.reshape(-1, 3).astype(np.int64), pick(self.colors),
                    pick(self.normals))


def _chunk_arrays(blocks: BlockData, chunk: np.ndarray, members: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Dense TSDF, observed-mask, colour and colour-observed mask (None without colour) of one chunk
    (plus its shared border) from the blocks that touch it."""
    size = CHUNK_BLOCKS * BLOCK + 1
    tsdf = np.ones((size,) * 3, np.float32)
    observed = np.zeros((size,) * 3, bool)
    color = None if blocks.color is None else np.zeros((size,) * 3 + (3,), np.float32)
    colored = None if blocks.color is None else np.zeros((size,) * 3, bool)
    origin = chunk * CHUNK_BLOCKS
    for k in members:
        lo = (blocks.coords[k] - origin) * BLOCK
        hi = np.minimum(lo + BLOCK, size)
        src = tuple(slice(0, h - l) for l, h in zip(lo, hi))
        dst = tuple(slice(l, h) for l, h in zip(lo, hi))
        tsdf[dst] = blocks.tsdf[k][src]
        observed[dst] = blocks.weight[k][src] > 0
        if color is not None:
            color[dst] = blocks.color[k][src]
            colored[dst] = blocks.color_weight[k][src] > 0
    return tsdf, observed, color, colored


def edge_colors(verts: np.ndarray, color: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """[V, 3] colours of marching-cubes vertices ``verts`` [V, 3] (grid units) from the dense ``color``
    [n, n, n, 3]: linear along each vertex's cube edge, over the edge's end voxels with an ``observed``
    colour only; where neither end has one, the nearest observed colour of the 27 voxels around the vertex."""
    n = np.array(observed.shape) - 1
    a = np.clip(np.floor(verts).astype(np.int64), 0, n)
    t = verts - a
    axis = np.argmax(t, axis=1)  # the one fractional coordinate (0 when the vertex sits on a voxel)
    frac = t[np.arange(len(verts)), axis]
    b = a.copy()
    b[np.arange(len(verts)), axis] = np.minimum(a[np.arange(len(verts)), axis] + 1, n[axis])
    wa = (1.0 - frac) * observed[a[:, 0], a[:, 1], a[:, 2]]
    wb = frac * observed[b[:, 0], b[:, 1], b[:, 2]]
    out = (wa[:, None] * color[a[:, 0], a[:, 1], a[:, 2]] + wb[:, None] * color[b[:, 0], b[:, 1], b[:, 2]])
    out /= np.maximum(wa + wb, 1e-12)[:, None]
    lost = np.flatnonzero(wa + wb <= 0)
    if len(lost):
        near = np.round(verts[lost]).astype(np.int64)
        best = np.full(len(lost), np.inf)
        for off in np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3):
            voxel = np.clip(near + off, 0, n)
            dist = np.abs(verts[lost] - voxel).sum(1)
            ok = observed[voxel[:, 0], voxel[:, 1], voxel[:, 2]] & (dist < best)
            out[lost[ok]] = color[voxel[ok, 0], voxel[ok, 1], voxel[ok, 2]]
            best[ok] = dist[ok]
    return out.astype(np.float32)


def cube_observed(observed: np.ndarray) -> np.ndarray:
    """[n-1]^3 mask of cubes whose 8 corner voxels are all observed."""
    o = observed
    return (o[:-1, :-1, :-1] & o[1:, :-1, :-1] & o[:-1, 1:, :-1] & o[:-1, :-1, 1:]
            & o[1:, 1:, :-1] & o[1:, :-1, 1:] & o[:-1, 1:, 1:] & o[1:, 1:, 1:])


def extract_mesh(vol: SparseVolume, with_color: bool = True) -> Mesh:
    """Marching-cubes mesh of the zero level set of ``vol`` (world metres, colours from the volume,
    normals from its gradient)."""
    blocks = vol.export_blocks()
    all_v, all_f, all_n, all_c, n_v = [], [], [], [], 0
    color_on = with_color and blocks.color is not None
    if len(blocks.coords):
        chunk_of = np.floor_divide(blocks.coords, CHUNK_BLOCKS)
        # A block also feeds the border layer of the chunks below it along each axis.
        for chunk in np.unique(chunk_of, axis=0):
            lo, hi = chunk * CHUNK_BLOCKS, chunk * CHUNK_BLOCKS + CHUNK_BLOCKS
            members = np.flatnonzero(np.all((blocks.coords >= lo) & (blocks.coords <= hi), axis=1))
            tsdf, observed, color, colored = _chunk_arrays(blocks, chunk, members)
            if tsdf.min() > 0 or tsdf.max() < 0:
                continue
            verts, faces, normals, _ = marching_cubes(tsdf, level=0.0, allow_degenerate=False)
            cube = np.clip(np.floor(verts[faces].mean(axis=1)).astype(int), 0, tsdf.shape[0] - 2)
            in_band = colored if colored is not None else np.abs(tsdf) < SATURATED
            keep = (cube_observed(observed) & ~cube_observed(~in_band))[cube[:, 0], cube[:, 1], cube[:, 2]]
            faces = faces[keep]
            if not len(faces):
                continue
            used, faces = np.unique(faces, return_inverse=True)
            if color_on:
                all_c.append(edge_colors(verts[used], color, colored))
            all_v.append((verts[used] + chunk * CHUNK_BLOCKS * BLOCK) * vol.voxel_size)
            all_n.append(-normals[used])
            all_f.append(faces.reshape(-1, 3) + n_v)
            n_v += len(used)
    return assemble(all_v, all_f, all_n, all_c if color_on else None, vol.voxel_size)


def assemble(vertices: list[np.ndarray], faces: list[np.ndarray], normals: list[np.ndarray],
             colors: list[np.ndarray] | None, spacing: float) -> Mesh:
    """One welded :class:`Mesh` from per-chunk vertices (world metres), faces (already offset into the
    concatenation), normals and colours (None: no colours)."""
    if not vertices:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), None, None)
    v = np.concatenate(vertices)
    f = np.concatenate(faces).astype(np.int64)
    first, f = weld(v, f, spacing)
    n = np.concatenate(normals)[first]
    n = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    c = None if colors is None else np.concatenate(colors)[first]
    return Mesh(v[first], f, c, n)


def weld(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the duplicate vertices that neighbouring chunks (grid step ``spacing``) create on their
    shared border; drop the faces that collapse.

    Returns the index of the vertex kept for each welded vertex and the faces over the kept ones.
    """
    if not len(vertices):
        return np.zeros(0, np.int64), faces
    keys = np.round(vertices / (spacing * 1e-3)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return first, faces[good]
