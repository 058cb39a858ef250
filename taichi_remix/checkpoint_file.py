"""Reading a checkpoint file without running what it carries.

A checkpoint (``checkpoint/state.pt``) is a pickle of the run's objects. An ordinary unpickler calls
whatever callable the file names, so a ``state.pt`` someone sent could run any command on ``--resume``.
This module reads it with torch's restricted unpickler (``weights_only=True``), which builds only
tensors, plain containers and the types allowed here: :data:`CHECKPOINT_GLOBALS`, the classes a run's
state is made of (the engine's own, numpy arrays and random generators, torch modules and optimisers).
A file that names anything else is refused, before a byte of it is unpickled, with the names it holds.
Allowed types are rebuilt from their saved fields (``__setstate__``); none of them runs code of the
file's choosing.

A run that adds a type to its state must add it here: ``tests/test_resume.py`` writes and reads real
checkpoints, so a missing name fails there.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np
import torch

from .errors import UserError

CHECKPOINT_GLOBALS = frozenset({
    # numpy arrays and random generators
    "numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct", "numpy.dtype", "numpy.ndarray",
    "numpy.random._pcg64.PCG64", "numpy.random._pickle.__bit_generator_ctor",
    "numpy.random._pickle.__generator_ctor", "numpy.random.bit_generator.SeedSequence",
    "numpy.random.bit_generator.__pyx_unpickle_SeedSequence",
    # torch modules and generators (optimisers are kept as their state_dicts)
    "torch._C.Generator", "torch.nn.modules.activation.ELU", "torch.nn.modules.activation.ReLU",
    "torch.nn.modules.container.Sequential", "torch.nn.modules.linear.Linear",
    # the engine's state
    "taichi_remix.config.BAConfig", "taichi_remix.config.CoarseGridConfig", "taichi_remix.config.Config",
    "taichi_remix.config.MappingConfig", "taichi_remix.config.MovingVolumeConfig",
    "taichi_remix.config.ResidualConfig", "taichi_remix.config.SensorConfig", "taichi_remix.config.SystemConfig",
    "taichi_remix.config.TrackingConfig", "taichi_remix.fusion.FrameTiming", "taichi_remix.fusion.KnownPoseFusion",
    "taichi_remix.geometry.Intrinsics", "taichi_remix.mapping.ba.BundleAdjuster",
    "taichi_remix.mapping.field.MixedField", "taichi_remix.mapping.hash_kernel.taichi_hash_interp",
    "taichi_remix.mapping.keyframes.KeyframeDatabase", "taichi_remix.mapping.mapper.Mapper",
    "taichi_remix.mapping.online.OnlineMap", "taichi_remix.nn.decoder.ColorDecoder",
    "taichi_remix.nn.decoder.ResidualField", "taichi_remix.nn.decoder.SDFDecoder",
    "taichi_remix.nn.encoding.HashGrid", "taichi_remix.nn.encoding.OneBlob", "taichi_remix.nn.pose_mlp.FreePoses",
    "taichi_remix.nn.pose_mlp.PoseMLP",
    "taichi_remix.pipeline.ExplicitPipeline", "taichi_remix.pipeline.TrackedFrame",
    "taichi_remix.pose_source.PoseSource", "taichi_remix.pose_store.Keyframe", "taichi_remix.pose_store.PoseStore",
    "taichi_remix.slam.Reconstruction",
    "taichi_remix.tracking.photometric.PhotometricReference", "taichi_remix.tracking.points.PointFilter",
    "taichi_remix.tracking.tracker.Tracker", "taichi_remix.volume.coarse.CoarseGrid",
    "taichi_remix.volume.coarse._StoredFrame", "taichi_remix.volume.moving.MovingVolume",
    "taichi_remix.volume.blocks.BlockData", "taichi_remix.volume.sparse.SparseVolume",
})
"""Module-qualified names of every type (and the one function, the hash grid's lookup) a checkpoint may name."""

EARLIER_FORMAT_GLOBALS = frozenset({"builtins.dict", "collections.deque", "collections.defaultdict",
                                    "torch.optim.adam.Adam"})
"""What checkpoints of format 4 and before held (optimisers as objects, deques) and later ones do not."""


_NUMPY_DTYPES = [getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType")]


def _resolve(name: str):
    module, _, attr = name.rpartition(".")
    return getattr(importlib.import_module(module), attr)


def load_checkpoint(path: str | os.PathLike):
    """The object saved in the checkpoint at ``path`` (by ``torch.save``), read by the restricted unpickler.

    Raises:
        UserError: the file names a type or function outside :data:`CHECKPOINT_GLOBALS` (it is not read),
            or is a checkpoint of an earlier format.
        Exception: what ``torch.load`` raises for a damaged file.
    """
    path = Path(path)
    names = set(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    foreign = sorted(names - CHECKPOINT_GLOBALS)
    if foreign and set(foreign) <= EARLIER_FORMAT_GLOBALS:
        raise UserError("a checkpoint of an earlier taichi-remix: a run continues with the version that started "
                        "it", path=path)
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise UserError(f"not a taichi-remix checkpoint: it would call {shown}, which no checkpoint holds; "
                        "it was not loaded", path=path)
    allowed = []
    for name in sorted(names):
        try:
            allowed.append(_resolve(name))
        except (ImportError, AttributeError):  # a spelling this numpy lacks (numpy.core / numpy._core)
            continue
    allowed += _NUMPY_DTYPES  # an array's dtype is rebuilt as an instance of its numpy.dtypes class
    with torch.serialization.safe_globals(allowed):
        return torch.load(path, weights_only=True)
