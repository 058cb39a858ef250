"""One mapping step's pure-torch part: sample depths along rays, query a field, render, weigh the losses.

The field is any callable ``points [N, 3] -> (tsdf [N] in truncation units, rgb [N, 3])`` (the engine's
mixed field; a plain `ResidualField` wrapped in a lambda in tests), so that mapping and bundle adjustment
(which moves the ray origins and directions through the poses) share this code.
"""

from collections.abc import Callable

import torch
from torch import Tensor

from .losses import total_loss
from .render import (composite, crossings, ray_points, render_weights, rendered_samples, sample_depths,
                     valid_depth)

Field = Callable[[Tensor], tuple[Tensor, Tensor]]


def render_rays(field: Field, origins: Tensor, directions: Tensor, z: Tensor, trunc: float,
                depth: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Render rays [R, 3] at sample depths z [R, S].

    Without ``depth`` every sample is one batched field query. With the rays' observed ``depth`` [R], only
    the samples that can reach a loss of `mapping_loss` are queried with a graph (`_loss_samples`): the
    losses and every gradient are those of querying them all.

    Returns: colour [R, 3], depth [R], the field TSDF at the samples [R, S].
    """
    r, s = z.shape
    points = ray_points(origins, directions, z)
    if depth is None:
        tsdf, rgb = field(points.reshape(-1, 3))
        tsdf, rgb = tsdf.view(r, s), rgb.view(r, s, 3)
    else:
        tsdf, rgb = _loss_samples(field, points, z, depth, trunc)
    weights = render_weights(tsdf, z, trunc)
    color, rendered = composite(weights, rgb, z)
    return color, rendered, tsdf


def _loss_samples(field: Field, points: Tensor, z: Tensor, depth: Tensor, trunc: float) -> tuple[Tensor, Tensor]:
    """The field at the samples [R, S] (points [R, S, 3]) that a loss of `mapping_loss` reads: TSDF [R, S]
    and colour [R, S, 3], with a graph there and constants elsewhere.

    A sample reaches a loss when it lies in the TSDF band or in free space (``z < depth + trunc``, a prefix
    of the ray) or when `rendered_samples` keeps it. The rest (a third of a step's samples, behind the
    observed surface) would get zero gradient, so they are queried only where a ray's prefix holds no
    crossing of the field, without a graph, to find its first crossing; elsewhere they read TSDF 1 and
    colour 0, which changes no rendering weight (the prefix settles it) and no loss (they are masked).
    """
    r, s = z.shape
    tsdf, rgb = z.new_ones(r, s), z.new_zeros(r, s, 3)

    def query(mask: Tensor) -> None:
        nonlocal tsdf, rgb
        t, c = field(points[mask])
        tsdf = tsdf.masked_scatter(mask, t)
        rgb = rgb.masked_scatter(mask[..., None].expand(r, s, 3), c)

    prefix = valid_depth(depth)[:, None] & (z < depth[:, None] + trunc)
    if prefix.any():
        query(prefix)
    unsettled = ~prefix & ~(crossings(tsdf) & prefix[:, 1:]).any(1, keepdim=True)
    if unsettled.any():
        with torch.no_grad():
            t, _ = field(points[unsettled])
        tsdf = tsdf.masked_scatter(unsettled, t)
    behind = rendered_samples(tsdf.detach(), z, trunc) & ~prefix
    if behind.any():
        query(behind)
    return tsdf, rgb


def mapping_loss(field: Field, origins: Tensor, directions: Tensor, depth: Tensor, rgb: Tensor, *,
                 trunc: float, surface_samples: int, uniform_samples: int, range_d: float, near: float,
                 far: float, weights: dict[str, float], smooth: Tensor | None = None,
                 generator: torch.Generator | None = None, free_space_one_sided: bool = False
                 ) -> dict[str, Tensor]:
    """The weighted loss of `total_loss` on rays with observed ``depth`` [R] and ``rgb`` [R, 3].

    ``weights`` holds ``w_rgb, w_depth, w_sdf, w_fs, w_smooth``.
    """
    z = sample_depths(depth, surface_samples, uniform_samples, range_d, near, far, generator=generator)
    color, rendered, tsdf = render_rays(field, origins, directions, z, trunc, depth)
    return total_loss(color, rendered, tsdf, z, rgb, depth, trunc, smooth, **weights,
                      free_space_one_sided=free_space_one_sided)
