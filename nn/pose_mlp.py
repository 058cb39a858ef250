"""Pose corrections for bundle adjustment: the residual pose MLP (RBA) and free per-keyframe poses (TBA).

Both map keyframe base poses (axis-angle ``aa`` [K, 3], translation ``t`` [K, 3]) to corrected ones by
adding a 6-D correction in axis-angle / translation space, as in the paper (eq. 13-14). Keyframe 0 is
the anchor of the map and is never moved.
"""

import torch
from torch import Tensor


class PoseMLP(torch.nn.Module):
    """Residual BA: ``[index_input, aa, t] -> scale * 6-D correction`` through ``layers`` ELU layers.

    The output layer starts at zero, so BA starts from the base poses. ``index_input`` is the
    normalised keyframe index in [-1, 1] (the caller chooses the normalisation).
    """

    def __init__(self, hidden: int = 256, layers: int = 3, scale: float = 0.01) -> None:
        super().__init__()
        dims = [7] + [hidden] * layers
        body: list[torch.nn.Module] = []
        for a, b in zip(dims, dims[1:]):
            body += [torch.nn.Linear(a, b), torch.nn.ELU()]
        self.body = torch.nn.Sequential(*body)
        self.head = torch.nn.Linear(dims[-1], 6)
        self.scale = float(scale)
        self.zero_head()

    def zero_head(self) -> None:
        """Make every correction zero again (used when the base poses absorb the current ones)."""
        with torch.no_grad():
            self.head.weight.zero_()
            self.head.bias.zero_()

    def forward(self, index_input: Tensor, aa: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Corrected (aa [K, 3], t [K, 3]) of K keyframes in index order (row 0 stays put)."""
        x = torch.cat([index_input[:, None], aa, t], -1)
        delta = self.scale * self.head(self.body(x))
        delta = delta * anchor_mask(len(index_input), delta)
        return aa + delta[:, :3], t + delta[:, 3:]


class FreePoses(torch.nn.Module):
    """Traditional BA: one free 6-D correction per keyframe (capacity grows by doubling)."""

    def __init__(self, capacity: int = 64) -> None:
        super().__init__()
        self.delta = torch.nn.Parameter(torch.zeros(capacity, 6))

    def reserve(self, n: int) -> bool:
        """Make room for ``n`` keyframes; True when the parameter was replaced (rebuild its optimiser)."""
        if n <= self.delta.shape[0]:
            return False
        grown = self.delta.new_zeros(max(n, 2 * self.delta.shape[0]), 6)
        grown[: self.delta.shape[0]] = self.delta.detach()
        self.delta = torch.nn.Parameter(grown)
        return True

    def zero_(self) -> None:
        """Make every correction zero again."""
        with torch.no_grad():
            self.delta.zero_()

    def forward(self, index_input: Tensor, aa: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Corrected (aa [K, 3], t [K, 3]) of the first K keyframes (``index_input`` is unused)."""
        k = aa.shape[0]
        if k > self.delta.shape[0]:
            raise ValueError(f"{k} keyframes but room for {self.delta.shape[0]}: call reserve first")
        delta = self.delta[:k]
        delta = delta * anchor_mask(k, delta)
        return aa + delta[:, :3], t + delta[:, 3:]


def anchor_mask(k: int, like: Tensor) -> Tensor:
    """[K, 1] ones with a zero in row 0: keyframe 0 keeps its pose."""
    mask = torch.ones(k, 1, dtype=like.dtype, device=like.device)
    mask[0] = 0
    return mask
