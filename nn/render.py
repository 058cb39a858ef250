"""Ray sampling and SDF volume rendering, vectorised over [R rays, S samples].

Depths ``z`` are distances along the ray direction; with camera rays whose direction has unit z in
the camera frame (``K^-1 [u, v, 1]`` rotated to the world), ``z`` is the depth a depth image stores.
"""

import torch
from torch import Tensor


def valid_depth(depth: Tensor) -> Tensor:
    """Mask of observed depths: finite and positive (readers store missing depth as 0)."""
    return torch.isfinite(depth) & (depth > 0)


def _stratified(lo: Tensor, hi: Tensor, n: int, perturb: bool, generator: torch.Generator | None) -> Tensor:
    """``n`` samples per ray in [lo, hi], one per equal bin: uniform in it, or at its centre."""
    if perturb:
        u = torch.rand(lo.shape[0], n, generator=generator, dtype=lo.dtype, device=lo.device)
    else:
        u = lo.new_full((lo.shape[0], n), 0.5)
    t = (torch.arange(n, dtype=lo.dtype, device=lo.device) + u) / n
    return lo[:, None] + (hi - lo)[:, None] * t


def sample_depths(
    depth: Tensor,
    n_surface: int,
    n_uniform: int,
    range_d: float,
    near: float,
    far: float,
    *,
    perturb: bool = True,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Sample depths along rays: stratified near the observed surface plus stratified over [near, far].

    A ray with a valid depth ``d`` gets ``n_surface`` samples in ``[d - range_d, d + range_d]``; a ray
    without one spreads those samples over ``[near, far]`` as well (as the authors' code does), so every
    ray has the same count. All rays get ``n_uniform`` samples in ``[near, far]``.

    Args:
        depth: [R] observed depth in metres (0 or non-finite = missing).
        n_surface, n_uniform: samples per ray of each kind.
        range_d: half-width in metres of the near-surface band.
        near, far: bounds in metres of the uniform samples.
        perturb: jitter each sample inside its bin (training); False puts it at the bin centre.
        generator: random source of the jitter.

    Returns:
        [R, n_surface + n_uniform] depths in metres, sorted along each ray.
    """
    valid = valid_depth(depth)
    lo = torch.where(valid, depth - range_d, near)
    hi = torch.where(valid, depth + range_d, far)
    surface = _stratified(lo, hi, n_surface, perturb, generator)
    uniform = _stratified(
        torch.full_like(depth, near), torch.full_like(depth, far), n_uniform, perturb, generator
    )
    return torch.sort(torch.cat([surface, uniform], -1), -1).values


def ray_points(origins: Tensor, directions: Tensor, z: Tensor) -> Tensor:
    """Points ``o + z * d`` [R, S, 3] of rays with origins and directions [R, 3] at depths z [R, S]."""
    return origins[:, None, :] + directions[:, None, :] * z[..., None]


def render_weights(tsdf: Tensor, z: Tensor, trunc: float) -> Tensor:
    """Rendering weights w(p) of the paper, cut after the first surface and normalised along each ray.

    ``w = sigmoid(tsdf / trunc) * sigmoid(-tsdf / trunc)`` with ``tsdf`` the field's output in
    truncation units, as the paper writes it and the authors' code computes it. For the signed distance
    ``s = tsdf * trunc`` in metres that is ``sigmoid(s / trunc**2) * sigmoid(-s / trunc**2)``, a bell a
    few ``trunc**2`` wide (about 1 cm at tr = 5 cm), so the cut below does not bias the rendered depth
    (a bell ``trunc`` wide in metres would pull it about 0.6 tr towards the camera). Along each ray only
    the samples before ``z_0 + trunc`` count, where ``z_0`` is the last sample in front of the first
    positive-to-negative crossing; a ray that never crosses keeps all its samples. The weights are then
    normalised to sum to 1 (a softmax of the log-weights: exact even where every weight underflows).

    Args:
        tsdf: [R, S] TSDF in truncation units (positive in front of the surface).
        z: [R, S] sample depths in metres, increasing along each ray.
        trunc: truncation distance tr in metres.

    Returns:
        [R, S] weights, each row summing to 1.
    """
    x = tsdf / trunc
    log_w = -torch.nn.functional.softplus(-x) - torch.nn.functional.softplus(x)
    return torch.softmax(log_w.masked_fill(~rendered_samples(tsdf, z, trunc), float("-inf")), -1)


def rendered_samples(tsdf: Tensor, z: Tensor, trunc: float) -> Tensor:
    """[R, S] bool: the samples `render_weights` keeps (before ``z_0 + trunc``, ``z_0`` the last sample in
    front of the first positive-to-negative crossing; every sample of a ray that never crosses).

    Only the values up to a ray's first crossing decide its row (a prefix that holds a crossing settles it)."""
    crossing = crossings(tsdf)
    first = crossing.to(torch.uint8).argmax(1, keepdim=True)
    return (z < z.gather(1, first) + trunc) | ~crossing.any(1, keepdim=True)


def crossings(tsdf: Tensor) -> Tensor:
    """[R, S - 1] bool: where a ray's TSDF [R, S] goes from positive to non-positive between two samples."""
    return (tsdf[:, :-1] > 0) & (tsdf[:, 1:] <= 0)


def composite(weights: Tensor, rgb: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """Rendered colour [R, 3] and depth [R] from weights [R, S], colours [R, S, 3], z [R, S]."""
    return (weights[..., None] * rgb).sum(-2), (weights * z).sum(-1)
