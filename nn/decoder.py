"""Decoders of the residual field and the field itself: coarse base + learned residual."""

from typing import NamedTuple

import torch
from torch import Tensor

from .encoding import HashGrid, OneBlob


def _mlp(in_dim: int, hidden: int, out_dim: int) -> torch.nn.Sequential:
    """Two linear layers with a ReLU between (the paper's "2 layers with a hidden dim of 32")."""
    return torch.nn.Sequential(
        torch.nn.Linear(in_dim, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, out_dim)
    )


def _mlp_of_parts(mlp: torch.nn.Sequential, parts: list[Tensor]) -> Tensor:
    """``mlp(cat(parts, -1))`` for a `_mlp`, without the concatenation: the first layer is one ``addmm``
    per part, so a part that needs no gradient (the encodings of points that do not move) costs no
    backward matmul. On 136k points (a mapping step) the SDF decoder's forward and backward took half
    the time of the concatenated form. The parts after the first accumulate in place: a new ``addmm``
    per part copied the [N, hidden] sum each time (6 of a step's 7 largest copies; the decoder's forward
    and backward 7 % faster on 121k points, the same values bit for bit)."""
    first = mlp[0]
    out, start = None, 0
    for x in parts:
        w = first.weight[:, start:start + x.shape[1]].t()
        out = torch.addmm(first.bias, x, w) if out is None else out.addmm_(x, w)
        start += x.shape[1]
    return mlp[2](mlp[1](out))


class SDFDecoder(torch.nn.Module):
    """Geometry MLP: [hash features, OneBlob, coarse TSDF] -> TSDF residual + geometry features.

    The residual output starts at zero, so an untrained field equals its coarse base.
    """

    def __init__(
        self, hash_dim: int = 32, blob_dim: int = 48, hidden: int = 32, geo_features: int = 15
    ) -> None:
        super().__init__()
        self.mlp = _mlp(hash_dim + blob_dim + 1, hidden, 1 + geo_features)
        with torch.no_grad():
            self.mlp[-1].weight[0].zero_()
            self.mlp[-1].bias[0].zero_()

    def forward(self, hash_feat: Tensor, blob: Tensor, coarse_tsdf: Tensor) -> tuple[Tensor, Tensor]:
        """Args: hash_feat [N, hash_dim], blob [N, blob_dim], coarse_tsdf [N] (truncation units, in [-1, 1]).

        Returns: TSDF residual [N] (truncation units) and geometry features [N, geo_features].
        """
        out = _mlp_of_parts(self.mlp, [hash_feat, blob, coarse_tsdf[:, None]])
        return out[:, 0], out[:, 1:]


class ColorDecoder(torch.nn.Module):
    """Colour MLP: [OneBlob, geometry features, coarse RGB] -> RGB residual (starts at zero)."""

    def __init__(self, blob_dim: int = 48, geo_features: int = 15, hidden: int = 32) -> None:
        super().__init__()
        self.mlp = _mlp(blob_dim + geo_features + 3, hidden, 3)
        with torch.no_grad():
            self.mlp[-1].weight.zero_()
            self.mlp[-1].bias.zero_()

    def forward(self, blob: Tensor, geo: Tensor, coarse_rgb: Tensor) -> Tensor:
        """Args: blob [N, blob_dim], geo [N, geo_features], coarse_rgb [N, 3] in [0, 1]. Returns [N, 3]."""
        return _mlp_of_parts(self.mlp, [blob, geo, coarse_rgb])


class FieldOutput(NamedTuple):
    """What `ResidualField` returns for N points."""

    tsdf: Tensor
    """[N] TSDF in truncation units (coarse base + residual, not clamped)."""
    rgb: Tensor
    """[N, 3] colour (coarse base + residual, not clamped)."""
    extras: dict[str, Tensor]
    """``tsdf_residual`` [N], ``rgb_residual`` [N, 3], ``geo_features`` [N, G]."""


class ResidualField(torch.nn.Module):
    """The implicit half of the mixed representation: O(p) = beta(p) + D(beta(p), rho(p), H(p)).

    The caller supplies the coarse base beta at the points (trilinear reads of the explicit grid, the
    TSDF already rescaled to this field's truncation and clamped to [-1, 1]); the field adds learned
    residuals. Without coarse values (``None``) the base is zero and the networks learn everything
    alone: the network-only ablation.

    Args:
        bound_min, bound_max: [3] scene box in metres (normalises OneBlob; its largest extent sets the
            coarsest hash level).
        The keyword arguments are named after the fields of ``ResidualConfig``.
    """

    def __init__(
        self,
        bound_min: Tensor,
        bound_max: Tensor,
        *,
        hash_levels: int = 16,
        hash_features: int = 2,
        hash_base_resolution: int = 16,
        hash_finest_cell: float = 0.02,
        hash_log2_table_size: int = 16,
        oneblob_bins: int = 16,
        sdf_hidden: int = 32,
        geo_features: int = 15,
        color_hidden: int = 32,
    ) -> None:
        super().__init__()
        self.blob = OneBlob(bound_min, bound_max, oneblob_bins)
        bound_size = float((self.blob.bound_max - self.blob.bound_min).max())
        self.grid = HashGrid(
            bound_size,
            hash_levels,
            hash_features,
            hash_base_resolution,
            hash_finest_cell,
            hash_log2_table_size,
        )
        self.sdf = SDFDecoder(self.grid.out_dim, self.blob.out_dim, sdf_hidden, geo_features)
        self.color = ColorDecoder(self.blob.out_dim, geo_features, color_hidden)

    @classmethod
    def from_config(cls, cfg: object, bound_min: Tensor, bound_max: Tensor) -> "ResidualField":
        """Build from a ``ResidualConfig`` (any object with its attribute names)."""
        names = (
            "hash_levels",
            "hash_features",
            "hash_base_resolution",
            "hash_finest_cell",
            "hash_log2_table_size",
            "oneblob_bins",
            "sdf_hidden",
            "geo_features",
            "color_hidden",
        )
        return cls(bound_min, bound_max, **{name: getattr(cfg, name) for name in names})

    def forward(
        self,
        points: Tensor,
        coarse_tsdf: Tensor | None = None,
        coarse_rgb: Tensor | None = None,
        coarse_tsdf_added: Tensor | None = None,
    ) -> FieldOutput:
        """Query the mixed field.

        Args:
            points: [N, 3] world coordinates in metres.
            coarse_tsdf: [N] coarse TSDF in this field's truncation units, clamped to [-1, 1]; fed to
                the SDF decoder (None: zeros).
            coarse_rgb: [N, 3] coarse colour in [0, 1] (None: zeros).
            coarse_tsdf_added: [N] the coarse TSDF the residual is added to, when it differs from the
                decoder input (BA's gradient amplification passes ``clamp(tsdf, -k, k)``); defaults to
                ``coarse_tsdf``.
        """
        if points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be [N, 3], got {list(points.shape)}")
        n = points.shape[0]
        zeros = points.new_zeros(n)
        coarse_tsdf = zeros if coarse_tsdf is None else coarse_tsdf
        coarse_rgb = points.new_zeros(n, 3) if coarse_rgb is None else coarse_rgb
        base_tsdf = coarse_tsdf if coarse_tsdf_added is None else coarse_tsdf_added
        if coarse_tsdf.shape != (n,) or base_tsdf.shape != (n,) or coarse_rgb.shape != (n, 3):
            raise ValueError("coarse_tsdf and coarse_tsdf_added must be [N], coarse_rgb [N, 3]")
        blob = self.blob(points)
        tsdf_residual, geo = self.sdf(self.grid(points), blob, coarse_tsdf)
        rgb_residual = self.color(blob, geo, coarse_rgb)
        extras = {"tsdf_residual": tsdf_residual, "rgb_residual": rgb_residual, "geo_features": geo}
        return FieldOutput(base_tsdf + tsdf_residual, coarse_rgb + rgb_residual, extras)

    def smoothness_loss(
        self,
        origin: Tensor | None = None,
        size: int = 32,
        spacing: float = 0.1,
        margin: float = 0.05,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Hash smoothness L_smo on a ``size**3`` lattice (see `HashGrid.smoothness_loss`).

        Args:
            origin: [3] lattice corner in metres; None places the lattice at random inside the scene
                box, ``margin`` metres from its faces where it fits, jittered by up to one spacing.
            size, spacing: lattice points per axis and their spacing in metres.
            margin: distance in metres kept from the box faces.
            generator: random source for the placement.
        """
        if origin is None:
            lo, hi = self.blob.bound_min, self.blob.bound_max
            room = (hi - lo - (size - 1) * spacing - 2 * margin).clamp(min=0)
            u = torch.rand(2, 3, generator=generator, device=lo.device)
            origin = lo + margin + u[0] * room + u[1] * spacing
        return self.grid.smoothness_loss(origin, size, spacing)
