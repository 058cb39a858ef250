"""Meshes and images from the mixed field.

:func:`mixed_mesh` evaluates the field on a regular grid (default 2 cm) near the coarse surface: the
coarse voxels with weight > 0 and ``|tsdf| < band`` (coarse truncation units) and the trilinear support
around them (one coarse voxel each way), in bricks of 8^3 cells grouped into chunks of 8^3 bricks, so no
tensor is larger than one chunk (65^3 points). The network runs at every grid point of that region,
observed by the coarse grid or not: limiting it to where the coarse base is inside its band
(``|base| < 1``) put a seam of false surface wherever the network's values met the clamped base, and
kept the residual from filling the coarse grid's unobserved border cells (on the quick-start room:
accuracy 1.82 -> 0.65 cm, completion ratio at 5 cm 87.6 -> 99.3 %). Marching cubes (scikit-image) runs
per chunk; vertices on shared chunk borders are welded; faces whose vertices the keyframes do not
support (:mod:`.support`: stray sheets in free space, shells behind walls) are dropped, except those
within two rings of a supported face (:data:`.support.RINGS`: the test sees the keyframes at a quarter
of their resolution, about 4 cm a pixel at 3 m, so its edges are that uncertain). A band of 0.8 rather than
0.5 reaches the boards inside a shelf, where the coarse base is deep in its truncation; with one ring,
on the quick-start room (``bench/meshes.py``): completion ratio at 5 cm 98.8 -> 99.2 %, F1 0.994 ->
0.996, accuracy 0.55 -> 0.57 cm (the fine TSDF: 99.4 %, 0.997, 0.55 cm). Vertex colours
come from the field's colour branch, normals from its gradient (towards free space). The coarse-only
field (``MixedField`` without network) is meshed by the same code at the same resolution, where the
coarse grid observed all 8 corners of a cube: the fair baseline of the tests and the ablation.

:func:`render_view` renders depth and colour images by volume rendering along pixel rays (two passes:
uniform samples find the first surface crossing, then ``surface_samples`` around it are composited).
"""


import numpy as np
import torch
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from ..geometry import Intrinsics, pixel_rays
from ..nn.render import composite, render_weights, sample_depths
from ..volume.coarse import cell_camera
from ..volume.layout import BLOCK
from ..volume.mesh import Mesh, assemble, cube_observed
from .field import MixedField, torch_threads
from .support import RINGS, View, supported, with_ring

BRICK = 8
"""Grid cells per brick edge."""
CHUNK_BRICKS = 8
"""Bricks per chunk edge."""


def _on(field: MixedField, points: np.ndarray) -> torch.Tensor:
    """``points`` as float32 on the field's device."""
    return torch.from_numpy(np.asarray(points, np.float32)).to(field.device)


def _eval(field: MixedField, points: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray]:
    tsdf, rgb = [], []
    with torch.no_grad():
        for i in range(0, len(points), batch):
            t, c = field(_on(field, points[i:i + batch]))
            tsdf.append(t.cpu().numpy())
            rgb.append(c.cpu().numpy())
    if not tsdf:
        return np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(tsdf), np.concatenate(rgb)


def _eval_grid(field: MixedField, points: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """TSDF at grid points and the points that count (a cube counts when its 8 corners do).

    A field with a network counts everywhere it is evaluated (see the module note). The coarse-only
    field counts where the coarse grid observed the point (as in `taichi_remix.volume.mesh`: no surface
    at the seam between observed and unobserved space).
    """
    if field.network is not None:
        tsdf, _ = _eval(field, points, batch)
        return tsdf, np.ones(len(points), bool)
    base, valid = [], []
    with torch.no_grad():
        for i in range(0, len(points), 4 * batch):
            b, _, v = field.coarse_base(_on(field, points[i:i + 4 * batch]))
            base.append(b.cpu().numpy())
            valid.append(v.cpu().numpy())
    tsdf = np.concatenate(base) if base else np.zeros(0, np.float32)
    return tsdf, np.concatenate(valid) if valid else np.zeros(0, bool)


def keyframe_views(field: MixedField) -> list[View]:
    """The views of :func:`.support.supported`: every keyframe the field's coarse grid holds (reduced,
    at the latest corrected pose), its centre depth and depth range stacked per cell of its pixels."""
    if field.coarse is None:
        return []
    k = field.coarse.downsample
    return [View(np.concatenate([f.depth[..., None], f.depth_range.astype(np.float32)], -1),
                 cell_camera(f.intrinsics, k), f.pose, k) for f in field.coarse.frames.values()]


def active_bricks(field: MixedField, spacing: float, band: float) -> np.ndarray:
    """[B, 3] int64 brick coordinates (brick b covers grid points ``b * BRICK + [0, BRICK]``) to evaluate."""
    blocks = field.coarse.volume.export_blocks()
    if not len(blocks.coords):
        return np.zeros((0, 3), np.int64)
    near = (blocks.weight > 0) & (np.abs(blocks.tsdf) < band)
    k, i, j, l = np.nonzero(near)
    voxels = blocks.coords[k].astype(np.int64) * BLOCK + np.stack([i, j, l], 1)
    v = field.coarse.volume.voxel_size
    lo = np.floor((voxels - 1) * v / (spacing * BRICK)).astype(np.int64)
    hi = np.floor((voxels + 1) * v / (spacing * BRICK)).astype(np.int64)
    span = int((hi - lo).max()) + 1
    offs = np.stack(np.meshgrid(*[np.arange(span)] * 3, indexing="ij"), -1).reshape(-1, 3)
    found = []
    for i in range(0, len(lo), 65536):  # bounded temporaries on large scenes
        l, h = lo[i:i + 65536], hi[i:i + 65536]
        bricks = (l[:, None, :] + offs[None]).reshape(-1, 3)
        bricks = bricks[np.all(bricks <= np.repeat(h, len(offs), 0), 1)]
        found.append(np.unique(bricks, axis=0))
    return np.unique(np.concatenate(found), axis=0)


def mixed_mesh(field: MixedField, spacing: float = 0.02, band: float = 0.8, batch: int = 65536,
               with_color: bool = True, threads: int | None = None, support: bool = True) -> Mesh:
    """Marching-cubes mesh of the field's zero level set near the coarse surface (see the module note).

    Args:
        spacing: grid step in metres.
        band: coarse voxels with ``|tsdf| < band`` (coarse truncation units) seed the evaluated region.
        batch: points per network call.
        threads: torch threads while meshing (None: unchanged).
        support: keep only the faces the keyframes support (:func:`.support.supported`, with the
            field's truncation as the margin: the band where the TSDF loss reached the network) and
            the faces within :data:`.support.RINGS` rings of them; False keeps every face (for studies).
    """
    with torch_threads(threads):
        mesh = _mixed_mesh(field, spacing, band, batch)
        if support and len(mesh.faces):
            views = keyframe_views(field)
            if views:
                ok = supported(mesh.vertices, views, field.trunc)
                mesh = mesh.subset(with_ring(mesh.faces, ok[mesh.faces].all(1), RINGS))
        if with_color and len(mesh.vertices):
            mesh = Mesh(mesh.vertices, mesh.faces, _vertex_colors(field, mesh.vertices, batch), mesh.normals)
        return mesh


BLACK = 0.5 / 255
"""A colour below this in every channel is written as (0, 0, 0) in a PLY's 8-bit colours."""


def _vertex_colors(field: MixedField, vertices: np.ndarray, batch: int) -> np.ndarray:
    """[V, 3] colours from the field's colour branch. A vertex it leaves black (a residual that overshot
    below zero, or the residual alone far from any colour the loss reached) takes the coarse grid's colour
    where that is not black, else the colour of the nearest vertex that is not (a camera's pure black,
    every channel below half a level, is noise-free darkness no real sensor reads)."""
    _, rgb = _eval(field, vertices, batch)
    rgb = np.clip(rgb, 0.0, 1.0).astype(np.float32)
    black = np.all(rgb < BLACK, axis=1)
    if field.coarse is None or not black.any():
        return rgb
    with torch.no_grad():
        base = np.concatenate([field.coarse_base(_on(field, vertices[i:i + batch]))[1].cpu().numpy()
                               for i in range(0, len(vertices), batch)])
    base = np.clip(base, 0.0, 1.0)
    coloured = black & ~np.all(base < BLACK, axis=1)
    rgb[coloured] = base[coloured]
    black &= ~coloured
    if black.any() and not black.all():
        _, nearest = cKDTree(vertices[~black]).query(vertices[black])
        rgb[black] = rgb[~black][nearest]
    return rgb


def _mixed_mesh(field: MixedField, spacing: float, band: float, batch: int) -> Mesh:
    bricks = active_bricks(field, spacing, band)
    size = CHUNK_BRICKS * BRICK + 1
    all_v, all_f, all_n, n_v = [], [], [], 0
    if len(bricks):
        chunk_of = np.floor_divide(bricks, CHUNK_BRICKS)
        for chunk in np.unique(chunk_of, axis=0):
            lo_b = chunk * CHUNK_BRICKS
            members = bricks[np.all((bricks >= lo_b) & (bricks <= lo_b + CHUNK_BRICKS), 1)]
            mask = np.zeros((size,) * 3, bool)
            for b in members - lo_b:
                lo = b * BRICK
                mask[lo[0]:lo[0] + BRICK + 1, lo[1]:lo[1] + BRICK + 1, lo[2]:lo[2] + BRICK + 1] = True
            idx = np.argwhere(mask)
            origin = lo_b * BRICK
            tsdf_pts, counts = _eval_grid(field, (idx + origin) * spacing, batch)
            tsdf = np.ones((size,) * 3, np.float32)
            tsdf[mask] = tsdf_pts  # argwhere and boolean indexing share C order
            mask[mask] = counts
            if tsdf_pts.min() > 0 or tsdf_pts.max() < 0:
                continue
            verts, faces, normals, _ = marching_cubes(tsdf, level=0.0, allow_degenerate=False)
            cube = np.clip(np.floor(verts[faces].mean(1)).astype(int), 0, size - 2)
            faces = faces[cube_observed(mask)[cube[:, 0], cube[:, 1], cube[:, 2]]]
            if not len(faces):
                continue
            used, faces = np.unique(faces, return_inverse=True)
            all_v.append((verts[used] + origin) * spacing)
            all_n.append(-normals[used])
            all_f.append(faces.reshape(-1, 3) + n_v)
            n_v += len(used)
    return assemble(all_v, all_f, all_n, None, spacing)


def render_view(field: MixedField, pose: np.ndarray, intrinsics: Intrinsics, *, near: float = 0.1,
                far: float = 6.0, search_samples: int = 256, surface_samples: int = 48,
                range_d: float = 0.15, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] (metres, 0 where no surface) and colour [H, W, 3] in [0, 1] seen from ``pose``.

    Pass 1 puts ``search_samples`` uniform samples in [near, far] on each pixel ray and takes the first
    positive-to-negative TSDF crossing (linearly interpolated) as a depth guess; pass 2 composites
    ``surface_samples`` stratified samples within ``range_d`` of it (bin centres, no jitter) with the
    paper's weights. Pixel rays are processed ``chunk`` at a time.
    """
    R = _on(field, np.asarray(pose)[:3, :3])
    t = _on(field, np.asarray(pose)[:3, 3])
    dirs = _on(field, pixel_rays(intrinsics).reshape(-1, 3)) @ R.T
    n = dirs.shape[0]
    depth_out = dirs.new_zeros(n)
    rgb_out = dirs.new_zeros(n, 3)
    zs = near + (far - near) * (torch.arange(search_samples, device=dirs.device) + 0.5) / search_samples
    with torch.no_grad():
        for i in range(0, n, chunk):
            d = dirs[i:i + chunk]
            r = d.shape[0]
            pts = (t + d[:, None, :] * zs[None, :, None]).reshape(-1, 3)
            tsdf, _ = field(pts)
            tsdf = tsdf.view(r, -1)
            cross = (tsdf[:, :-1] > 0) & (tsdf[:, 1:] <= 0)
            has = cross.any(1)
            if not bool(has.any()):
                continue
            k = cross.to(torch.uint8).argmax(1)
            a = tsdf.gather(1, k[:, None])[:, 0]
            b = tsdf.gather(1, (k + 1)[:, None])[:, 0]
            z0 = zs[k] + (zs[1] - zs[0]) * a / (a - b).clamp(min=1e-6)
            guess = torch.where(has, z0, torch.zeros_like(z0))
            z = sample_depths(guess, surface_samples, 0, range_d, near, far, perturb=False)
            rows = has.nonzero()[:, 0]
            z = z[rows]
            dd = d[rows]
            pts = (t + dd[:, None, :] * z[..., None]).reshape(-1, 3)
            tsdf2, rgb2 = field(pts)
            w = render_weights(tsdf2.view(len(rows), -1), z, field.trunc)
            c, depth = composite(w, rgb2.view(len(rows), -1, 3), z)
            depth_out[i + rows] = depth
            rgb_out[i + rows] = c.clamp(0, 1)
    h, w_ = intrinsics.height, intrinsics.width
    return depth_out.view(h, w_).cpu().numpy(), rgb_out.view(h, w_, 3).cpu().numpy()
