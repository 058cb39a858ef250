"""Sequences the tracker once lost, tracked end to end (slow: 120 frames of 320x240 with Kinect noise).

- apartment, seed 2: the coarse-grid stage fired on normal fast motion (a fixed trigger of 0.5 against a
  noise floor near 0.2) and pulled frames 5-7 cm off; with nearest-pixel integration the map of the
  deep stretches disagreed with the next frame by a quarter truncation: 8.8 cm ATE before.
- room, seed 2: noise alone scored above the fixed flag threshold of 0.5, 98 of 120 frames were flagged
  and not fused, and the camera walked away from the map: 33 cm ATE before.
- hall, seed 0 (median depth 3.3-3.9 m, a grazing floor, walls 5-6 m away): a sideways shift and a yaw
  left the TSDF fit almost unchanged, so each frame settled up to 1-2 cm along that valley, and the
  unweighted far points (Kinect v1 noise beyond the 3 cm truncation) outvoted the near ones: 21.6 cm
  ATE before noise weights and the photometric term.
"""

import numpy as np
import pytest

from taichi_remix.synth import generate

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("scene,seed", [("apartment", 2), ("room", 2), ("hall", 0)])
def test_noisy_sequence_is_tracked_under_1cm_without_flags(tmp_path, taichi_release_backend, scene, seed):
    from taichi_remix.config_files import load_config
    from taichi_remix.eval.ate import ate
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.pipeline import ExplicitPipeline

    seq = open_sequence(generate(tmp_path / "seq", scene=scene, frames=120, width=320, height=240,
                                 noise="kinect", seed=seed))
    pipeline = ExplicitPipeline.from_config(load_config(preset="lite", config="synthetic"))
    pipeline.run(seq)
    gt = np.array([f.gt_pose for f in seq])
    error = ate(pipeline.timestamps, pipeline.poses, pipeline.timestamps, gt)
    print(f"{scene} seed {seed}: ATE {100 * error.rmse:.2f} cm (max {100 * error.max:.2f} cm), "
          f"flagged {pipeline.flagged()}")
    assert not pipeline.flagged()
    assert error.rmse < 0.01
