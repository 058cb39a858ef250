"""A volume's Taichi fields (:class:`VolumeStorage`), which outlive it, so that a process can create and
free any number of volumes.

Taichi 1.7.4 on the CPU cannot give sparse fields back: a process holds about 16 pointer SNodes in all
(:mod:`.layout`), and destroying a ``FieldsBuilder`` tree with pointer levels corrupted the heap within
10-30 create-and-destroy cycles (measured here: a glibc malloc assertion or a segfault). A process used
to die on its fourth :class:`~taichi_remix.Reconstruction`. So a volume takes its fields through
:func:`reuse`: when the volume is garbage-collected they return to a pool, keyed by their layout, and
the next volume of that layout takes them (and clears them: :meth:`SparseVolume.clear`). The fields of
every layout a process has used stay allocated, as they would in a process that kept its volumes.
"""

from __future__ import annotations

import gc
import threading
import weakref
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import TypeVar

import taichi as ti

from .code_pool import CodePool
from .layout import VolumeFields, allocate_fields

T = TypeVar("T")


@dataclass(frozen=True)
class VolumeStorage:
    """Every Taichi field of one :class:`~.sparse.SparseVolume`, allocated and reused together."""

    fields: VolumeFields
    """The blocks (:func:`~.layout.allocate_fields`)."""
    code_pool: CodePool | None
    """The nearest codes of a small ring (a moving window), found through a block table."""
    window_lo: ti.Field
    window_size: ti.Field
    touched: ti.Field
    """The blocks the last frame touched."""
    n_touched: ti.Field
    n_new: ti.Field
    listed: ti.Field
    """Every allocated block's world coordinate, in no order (kernels over all blocks loop over it)."""
    n_listed: ti.Field

    @classmethod
    def allocate(cls, ring_blocks: int, with_color: bool, nearest_codes: bool, code_pool_capacity: int,
                 max_touched: int, max_blocks: int) -> "VolumeStorage":
        """New fields for at most ``max_blocks`` blocks; the nearest codes go to a :class:`CodePool` of that
        capacity when ``code_pool_capacity`` is not 0."""
        pooled = nearest_codes and code_pool_capacity > 0
        return cls(allocate_fields(ring_blocks, with_color, nearest_codes and not pooled),
                   CodePool(ring_blocks, code_pool_capacity) if pooled else None,
                   ti.Vector.field(3, ti.i32, shape=()), ti.Vector.field(3, ti.i32, shape=()),
                   ti.Vector.field(3, ti.i32, shape=max_touched), ti.field(ti.i32, shape=()),
                   ti.field(ti.i32, shape=()), ti.Vector.field(3, ti.i32, shape=max_blocks), ti.field(ti.i32, shape=()))

_FREE: dict[Hashable, list] = {}
_LOCK = threading.Lock()


def _give_back(key: Hashable, fields: object) -> None:
    with _LOCK:
        _FREE.setdefault(key, []).append(fields)


def _take(key: Hashable) -> object | None:
    with _LOCK:
        free = _FREE.get(key)
        return free.pop() if free else None


def reuse(owner: object, key: Hashable, make: Callable[[], T]) -> tuple[T, bool]:
    """Fields of layout ``key`` for ``owner``: those a collected owner left (True: they hold its data until
    cleared), else ``make()`` (False). They return to the pool when ``owner`` is garbage-collected.

    A dropped volume that ran a kernel outlives its last reference (Taichi's kernel compilation leaves
    its arguments in reference cycles: measured here, freed only by ``gc.collect()``), so before making
    new fields this collects the garbage: a volume waiting for the cycle collector would otherwise make
    each next one allocate (a test module's fixtures died of it on the tenth volume)."""
    fields = _take(key)
    if fields is None:
        gc.collect()
        fields = _take(key)
    reused = fields is not None
    if fields is None:
        fields = make()
    weakref.finalize(owner, _give_back, key, fields)
    return fields, reused

