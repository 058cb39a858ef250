"""One device for a run's tensors: the keyframe rays, the residual network, the pose MLP, their optimiser
state and everything a mapping step, a BA step and the mesh create are on the run's device (the CPU here,
CUDA where Taichi runs on CUDA), never on torch's default device.

On the CPU the two devices are the same, so the tests make the default device ``meta`` (tensors without
storage): a tensor that some step creates without naming the run's device lands there, and the step
fails as soon as it meets the run's tensors, as it would on a GPU."""

import contextlib
import os
import re

import numpy as np
import pytest
import torch

from taichi_remix.config_files import load_config
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

pytestmark = pytest.mark.usefixtures("taichi_backend")


@contextlib.contextmanager
def default_device(device: str):
    """Make ``device`` torch's default for the block (restored after: the CPU as no default at all, since
    setting one keeps a device mode that dispatches every tensor method again)."""
    before = torch.get_default_device()
    torch.set_default_device(device)
    try:
        yield
    finally:
        torch.set_default_device(None if before == torch.device("cpu") else before)


def test_the_run_device_follows_taichi():
    from taichi_remix.backend import current_backend, torch_device

    assert torch_device() == torch.device(current_backend().arch)


def test_backend_reports_the_device_its_memory_and_the_torch_device():
    from click.testing import CliRunner

    from taichi_remix.backend import current_backend
    from taichi_remix.cli.main import cli

    result = CliRunner().invoke(cli, ["--arch", current_backend().arch, "backend"])
    assert result.exit_code == 0, result.output
    found = re.search(r"; device (.+), ([0-9.]+) GiB; torch (\S+) on (\S+)$", result.stdout.strip())
    assert found, result.stdout
    assert found[3] == torch.__version__ and found[4] == current_backend().arch
    if current_backend().arch == "cpu":
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
        assert abs(float(found[2]) - total) <= 0.05
    else:
        assert abs(float(found[2]) - torch.cuda.get_device_properties(0).total_memory / 2**30) <= 0.05


def test_the_default_meta_device_breaks_a_stray_tensor():
    """The check the tests below rely on: under a meta default, a tensor made without a device cannot
    be mixed with the run's."""
    with default_device("meta"), pytest.raises((RuntimeError, NotImplementedError)):
        float((torch.zeros(3) + torch.ones(3, device="cpu")).sum())


def mapped(folder, overrides: list[str]):
    """An :class:`~taichi_remix.mapping.online.OnlineMap` fed 11 synthetic 80x60 frames at their true poses
    (keyframes every 5th, fused into its coarse grid), and the frames."""
    from taichi_remix.mapping.online import OnlineMap
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.volume.coarse import CoarseGrid

    frames = list(open_sequence(str(generate(folder, frames=11, width=80, height=60))))
    cfg = load_config(config="synthetic", overrides=["mapping.keyframe_every=5", "mapping.rays_per_step=256",
                                                     "mapping.current_frame_rays=32", "ba.mode=rba", "ba.hidden=16",
                                                     *overrides])
    coarse = CoarseGrid(cfg.coarse)
    poses = PoseStore(cfg.mapping.keyframe_every)
    online = OnlineMap(cfg, coarse, poses, threads=1)
    for f in frames:
        keyframe = poses.add(f.index, f.gt_pose) if poses.is_keyframe(f.index) else None
        if keyframe is not None:
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
        online.on_frame(f, f.gt_pose, keyframe)
    return online, frames


def test_mapping_ba_and_the_mesh_create_every_tensor_on_the_run_device(tmp_path):
    from taichi_remix.mapping.mesh import mixed_mesh, render_view

    with default_device("meta"):
        online, frames = mapped(tmp_path / "seq", ["mapping.warmup_iterations=2", "mapping.map_every=5",
                                                   "mapping.iterations=2", "ba.iterations=2"])
        assert online.background_step()
        mesh = mixed_mesh(online.field, 0.04, threads=1)
        depth, rgb = render_view(online.field, frames[0].gt_pose, frames[0].intrinsics, search_samples=32,
                                 surface_samples=8)
    kinds = [kind for kind, _, _ in online.history]
    assert kinds.count("map") == 2 + 2 * 2 and kinds.count("ba") == 2 * 2 and kinds.count("background") == 1
    assert all(np.isfinite(terms["total"]) for _, _, terms in online.history)
    cpu = torch.device("cpu")
    tensors = [*online.field.network.parameters(), *online.field.network.buffers(), *online.ba.model.parameters(),
               online.ba.base, online.keyframes.poses()]
    tensors += [v for group in (online.mapper.optimizer, online.ba.optimizer) for s in group.state.values()
                for v in s.values() if isinstance(v, torch.Tensor)]
    assert {t.device for t in tensors} == {cpu}
    assert online.keyframes.device == online.field.device == online.ba.device == cpu
    assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()
    assert (depth > 0).mean() > 0.5 and np.isfinite(rgb).all()


READBACKS = ("item", "tolist", "cpu", "numpy", "__float__", "__int__", "__bool__")
"""What reads a tensor's values on the host: on a GPU, each is a transfer and a sync."""


@contextlib.contextmanager
def counted_readbacks(monkeypatch, optimizers):
    """Count the reads of :data:`READBACKS` in the block, outside the optimisers' steps (Adam's step counts
    live on the CPU on every device)."""
    counts = {"n": 0, "on": True}
    for name in READBACKS:
        original = getattr(torch.Tensor, name)

        def counting(self, *a, _original=original, **k):
            counts["n"] += counts["on"]
            return _original(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, name, counting)
    for opt in optimizers:
        step = opt.step

        def quiet(*a, _step=step, **k):
            counts["on"] = False
            try:
                return _step(*a, **k)
            finally:
                counts["on"] = True

        monkeypatch.setattr(opt, "step", quiet)
    yield counts
    monkeypatch.undo()


def test_a_mapping_step_and_a_ba_step_read_back_four_times(tmp_path, monkeypatch):
    """What a step reads on the host: its losses, in one transfer (six before), and the three emptiness
    tests of the sample selection (``nn.mapper._loss_samples``: which samples reach a loss); the rays, the
    network and the pose model stay on the device (the newest frame's rays go to it from the host)."""
    online, frames = mapped(tmp_path / "seq", ["mapping.warmup_iterations=1", "mapping.map_every=0"])
    online.ba.step()  # builds the BA's graph pieces once
    with counted_readbacks(monkeypatch, [online.mapper.optimizer]) as counts:
        online.mapper.step((frames[-1], frames[-1].gt_pose))
    assert counts["n"] == 4
    with counted_readbacks(monkeypatch, [online.ba.optimizer]) as counts:
        online.ba.step()
    assert counts["n"] == 4


def test_a_checkpoint_is_read_onto_the_run_device(tmp_path, monkeypatch):
    """Every tensor of a checkpoint is loaded on the run's device (made ``meta`` here, as a GPU run's would be
    CUDA), whatever device wrote it, unless the caller names one."""
    import taichi_remix.checkpoint_file as checkpoint_file

    path = checkpoint_file.save_checkpoint(tmp_path / "state.pt", {"rays": torch.ones(3), "n": 1})
    monkeypatch.setattr(checkpoint_file, "torch_device", lambda: torch.device("meta"))
    assert checkpoint_file.load_checkpoint(path)["rays"].device == torch.device("meta")
    assert checkpoint_file.load_checkpoint(path, device="cpu")["rays"].device == torch.device("cpu")


def test_a_map_written_on_another_device_resumes_here_and_one_written_here_continues_its_draws(tmp_path,
                                                                                                monkeypatch):
    """The mapper's and BA's random generators pickle as their states: restored on the device that wrote
    them they continue the same draws (deterministic resume); written on another (the state of a CUDA
    generator, which a CPU cannot build) they are rebuilt on the run's device, seeded from that state."""
    import taichi_remix.mapping.optimiser_state as optimiser_state
    from taichi_remix.checkpoint_file import packed, unpacked

    online, frames = mapped(tmp_path / "seq", ["mapping.warmup_iterations=1", "mapping.map_every=0"])
    same = unpacked(packed(online), tmp_path / "state.pt")
    for restored, original in ((same.mapper, online.mapper), (same.ba, online.ba)):
        draws = [torch.rand(4, generator=owner.generator) for owner in (restored, original)]
        assert torch.equal(*draws)
    monkeypatch.setattr(optimiser_state, "generator_state", lambda g: ("cuda", g.get_state()))
    moved, again = (unpacked(packed(online), tmp_path / "state.pt") for _ in range(2))
    monkeypatch.undo()
    for owner, twin in ((moved.mapper, again.mapper), (moved.ba, again.ba)):
        assert owner.generator.device == torch.device("cpu")
        assert torch.equal(torch.rand(4, generator=owner.generator), torch.rand(4, generator=twin.generator))
    assert np.isfinite(moved.mapper.step((frames[-1], frames[-1].gt_pose))["total"])
    assert np.isfinite(moved.ba.step()["total"])


def test_the_map_keeps_the_most_gpu_memory_seen_after_a_step(tmp_path, monkeypatch):
    """On a GPU the map samples the card's used memory after every mapping and BA step and keeps the most
    (``metrics.json``'s ``run.peak_gpu_mib``); on the CPU there is nothing to sample."""
    import taichi_remix.mapping.online as online_module

    online, _ = mapped(tmp_path / "seq", ["mapping.warmup_iterations=1", "mapping.map_every=0",
                                          "mapping.final_iterations=3", "mapping.final_min_iterations=1"])
    assert online.gpu_peak_bytes is None
    readings = iter([3 << 20, 9 << 20, 5 << 20])
    monkeypatch.setattr(online_module, "gpu_memory_used", lambda: next(readings))
    online.background_step()
    online.background_step()
    online.finish()  # one step: 3 less the 2 background steps
    assert online.gpu_peak_bytes == 9 << 20
