"""Reading a depth frame where a voxel projects: the bilinear depth of :class:`~.sparse.SparseVolume`'s
integration, taken only where the four pixels around the projection are one smooth surface."""

import taichi as ti

# Blocks this wide or wider test the four pixels of their bilinear depth at each voxel instead of in a
# pass over every pixel first: their band voxels are few against the frame's pixels (a 640x480 pass costs
# Taichi about 2 ms whatever its body). 30 frames of the 640x480 room, paired frame by frame in both build
# orders, same voxels: integration 7-9 % faster at 2 cm, 2 % slower at 1 cm, where the pass stays (testing
# at every voxel once took a third of the 1 cm update).
SMOOTH_PER_VOXEL_BLOCK = 0.16


@ti.func
def _is_smooth(depth: ti.template(), band, v, u):
    """1 where the four pixels from (u, v) to (u + 1, v + 1) lie in the image, are valid and are within
    ``band`` of each other (one smooth surface: :func:`depth_at` interpolates them), else 0."""
    smooth = 0
    if u >= 0 and v >= 0 and u + 1 < depth.shape[1] and v + 1 < depth.shape[0]:
        d00, d01 = depth[v, u], depth[v, u + 1]
        d10, d11 = depth[v + 1, u], depth[v + 1, u + 1]
        lo = ti.min(ti.min(d00, d01), ti.min(d10, d11))
        hi = ti.max(ti.max(d00, d01), ti.max(d10, d11))
        smooth = lo > 0 and hi - lo < band
    return smooth


@ti.func
def mark_smooth_quads(depth: ti.template(), band, quads: ti.template()):
    """``quads[v, u]`` = :func:`_is_smooth` of every pixel (a parallel loop of the kernel that calls it)."""
    for v, u in ti.ndrange(depth.shape[0], depth.shape[1]):
        quads[v, u] = ti.cast(_is_smooth(depth, band, v, u), ti.u8)


@ti.func
def depth_at(depth: ti.template(), quads: ti.template(), band, uf, vf, u, v, per_voxel: ti.template()):
    """Depth at sub-pixel (uf, vf): bilinear over the four surrounding pixels where they are one smooth
    surface (:func:`_is_smooth`; read from the frame's ``quads``, or tested here when ``per_voxel``), else
    the nearest pixel (u, v).

    Nearest-pixel lookups step the projective distance by a whole pixel's depth range: on a floor seen
    at grazing angles 4-5 m away at 320x240 that is +-3 cm, a full truncation, so a single frame's map
    disagreed with the next frame by 0.2-0.3 truncations even without noise. Small voxels mark the quads
    once a frame (:data:`SMOOTH_PER_VOXEL_BLOCK`).
    """
    d = depth[v, u]
    u0 = ti.cast(ti.floor(uf), ti.i32)
    v0 = ti.cast(ti.floor(vf), ti.i32)
    smooth = 0
    if ti.static(per_voxel):
        smooth = _is_smooth(depth, band, v0, u0)
    else:
        if u0 >= 0 and v0 >= 0:  # (u, v) is in the image, so u0 and v0 are below its size
            smooth = quads[v0, u0]
    if smooth:
        a = uf - u0
        b = vf - v0
        d = ((1 - b) * ((1 - a) * depth[v0, u0] + a * depth[v0, u0 + 1])
             + b * ((1 - a) * depth[v0 + 1, u0] + a * depth[v0 + 1, u0 + 1]))
    return d
