"""Mapping losses of the paper: rendered colour and depth, approximate TSDF, free space, smoothness."""

import torch
from torch import Tensor

from .render import valid_depth


def _ray_mean(sq: Tensor, mask: Tensor) -> Tensor:
    """Mean over the masked samples of each ray [R, S], then over the rays that have any (0 if none)."""
    count = mask.sum(1)
    per_ray = torch.where(mask, sq, 0.0).sum(1) / count.clamp(min=1)
    has = count > 0
    return (per_ray * has).sum() / has.sum().clamp(min=1)


def rgb_loss(rgb: Tensor, target: Tensor) -> Tensor:
    """L_p: mean squared error of rendered colours [R, 3] against observed ones [R, 3] in [0, 1]."""
    return (rgb - target).square().mean()


def depth_loss(depth: Tensor, target: Tensor) -> Tensor:
    """L_g: mean squared error in metres^2 of rendered depth [R] over the rays with observed depth [R]."""
    valid = valid_depth(target)
    return torch.where(valid, depth - target, 0.0).square().sum() / valid.sum().clamp(min=1)


def tsdf_loss(tsdf: Tensor, z: Tensor, depth: Tensor, trunc: float) -> Tensor:
    """L_tsdf: approximate TSDF loss on the samples inside the band ``|z - d| < trunc``.

    The target of a sample is ``(d - z) / trunc`` in the field's truncation units; the squared error is
    measured in metres^2 (``trunc**2`` times the error in truncation units), as the authors' code does
    (``mapping.w_sdf`` says how that balances the free-space loss). Averaged per ray, then over the rays
    with band samples.

    Args:
        tsdf: [R, S] field TSDF in truncation units.
        z: [R, S] sample depths in metres.
        depth: [R] observed depth in metres (0 = missing: the ray is skipped).
        trunc: truncation distance tr in metres.
    """
    valid = valid_depth(depth)
    d = torch.where(valid, depth, 0.0)[:, None]  # finite everywhere, so masked samples give finite gradients
    band = valid[:, None] & ((z - d).abs() < trunc)
    return _ray_mean(((d - z) - tsdf * trunc).square(), band)


def free_space_loss(tsdf: Tensor, z: Tensor, depth: Tensor, trunc: float, one_sided: bool = False) -> Tensor:
    """L_fs: samples in front of the band (``z < d - trunc``) are pushed to the truncation value 1.

    In truncation units; averaged per ray, then over the rays with such samples. Arguments as
    in `tsdf_loss`; ``one_sided`` penalises only values below 1 (BA with gradient amplification, where
    free space legitimately reads up to k > 1).
    """
    front = valid_depth(depth)[:, None] & (z < depth[:, None] - trunc)
    err = (tsdf - 1).clamp(max=0) if one_sided else tsdf - 1
    return _ray_mean(err.square(), front)


def total_loss(
    rgb: Tensor,
    depth: Tensor,
    tsdf: Tensor,
    z: Tensor,
    target_rgb: Tensor,
    target_depth: Tensor,
    trunc: float,
    smooth: Tensor | None = None,
    *,
    w_rgb: float = 5.0,
    w_depth: float = 0.1,
    w_sdf: float = 1000.0,
    w_fs: float = 10.0,
    w_smooth: float = 1e-6,
    free_space_one_sided: bool = False,
) -> dict[str, Tensor]:
    """The weighted mapping loss L = sum of lambda_i L_i, and its terms.

    Args:
        rgb, depth: [R, 3] and [R] rendered colour and depth (`composite`).
        tsdf, z: [R, S] field TSDF (truncation units) and sample depths (metres).
        target_rgb, target_depth: [R, 3] and [R] observations (depth 0 = missing).
        trunc: truncation distance tr in metres.
        smooth: the hash smoothness term (`ResidualField.smoothness_loss`), or None to leave it out.
        w_rgb, w_depth, w_sdf, w_fs, w_smooth: weights, named as in ``MappingConfig``.
        free_space_one_sided: see `free_space_loss`.

    Returns:
        ``rgb``, ``depth``, ``sdf``, ``fs``, ``smooth`` (unweighted terms) and ``total`` (weighted sum).
    """
    terms = {
        "rgb": rgb_loss(rgb, target_rgb),
        "depth": depth_loss(depth, target_depth),
        "sdf": tsdf_loss(tsdf, z, target_depth, trunc),
        "fs": free_space_loss(tsdf, z, target_depth, trunc, free_space_one_sided),
        "smooth": tsdf.new_zeros(()) if smooth is None else smooth,
    }
    weights = {"rgb": w_rgb, "depth": w_depth, "sdf": w_sdf, "fs": w_fs, "smooth": w_smooth}
    terms["total"] = sum(weights[name] * value for name, value in terms.items())
    return terms


def as_floats(terms: dict[str, Tensor]) -> dict[str, float]:
    """The loss terms as floats, read back from their device in one transfer (one sync on a GPU)."""
    names = list(terms)
    return dict(zip(names, torch.stack([terms[k].detach() for k in names]).tolist())) if names else {}
