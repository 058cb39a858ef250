"""Bundle adjustment: the index normalisation keeps poses when it rescales, and residual BA removes
much of a drift injected into the poses of a synthetic sequence."""


import numpy as np
import torch

from taichi_remix.config_files import load_config
from taichi_remix.geometry import se3_exp


def test_outgrowing_the_index_horizon_moves_no_keyframe():
    from taichi_remix.geometry import Intrinsics
    from taichi_remix.mapping.ba import BundleAdjuster
    from taichi_remix.mapping.keyframes import KeyframeDatabase
    from taichi_remix.pose_store import PoseStore

    cfg = load_config(config="synthetic", overrides=["ba.index_horizon=4", "ba.hidden=16"])
    poses = PoseStore(1)
    db = KeyframeDatabase(poses)
    intr = Intrinsics(50.0, 50.0, 8.0, 6.0, 16, 12)
    rng = np.random.default_rng(0)

    def add(n):
        for _ in range(n):
            pose = se3_exp(np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 0.2, 3)]))
            db.add(np.ones((12, 16), np.float32), np.zeros((12, 16, 3), np.uint8), intr, poses.add(len(poses), pose))

    ba = BundleAdjuster(None, db, cfg)
    add(4)
    ba.sync()
    with torch.no_grad():  # a trained head: every keyframe but the anchor is corrected
        ba.model.head.weight.normal_(0, 0.5)
    before = ba.corrected_poses()
    assert np.abs(before[1:] - np.stack([db.pose(i) for i in range(1, 4)])).max() > 1e-3
    add(3)
    ba.sync()
    assert ba.horizon == 8 and len(ba.base) == 7
    np.testing.assert_allclose(ba.corrected_poses()[:4], before, atol=1e-9)
    x = ba.index_input(7)
    assert x[0] == -1 and x[-1] < 1


def _drifted(frames, per_frame):
    """[N, 4, 4] the frames' ground-truth poses with a drift growing by ``per_frame`` (camera frame) each frame."""
    return np.array([f.gt_pose @ np.linalg.matrix_power(per_frame, f.index) for f in frames])


def test_residual_ba_reduces_an_injected_drift(tmp_path, taichi_release_backend):
    from taichi_remix.eval.ate import ate
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.slam import Reconstruction
    from taichi_remix.synth import generate

    frames = list(open_sequence(str(generate(tmp_path / "seq", frames=40, width=160, height=120))))
    truth = np.array([f.gt_pose for f in frames])
    stamps = np.array([f.timestamp for f in frames])
    drift = se3_exp(np.array([0.002, 0.0, 0.001, 0.0, 0.0015, 0.0]))  # 2.2 mm and 0.09 deg per frame
    drifted = _drifted(frames, drift)
    before = ate(stamps, drifted, stamps, truth).rmse
    cfg = load_config(config="synthetic", overrides=[
        "mapping.warmup_iterations=100", "mapping.iterations=10", "ba.iterations=10",
        "mapping.rays_per_step=1024", "mapping.current_frame_rays=128", "ba.mode=rba",
        "mapping.final_iterations=0"])
    recon = Reconstruction(cfg, drifted, threaded=False)  # fused at the given poses
    result = recon.run(frames)
    np.testing.assert_allclose(result.frontend_poses, drifted)  # traj_frontend.txt
    after = ate(stamps, result.poses, stamps, truth).rmse
    print(f"injected drift: ATE {100 * before:.2f} cm, after residual BA {100 * after:.2f} cm")
    assert after < 0.7 * before  # measured: 2.57 -> 1.57 cm (k = 2 on the same data: bench/ablation_ba.py)
