"""Taichi fields that outlive their volume, so that a process can create and free any number of volumes.

Taichi 1.7.4 on the CPU cannot give sparse fields back: a process holds about 16 pointer SNodes in all
(:mod:`.layout`), and destroying a ``FieldsBuilder`` tree with pointer levels corrupted the heap within
10-30 create-and-destroy cycles (measured here: a glibc malloc assertion or a segfault). A process used
to die on its fourth :class:`~taichi_remix.Reconstruction`. So a volume takes its fields through
:func:`reuse`: when the volume is garbage-collected they return to a pool, keyed by their layout, and
the next volume of that layout takes them (and clears them: :meth:`SparseVolume.clear`). The fields of
every layout a process has used stay allocated, as they would in a process that kept its volumes.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Hashable
from typing import TypeVar

T = TypeVar("T")

_FREE: dict[Hashable, list] = {}
_LOCK = threading.Lock()


def _give_back(key: Hashable, fields: object) -> None:
    with _LOCK:
        _FREE.setdefault(key, []).append(fields)


def reuse(owner: object, key: Hashable, make: Callable[[], T]) -> tuple[T, bool]:
    """Fields of layout ``key`` for ``owner``: those a collected owner left (True: they hold its data until
    cleared), else ``make()`` (False). They return to the pool when ``owner`` is garbage-collected."""
    with _LOCK:
        free = _FREE.get(key)
        fields = free.pop() if free else None
    reused = fields is not None
    if fields is None:
        fields = make()
    weakref.finalize(owner, _give_back, key, fields)
    return fields, reused


def pooled(key: Hashable) -> int:
    """Fields of layout ``key`` waiting in the pool (for tests)."""
    with _LOCK:
        return len(_FREE.get(key, ()))
