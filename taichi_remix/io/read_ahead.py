"""Reading frames ahead of the one being processed, in a thread.

Decoding a 640x480 frame's two PNGs takes about 14 ms, which cv2 spends without the GIL: a thread that
reads the next frames while the current one is tracked takes that time off the loop (on 2 cores the
tracker's single-threaded NumPy stretches leave the other core to it).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_DONE = object()


def read_ahead(read: Callable[[int], T], indices: Iterable[int], ahead: int = 2) -> Iterator[Callable[[], T]]:
    """For each index in order, a function that returns ``read(index)`` or raises what that call raised;
    the calls run in a background thread at most ``ahead`` indices before the consumer. Closing the
    iterator stops the thread after its current call."""
    results: queue.Queue = queue.Queue(maxsize=max(1, ahead))
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                results.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        for i in indices:
            try:
                value, error = read(i), None
            except BaseException as e:  # noqa: BLE001 - handed to the consumer, which raises it
                value, error = None, e
            if not put((value, error)) or stop.is_set():
                return
        put(_DONE)

    thread = threading.Thread(target=produce, name="taichi-remix-reader", daemon=True)
    thread.start()
    try:
        while True:
            item = results.get()
            if item is _DONE:
                return
            value, error = item

            def result(value=value, error=error):
                if error is not None:
                    raise error
                return value

            yield result
    finally:
        stop.set()
        thread.join()
