"""The mixed field: coarse trilinear base + residual, gradients to the points and the network."""

import numpy as np
import pytest
import torch

from taichi_remix.config_files import load_config
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

pytestmark = pytest.mark.usefixtures("taichi_backend")


def coarse_scene(tmp_path, frames=10):
    from taichi_remix.volume.coarse import CoarseGrid

    seq = generate(tmp_path / "seq", frames=frames, width=160, height=120)
    cfg = load_config(config="synthetic")
    coarse = CoarseGrid(cfg.coarse)
    sequence = list(open_sequence(str(seq)))
    for f in sequence[::5]:
        coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
    return cfg, coarse, sequence


def surface_points(sequence, n=400, seed=0):
    """Points on the observed surface of the first frame, shifted a little along their rays."""
    f = sequence[0]
    rng = np.random.default_rng(seed)
    from taichi_remix.geometry import backproject

    pts = backproject(f.depth, f.intrinsics, f.gt_pose)
    pts = pts[rng.choice(len(pts), n, replace=False)]
    return torch.tensor(pts + rng.normal(0, 0.03, pts.shape), dtype=torch.float32)


def test_gradients_reach_the_points_through_the_coarse_query_and_the_network(tmp_path):
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.volume.query import query

    cfg, coarse, sequence = coarse_scene(tmp_path)
    pts = surface_points(sequence)
    coarse_only = MixedField(coarse, None, cfg.residual.trunc)
    mixed = MixedField.from_config(cfg, coarse, sequence[0].gt_pose[:3, 3])
    with torch.no_grad():  # an untrained residual is zero and has no slope: give it some
        for layer in (mixed.network.sdf.mlp[-1], mixed.network.color.mlp[-1]):
            layer.weight.normal_(0, 0.3)

    # coarse only: the gradient is the trilinear slope, rescaled, where the base is not clamped
    p = pts.clone().requires_grad_(True)
    tsdf, rgb = coarse_only(p)
    values = coarse_only.evaluate(pts)
    inside = values.coarse_valid & (values.coarse_tsdf.abs() < 1)
    assert int(inside.sum()) > 50
    tsdf.sum().backward()
    q = pts.clone().requires_grad_(True)
    query(coarse.volume, q)[0].sum().backward()
    scale = coarse.volume.trunc / cfg.residual.trunc
    torch.testing.assert_close(p.grad[inside], scale * q.grad[inside], rtol=1e-4, atol=1e-4)
    assert float(p.grad[~values.coarse_valid].abs().sum()) == 0

    # mixed: points and network parameters both get gradients, matching finite differences
    p = pts.clone().requires_grad_(True)
    tsdf, rgb = mixed(p)
    (tsdf.sum() + rgb.sum()).backward()
    assert all(param.grad is not None for param in mixed.network.parameters())
    assert all(float(param.grad.abs().sum()) > 0 for param in mixed.network.grid.parameters())
    assert float((p.grad[inside] - scale * q.grad[inside]).abs().max()) > 1e-3  # the network adds slope
    direction = torch.nn.functional.normalize(torch.randn_like(pts), dim=1)
    eps = 1e-3
    with torch.no_grad():
        def f(x):
            t, c = mixed(x)
            return t + c.sum(1)
        fd = (f(pts + eps * direction) - f(pts - eps * direction)) / (2 * eps)
    analytic = (p.grad * direction).sum(1)
    ok = inside
    # piecewise-smooth field: most points lie inside one cell of every level for +-1 mm
    close = (fd[ok] - analytic[ok]).abs() < 0.05 * analytic[ok].abs() + 0.5
    assert float(close.float().mean()) > 0.9


def test_network_only_and_untrained_mixed_field(tmp_path):
    from taichi_remix.mapping.field import MixedField

    cfg, coarse, sequence = coarse_scene(tmp_path, frames=5)
    pts = surface_points(sequence, 200)
    mixed = MixedField.from_config(cfg, coarse, sequence[0].gt_pose[:3, 3])
    base = MixedField(coarse, None, cfg.residual.trunc, partial=cfg.residual.partial_coarse)  # the same base
    t_mixed, c_mixed = mixed(pts)
    t_base, c_base = base(pts)
    torch.testing.assert_close(t_mixed, t_base)  # residual outputs start at zero
    torch.testing.assert_close(c_mixed, c_base)
    alone = MixedField.from_config(cfg, coarse, sequence[0].gt_pose[:3, 3], network_only=True)
    t_alone, c_alone = alone(pts)
    assert float(t_alone.abs().max()) == 0 and float(c_alone.abs().max()) == 0  # no base at all
    with pytest.raises(ValueError):
        MixedField(None, None, 0.05)
