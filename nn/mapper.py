"""One mapping step's pure-torch part: sample depths along rays, query a field, render, weigh the losses.

The field is any callable ``points [N, 3] -> (tsdf [N] in truncation units, rgb [N, 3])`` (the engine's
mixed field; a plain `ResidualField` wrapped in a lambda in tests), so that mapping and bundle adjustment
(which moves the ray origins and directions through the poses) share this code.
"""

from collections.abc import Callable

import torch
from torch import Tensor

from .losses import total_loss
from .render import composite, ray_points, render_weights, sample_depths

Field = Callable[[Tensor], tuple[Tensor, Tensor]]


def render_rays(field: Field, origins: Tensor, directions: Tensor, z: Tensor, trunc: float
                ) -> tuple[Tensor, Tensor, Tensor]:
    """Render rays [R, 3] at sample depths z [R, S] through one batched field query.

    Returns: colour [R, 3], depth [R], the field TSDF at the samples [R, S].
    """
    r, s = z.shape
    points = ray_points(origins, directions, z).reshape(-1, 3)
    tsdf, rgb = field(points)
    tsdf, rgb = tsdf.view(r, s), rgb.view(r, s, 3)
    weights = render_weights(tsdf, z, trunc)
    color, depth = composite(weights, rgb, z)
    return color, depth, tsdf


def mapping_loss(field: Field, origins: Tensor, directions: Tensor, depth: Tensor, rgb: Tensor, *,
                 trunc: float, surface_samples: int, uniform_samples: int, range_d: float, near: float,
                 far: float, weights: dict[str, float], smooth: Tensor | None = None,
                 generator: torch.Generator | None = None, free_space_one_sided: bool = False
                 ) -> dict[str, Tensor]:
    """The weighted loss of `total_loss` on rays with observed ``depth`` [R] and ``rgb`` [R, 3].

    ``weights`` holds ``w_rgb, w_depth, w_sdf, w_fs, w_smooth``.
    """
    z = sample_depths(depth, surface_samples, uniform_samples, range_d, near, far, generator=generator)
    color, rendered, tsdf = render_rays(field, origins, directions, z, trunc)
    return total_loss(color, rendered, tsdf, z, rgb, depth, trunc, smooth, **weights,
                      free_space_one_sided=free_space_one_sided)
