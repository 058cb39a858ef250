"""Differentiable rotations in torch: axis-angle <-> matrix (Rodrigues), batched."""

import torch
from torch import Tensor


def hat(w: Tensor) -> Tensor:
    """Skew-symmetric matrices [..., 3, 3] of vectors [..., 3]."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1),
                        torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] of axis-angle vectors [..., 3]; smooth through the zero rotation."""
    theta2 = (w * w).sum(-1)[..., None, None]
    small = theta2 < 1e-8
    theta = theta2.clamp(min=1e-8).sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp(min=1e-8))
    W = hat(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * W + b * (W @ W)


def so3_log(R: Tensor) -> Tensor:
    """Axis-angle vectors [..., 3] of rotation matrices [..., 3, 3] (angles below pi; not for gradients)."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1, 1)
    theta = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(theta)
    scale = torch.where(sin.abs() < 1e-7, 0.5 + theta**2 / 12, theta / (2 * sin.clamp(min=1e-7)))
    return v * scale[..., None]


def pose_matrix(aa: Tensor, t: Tensor) -> Tensor:
    """Camera-to-world matrices [..., 4, 4] from axis-angle [..., 3] and translation [..., 3]."""
    top = torch.cat([so3_exp(aa), t[..., :, None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)
