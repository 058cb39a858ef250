"""Where a run's time goes: named wall-clock sections, summed over the run (``fuse --profile``).

Sections nest by thread: a ``section("score")`` entered inside ``section("tracking")`` is
``tracking/score``, and the hash-grid lookup is ``mapping/forward/hash grid`` in a mapping step and
``ba/forward/hash grid`` in a BA step. The code times its stages with :func:`section` (a
``perf_counter`` pair, always on: a few microseconds against stages of milliseconds); :meth:`Profile.table` prints each section's total, calls and milliseconds per call
and per frame, its share of its parent, and for every parent an ``(other)`` row: the time of the
parent outside its timed parts (the tracker's update rule, the mapper's MLPs and losses, Python).
Sections of the frontend and of the mapping worker run at the same time, so their totals may add up to
more than the run's wall time.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator


class Profile:
    """Total seconds and calls per section name, from any thread."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._lock = threading.Lock()
        self._local = threading.local()

    def add(self, name: str, seconds: float, calls: int = 1) -> None:
        """Count ``calls`` more calls of section ``name`` taking ``seconds`` in all."""
        with self._lock:
            self.seconds[name] = self.seconds.get(name, 0.0) + seconds
            self.calls[name] = self.calls.get(name, 0) + calls

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        """Time a block as ``name`` inside the sections this thread is in."""
        stack = self._local.__dict__.setdefault("stack", [])
        stack.append(name)
        path = "/".join(stack)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(path, time.perf_counter() - t0)
            stack.pop()

    def reset(self) -> None:
        with self._lock:
            self.seconds.clear()
            self.calls.clear()

    def rows(self) -> list[tuple[str, int, float]]:
        """(name, calls, seconds) of every section and of every parent's ``(other)``, parents first."""
        with self._lock:
            seconds, calls = dict(self.seconds), dict(self.calls)
        rows = []
        for name in sorted(seconds, key=lambda n: n.split("/")):
            rows.append((name, calls[name], seconds[name]))
            children = [n for n in seconds if n.rpartition("/")[0] == name]
            if children:
                rest = seconds[name] - sum(seconds[c] for c in children)
                rows.append((f"{name}/(other)", calls[name], max(rest, 0.0)))
        rows.sort(key=lambda r: [p if p != "(other)" else "\uffff" for p in r[0].split("/")])
        return rows

    def table(self, frames: int) -> str:
        """The profile as an aligned text table; ``frames`` divides the totals into ms per frame."""
        rows = self.rows()
        totals = dict((name, s) for name, _, s in rows)
        width = max([len("section")] + [len(n) + 2 * n.count("/") - len(n.rpartition("/")[0]) for n, _, _ in rows])
        lines = [f"{'section':{width}s} {'calls':>7s} {'total s':>8s} {'ms/call':>8s} {'ms/frame':>9s} {'share':>6s}"]
        for name, calls, s in rows:
            parent, _, leaf = name.rpartition("/")
            label = "  " * name.count("/") + leaf
            share = f"{100 * s / totals[parent]:5.0f}%" if parent in totals and totals[parent] > 0 else ""
            lines.append(f"{label:{width}s} {calls:7d} {s:8.2f} {1e3 * s / max(calls, 1):8.1f} "
                         f"{1e3 * s / max(frames, 1):9.1f} {share:>6s}")
        return "\n".join(lines)

    def csv(self) -> str:
        """section,calls,total_s,ms_per_call rows (the ``(other)`` rows included)."""
        lines = ["section,calls,total_s,ms_per_call"]
        lines += [f"{name},{calls},{s:.4f},{1e3 * s / max(calls, 1):.3f}" for name, calls, s in self.rows()]
        return "\n".join(lines) + "\n"


PROFILE = Profile()
"""The process's profile (a run resets it when it starts)."""


def section(name: str) -> contextlib.AbstractContextManager[None]:
    """Time a block as section ``name`` of :data:`PROFILE` (inside this thread's open sections)."""
    return PROFILE.section(name)
