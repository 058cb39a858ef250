"""The mixed field of RemixFusion: coarse explicit TSDF/RGB (trilinear, Taichi) + learned residual (torch).

``tsdf(p) = clamp(coarse(p) * c_trunc / tr, -1, 1) + residual(p)`` and ``rgb(p) = coarse_rgb(p) +
residual_rgb(p)``, the TSDF in units of the residual's truncation ``tr`` (``residual.trunc``).

Partly observed coarse points (some trilinear corners without weight): with ``partial`` (the default,
``residual.partial_coarse``) the base there is the interpolant renormalised over the observed corners
(:func:`~taichi_remix.volume.query.query` with ``partial``), where they carry enough of the weight;
otherwise, and where no corner is observed, TSDF 1 (free / unknown) and colour 0, with zero gradient.
They are *not* masked from the losses, so the residual can still add surface the coarse grid missed
(at 10 cm the grid misses thin structures; a keyframe ray always has an observed depth).

Scene bound: the hash grid is unbounded (world coordinates hashed directly), only OneBlob and the
coarsest hash level need a box. While streaming we do not know the scene's extent, so the box is fixed
at creation: a cube of half-size ``half_extent`` (default ``mapping.far``, the farthest depth that is
sampled) around the first camera's centre. OneBlob clamps outside it, so a camera that leaves the box
still works, with coarser positional encoding out there.
"""

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..backend import torch_device
from ..config import Config
from ..nn.decoder import ResidualField
from ..profiling import section
from ..volume.coarse import CoarseGrid
from .hash_kernel import taichi_hash_interp
from ..volume.query import query


@dataclass(frozen=True)
class FieldValues:
    """The mixed field at N points."""

    tsdf: Tensor
    """[N] TSDF in truncation units of ``residual.trunc``."""
    rgb: Tensor
    """[N, 3] colour."""
    coarse_tsdf: Tensor
    """[N] the coarse base (rescaled and clamped; 1 where unobserved)."""
    coarse_valid: Tensor
    """[N] bool, the coarse grid observed all 8 corners."""


def scene_box(centre: np.ndarray, half_extent: float) -> tuple[Tensor, Tensor]:
    """[3] min and max corners of a cube around ``centre``."""
    c = torch.as_tensor(np.asarray(centre, dtype=np.float32))
    return c - half_extent, c + half_extent


class MixedField(torch.nn.Module):
    """Coarse grid + residual network, as one differentiable function of world points.

    Args:
        coarse: the coarse grid (queried live: what it fuses later is seen at once).
        network: the residual, or None for the coarse-only field.
        trunc: the residual's truncation ``tr`` in metres.
        network_only: drop the coarse base (the network learns everything: the ablation).
        partial: read partly observed coarse points from their observed corners (see the module note).
    """

    def __init__(self, coarse: CoarseGrid | None, network: ResidualField | None, trunc: float,
                 network_only: bool = False, partial: bool = False):
        super().__init__()
        if network is None and (network_only or coarse is None):
            raise ValueError("a field needs a coarse base, a network, or both")
        self.coarse = coarse
        self.network = network
        self.trunc = float(trunc)
        self.network_only = bool(network_only)
        self.partial = bool(partial)

    @classmethod
    def from_config(cls, cfg: Config, coarse: CoarseGrid, centre: np.ndarray, residual: bool = True,
                    network_only: bool = False, half_extent: float | None = None,
                    device: torch.device | str | None = None) -> "MixedField":
        """The field of a run whose first camera sits at ``centre`` (see the module note on the box), its
        network on ``device`` (default: the run's, :func:`~taichi_remix.backend.torch_device`)."""
        network = None
        if residual or network_only:
            with torch.device(device if device is not None else torch_device()):
                lo, hi = scene_box(centre, cfg.mapping.far if half_extent is None else half_extent)
                network = ResidualField.from_config(cfg.residual, lo, hi)
            if cfg.residual.hash_kernel == "taichi":
                network.grid.interp = taichi_hash_interp
        return cls(coarse, network, cfg.residual.trunc, network_only, cfg.residual.partial_coarse)

    @property
    def has_network(self) -> bool:
        return self.network is not None

    @property
    def device(self) -> torch.device:
        """Where the field takes its points and gives its values: its network's device, else the run's."""
        return self.network.grid.table.device if self.network is not None else torch_device()

    def coarse_base(self, points: Tensor, clamp: float = 1.0) -> tuple[Tensor, Tensor, Tensor]:
        """(tsdf [N] rescaled and clamped to [-clamp, clamp], rgb [N, 3], valid [N]: all 8 corners
        observed), differentiable in the points."""
        vol = self.coarse.volume
        with section("coarse query"):
            raw, rgb, valid = query(vol, points, partial=self.partial)
        return (raw * (vol.trunc / self.trunc)).clamp(-clamp, clamp), rgb, valid

    def evaluate(self, points: Tensor, amplification: float = 1.0) -> FieldValues:
        """The field and its coarse base at world ``points`` [N, 3] (float32).

        ``amplification`` k > 1 is BA's gradient amplification: the coarse TSDF the residual is added to
        is clamped to [-k, k] instead of [-1, 1] (its gradient reaches k truncations from the surface),
        while the decoder's input stays clamped to [-1, 1].
        """
        points = points.contiguous()
        n = points.shape[0]
        if self.network_only:
            ones = points.new_ones(n)
            out = self.network(points)
            return FieldValues(out.tsdf, out.rgb, ones, points.new_zeros(n, dtype=torch.bool))
        wide, c_rgb, valid = self.coarse_base(points, clamp=max(1.0, amplification))
        c_tsdf = wide.clamp(-1.0, 1.0) if amplification > 1 else wide
        if self.network is None:
            return FieldValues(wide, c_rgb, c_tsdf, valid)
        out = self.network(points, c_tsdf, c_rgb, coarse_tsdf_added=wide if amplification > 1 else None)
        return FieldValues(out.tsdf, out.rgb, c_tsdf, valid)

    def forward(self, points: Tensor, amplification: float = 1.0) -> tuple[Tensor, Tensor]:
        """(tsdf [N] in truncation units, rgb [N, 3]) at world ``points`` [N, 3] (see :meth:`evaluate`)."""
        v = self.evaluate(points, amplification)
        return v.tsdf, v.rgb


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run a block with ``n`` torch threads (None: unchanged), restoring the previous count after.

    Torch at 2 threads on 2 cores is 5-15x slower than at 1 when the other core is busy; callers that
    know better than the backend's global setting use this for one step only.
    """
    previous = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n:
            torch.set_num_threads(previous)
