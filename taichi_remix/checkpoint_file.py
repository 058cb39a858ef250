"""Writing a checkpoint file, and reading one without running what it carries.

A checkpoint holds the run's frontend and its map apart, each as ``torch.save`` writes it (:func:`packed`),
so that the mapping process can write the file with the frontend's part it is sent and its own map
(:func:`save_checkpoint`): the map never crosses to the frontend's process.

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
import io
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .backend import torch_device
from .errors import UserError
from .io.atomic import atomic_path

SPACE_MARGIN = 1.2
"""A checkpoint is written only with this many times the previous one's size free on its disk."""

CHECKPOINT_GLOBALS = frozenset({
    # numpy arrays and random generators
    "numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct", "numpy.dtype", "numpy.ndarray",
    "numpy.random._pcg64.PCG64", "numpy.random._pickle.__bit_generator_ctor",
    "numpy.random._pickle.__generator_ctor", "numpy.random.bit_generator.SeedSequence",
    "numpy.random.bit_generator.__pyx_unpickle_SeedSequence",
    # torch modules (optimisers are kept as their state_dicts, generators as their states)
    "torch.nn.modules.activation.ELU", "torch.nn.modules.activation.ReLU",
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


def packed(obj: Any) -> torch.Tensor:
    """``obj`` as ``torch.save`` writes it, held in a uint8 tensor (which a checkpoint stores as its raw bytes;
    :func:`unpacked` reads it back)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return torch.frombuffer(buffer.getbuffer(), dtype=torch.uint8).clone()


def unpacked(data: torch.Tensor, path: str | os.PathLike) -> Any:
    """The object of :func:`packed`, read as :func:`load_checkpoint` reads a file (``path``: the file it
    came from, for messages)."""
    return load_checkpoint(path, io.BytesIO(data.numpy().tobytes()))


def save_checkpoint(path: Path, content: dict[str, Any]) -> Path:
    """Write ``content`` (plain values and :func:`packed` objects) to ``path`` atomically.

    Raises:
        UserError: less free space than the previous checkpoint took (checked first), or the write failed
            (one line; the previous checkpoint stays).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    previous = path.stat().st_size if path.is_file() else 0
    free = shutil.disk_usage(path.parent).free
    if free < SPACE_MARGIN * previous:
        raise UserError(f"{free / 2**20:.0f} MiB free, the last checkpoint took {previous / 2**20:.0f} MiB: "
                        "no room for the next one (the last one is kept)", path=path)
    try:
        with atomic_path(path) as tmp:
            torch.save(content, tmp)
    except RuntimeError as e:  # torch.save reports a failed write (a full disk) as RuntimeError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"could not write the checkpoint ({first}); the previous one is kept", path=path) from None
    return path


def load_checkpoint(path: str | os.PathLike, data: io.BytesIO | None = None,
                    device: str | torch.device | None = None):
    """The object saved in the checkpoint at ``path`` (by ``torch.save``; or in ``data``, read from it),
    read by the restricted unpickler, with its tensors on ``device`` (default the run's,
    :func:`~taichi_remix.backend.torch_device`: a run checkpointed on a GPU resumes on a CPU).

    Raises:
        UserError: the file names a type or function outside :data:`CHECKPOINT_GLOBALS` (it is not read),
            or is a checkpoint of an earlier format.
        Exception: what ``torch.load`` raises for a damaged file.
    """
    path = Path(path)
    source = data if data is not None else path
    names = set(torch.serialization.get_unsafe_globals_in_checkpoint(source))
    if data is not None:
        data.seek(0)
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
        return torch.load(source, weights_only=True,
                          map_location=torch_device() if device is None else device)
