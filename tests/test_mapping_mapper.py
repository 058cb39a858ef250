"""Mapping on a synthetic sequence at ground-truth poses: the loss falls and the mixed mesh beats the
coarse one against the ground truth; the mixed field renders the frames' depth."""

import numpy as np
import pytest
import trimesh

from taichi_remix.config_files import load_config
from taichi_remix.eval.mesh_metrics import mesh_metrics, surface_samples
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

pytestmark = pytest.mark.usefixtures("taichi_backend")

STEPS = 60
RAYS = 1024
THREADS = 1  # torch at 1 thread: 2 threads on 2 busy cores measured 5-15x slower


def metrics(mesh, truth):
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return mesh_metrics(surface_samples(tm, 0.01), truth)


def test_mapping_lowers_the_loss_and_the_mixed_mesh_beats_the_coarse_one(tmp_path):
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.mapping.online import OnlineMap
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.mapping.mesh import mixed_mesh, render_view
    from taichi_remix.volume.coarse import CoarseGrid

    seq = generate(tmp_path / "seq", frames=20, width=160, height=120)
    cfg = load_config(config="synthetic", overrides=["mapping.warmup_iterations=0", "mapping.map_every=0",
                                                     f"mapping.rays_per_step={RAYS}"])
    coarse = CoarseGrid(cfg.coarse)
    poses = PoseStore(cfg.mapping.keyframe_every)
    mapping = OnlineMap(cfg, coarse, poses)
    frames = list(open_sequence(str(seq)))
    for f in frames:
        keyframe = poses.add(f.index, f.gt_pose) if poses.is_keyframe(f.index) else None
        if keyframe is not None:
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
        mapping.on_frame(f, f.gt_pose, keyframe)
    assert len(mapping.keyframes) == 4 and mapping.mapper.steps == 0
    mapper = mapping.mapper
    mapper.threads = THREADS
    totals = [mapper.step()["total"] for _ in range(STEPS)]
    first, last = np.mean(totals[:5]), np.mean(totals[-5:])
    print(f"loss {first:.4f} -> {last:.4f} over {STEPS} steps of {RAYS} rays, "
          f"median {np.median(mapper.step_ms):.0f} ms/step")
    assert last < 0.25 * first

    truth = surface_samples(trimesh.load(seq / "gt_points.ply"), 0.01)
    coarse_mesh = mixed_mesh(MixedField(coarse, None, cfg.residual.trunc), 0.02, threads=THREADS)
    mixed = mixed_mesh(mapping.field, 0.02, threads=THREADS)
    c, m = metrics(coarse_mesh, truth), metrics(mixed, truth)
    print(f"coarse: accuracy {100 * c.accuracy:.2f} cm, completion {100 * c.completion:.2f} cm, "
          f"ratio@5cm {c.completion_ratio_5cm:.3f}; mixed: accuracy {100 * m.accuracy:.2f} cm, "
          f"completion {100 * m.completion:.2f} cm, ratio@5cm {m.completion_ratio_5cm:.3f}")
    assert m.accuracy < c.accuracy and m.completion_ratio_5cm > c.completion_ratio_5cm
    assert mixed.colors is not None and mixed.colors.std() > 0.05

    f = frames[10]
    intr = f.intrinsics.scaled(0.25)
    depth, rgb = render_view(mapping.field, f.gt_pose, intr)
    observed = f.depth[1::4, 1::4][: intr.height, : intr.width]
    both = (depth > 0) & (observed > 0)
    assert both.mean() > 0.8 * (observed > 0).mean()
    err = np.abs(depth[both] - observed[both])
    print(f"rendered depth: median error {100 * np.median(err):.2f} cm")
    assert np.median(err) < 0.03 and rgb.shape == (intr.height, intr.width, 3)


def test_the_step_time_is_the_median_of_the_whole_run_or_of_its_latest_steps(tmp_path):
    """The progress line shows the latest steps' median: the whole run's, dominated by the warm-up, hid
    the slower steps beside tracking."""
    from taichi_remix.mapping.online import OnlineMap
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.volume.coarse import CoarseGrid

    seq = generate(tmp_path / "seq", frames=6, width=80, height=60)
    cfg = load_config(config="synthetic", overrides=["mapping.warmup_iterations=3", "mapping.map_every=5",
                                                     "mapping.iterations=2", "mapping.rays_per_step=64",
                                                     "ba.mode=none"])
    coarse = CoarseGrid(cfg.coarse)
    poses = PoseStore(cfg.mapping.keyframe_every)
    mapping = OnlineMap(cfg, coarse, poses, threads=THREADS)
    for f in open_sequence(str(seq)):
        keyframe = poses.add(f.index, f.gt_pose) if poses.is_keyframe(f.index) else None
        if keyframe is not None:
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
        mapping.on_frame(f, f.gt_pose, keyframe)
    ms = mapping.mapper.step_ms
    assert len(ms) == 5 and mapping.steps("map") == 5  # 3 warm-up steps, 2 at frame 5
    assert mapping.ms_per_step("map") == np.median(ms)
    assert mapping.ms_per_step("map", 2) == np.median(ms[-2:]) != np.median(ms)
    assert np.isnan(mapping.ms_per_step("ba"))


def test_background_steps_stand_in_for_final_pass_steps_down_to_the_floor(tmp_path):
    from taichi_remix.mapping.online import OnlineMap
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.volume.coarse import CoarseGrid

    seq = generate(tmp_path / "seq", frames=6, width=80, height=60)
    cfg = load_config(config="synthetic", overrides=["mapping.warmup_iterations=2", "mapping.map_every=0",
                                                     "mapping.rays_per_step=64", "ba.mode=none",
                                                     "mapping.final_iterations=6", "mapping.final_min_iterations=2"])
    coarse = CoarseGrid(cfg.coarse)
    poses = PoseStore(cfg.mapping.keyframe_every)
    mapping = OnlineMap(cfg, coarse, poses, threads=2)
    for f in open_sequence(str(seq)):
        keyframe = poses.add(f.index, f.gt_pose) if poses.is_keyframe(f.index) else None
        if keyframe is not None:
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
        mapping.on_frame(f, f.gt_pose, keyframe)
    assert mapping.final_steps == 6
    for _ in range(3):
        assert mapping.background_step()
    assert mapping.steps("background") == 3 and mapping.mapper.steps == 2 + 3
    assert mapping.final_steps == 3 and mapping.mapper.threads == 2  # its one thread only for the step
    for _ in range(3):
        mapping.background_step()
    assert mapping.final_steps == 2  # the floor
    mapping.finish()
    assert mapping.steps("final") == mapping.final_steps_done == 2
    assert not mapping.background_step()  # once the final pass began, none
    assert mapping.steps("background") == 6 and mapping.mapper.steps == 2 + 6 + 2
    assert mapping.csv().count(",background,") == 6
