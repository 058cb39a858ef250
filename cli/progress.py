"""Progress of long commands: a redrawn bar on a terminal, a line now and then in a log file, nothing with -q.

A bar redraws itself with carriage returns, which a log file or a CI log keeps as one endless line; when
stderr is not a terminal, :class:`ProgressLines` logs ``progress: fuse 120/300 frames, 4.1 frames/s, ...``
at most every :data:`LINE_EVERY_S` seconds (``$TAICHI_REMIX_PROGRESS_SECONDS``), and once at the end.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

from taichi_remix.errors import LOG, UserError, messages_through

LINE_EVERY_S = 10.0
"""Seconds between progress lines in a log file (``$TAICHI_REMIX_PROGRESS_SECONDS`` overrides it)."""


def line_every_s() -> float:
    """Seconds between progress lines: ``$TAICHI_REMIX_PROGRESS_SECONDS``, else :data:`LINE_EVERY_S`."""
    raw = os.environ.get("TAICHI_REMIX_PROGRESS_SECONDS")
    try:
        return max(0.0, float(raw)) if raw else LINE_EVERY_S
    except ValueError:
        raise UserError(f"TAICHI_REMIX_PROGRESS_SECONDS must be a number of seconds, got '{raw}'") from None


class ProgressLines:
    """The part of tqdm's interface the commands use, as occasional log lines instead of a redrawn bar."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0, every_s: float | None = None):
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.every_s = line_every_s() if every_s is None else every_s
        self.postfix = ""
        self._start_n, self._t0 = initial, time.perf_counter()
        self._last = self._t0
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self._last >= self.every_s:
            self.show_now()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:  # noqa: ARG002 - tqdm's signature
        self.postfix = text

    def show_now(self) -> None:
        """A line now, whatever the time since the last one."""
        self._last = time.perf_counter()
        self._line(self._last)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._line(time.perf_counter())

    def _line(self, now: float) -> None:
        rate = (self.n - self._start_n) / max(now - self._t0, 1e-9)
        extra = f", {self.postfix}" if self.postfix else ""
        LOG.info("%s", f"{self.desc} {self.n}/{self.total} {self.unit}s, {rate:.2f} {self.unit}s/s{extra}",
                 extra={"label": "progress"})

    def __enter__(self) -> ProgressLines:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Silent(ProgressLines):
    def _line(self, now: float) -> None:
        pass


def progress(total: int, desc: str, unit: str, initial: int = 0, redraw_s: float = 0.0):
    """A progress display of ``total`` ``unit``s: tqdm on a terminal (redrawn at most every ``redraw_s``),
    :class:`ProgressLines` in a file, silent when notices are off (``-q``)."""
    if not LOG.isEnabledFor(logging.INFO):
        return _Silent(total, desc, unit, initial)
    if not sys.stderr.isatty():
        return ProgressLines(total, desc, unit, initial)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, file=sys.stderr, leave=False,
                mininterval=redraw_s)


def show_now(bar) -> None:
    """Write a progress line now (news a log should not wait for, e.g. tracking lost); a bar shows it anyway."""
    if isinstance(bar, ProgressLines):
        bar.show_now()


@contextlib.contextmanager
def messages_above(bar) -> Iterator[None]:
    """Warnings and notices print above a tqdm bar instead of into it (log lines need nothing)."""
    if isinstance(bar, ProgressLines):
        yield
        return
    from tqdm import tqdm

    with messages_through(lambda line: tqdm.write(line, file=sys.stderr)):
        yield
