"""Pose corrections of bundle adjustment (pure torch): rotations, the pose MLP, free poses."""

import numpy as np
import pytest
import torch
from taichi_remix.nn.lie import pose_matrix, so3_exp, so3_log
from taichi_remix.nn.pose_mlp import FreePoses, PoseMLP

from taichi_remix.geometry import so3_exp as so3_exp_np


def test_so3_exp_matches_numpy_and_log_inverts_it():
    w = torch.tensor([[0.3, -0.2, 0.1], [1e-9, 0.0, 0.0], [0.0, 2.5, -1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    R = so3_exp(w)
    np.testing.assert_allclose(R.numpy(), so3_exp_np(w.numpy()), atol=1e-12)
    np.testing.assert_allclose(so3_log(R).numpy(), w.numpy(), atol=1e-7)


def test_so3_exp_gradients_are_exact_near_and_away_from_zero():
    for w in (torch.tensor([0.3, -0.2, 0.1]), torch.tensor([1e-6, -2e-6, 0.0])):
        assert torch.autograd.gradcheck(so3_exp, (w.double().requires_grad_(),))


def test_pose_matrix_is_rigid():
    T = pose_matrix(torch.tensor([[0.1, 0.2, -0.3]]), torch.tensor([[1.0, 2.0, 3.0]]))[0]
    np.testing.assert_allclose((T[:3, :3] @ T[:3, :3].T).numpy(), np.eye(3), atol=1e-6)
    assert T[3].tolist() == [0, 0, 0, 1] and T[:3, 3].tolist() == [1, 2, 3]


def _fit(model, steps=200, lr=1e-2):
    """Fit the corrections of 5 keyframes to a target offset of 1 cm on every one; returns the output."""
    torch.manual_seed(0)
    aa, t = torch.randn(5, 3) * 0.3, torch.randn(5, 3)
    x = torch.linspace(-1, 1, 5)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        _, t_out = model(x, aa, t)
        ((t_out - t - 0.01) ** 2).sum().backward()
        opt.step()
    with torch.no_grad():
        return model(x, aa, t), (aa, t)


@pytest.mark.parametrize("model", [PoseMLP(hidden=32, layers=3, scale=0.01), FreePoses(capacity=8)],
                         ids=["mlp", "free"])
def test_corrections_start_at_zero_learn_and_never_move_keyframe_zero(model):
    aa, t = torch.randn(5, 3), torch.randn(5, 3)
    out_aa, out_t = model(torch.linspace(-1, 1, 5), aa, t)
    assert torch.equal(out_aa, aa) and torch.equal(out_t, t)  # untrained: the base poses
    (out_aa, out_t), (aa, t) = _fit(model)
    assert torch.equal(out_aa[0], aa[0]) and torch.equal(out_t[0], t[0])  # the anchor stays
    np.testing.assert_allclose((out_t - t)[1:].numpy(), 0.01, atol=2e-3)


def test_free_poses_grow_keeping_their_values():
    model = FreePoses(capacity=2)
    with torch.no_grad():
        model.delta.copy_(torch.arange(12.0).view(2, 6))
    assert model.reserve(5) and model.delta.shape[0] == 5
    assert torch.equal(model.delta[:2], torch.arange(12.0).view(2, 6)) and not model.delta[2:].any()
    assert not model.reserve(4)
    with pytest.raises(ValueError, match="reserve"):
        model(torch.zeros(6), torch.zeros(6, 3), torch.zeros(6, 3))
