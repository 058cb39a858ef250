"""The one exception type for mistakes a user can fix (the CLI prints it as one line, exit code 2), and the
engine's warnings and notices (``logging``, printed as one line each)."""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Callable, Iterator
from os import PathLike


class UserError(Exception):
    """A problem with the user's input (a file, a flag, a config value), not a bug.

    The message names the file or setting and the problem, e.g.
    ``UserError("depth/0001.png: not a readable image", path=...)``.
    """

    def __init__(self, message: str, path: str | PathLike | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class UnreadableFrame(UserError):
    """A frame whose images cannot be read, or do not fit the sequence (a run can skip it)."""


LOG = logging.getLogger("taichi_remix")
"""The engine's messages: warnings (a documented recovery) and notices (information to see once) as
``logging`` records of levels WARNING and INFO, debug detail at DEBUG. They print as lines on stderr
(:class:`LineHandler`) unless the application adds its own handler to this logger first."""

LABELS = {logging.DEBUG: "debug", logging.INFO: "notice", logging.WARNING: "warning", logging.ERROR: "error"}


def _print(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


_write: list[Callable[[str], None]] = [_print]


class LineHandler(logging.Handler):
    """Writes each record as one line, ``warning: ...`` or ``notice: ...`` (a record's ``label`` attribute
    names other kinds: ``progress``), to stderr (or through the writer of :func:`messages_through`)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            label = getattr(record, "label", None) or LABELS.get(record.levelno, record.levelname.lower())
            _write[-1](f"{label}: {record.getMessage()}")
        except Exception:  # noqa: BLE001 - logging's contract: a failed emit is reported, never raised
            self.handleError(record)


def show_messages(level: int = logging.INFO) -> None:
    """Print the engine's messages from ``level`` up as lines on stderr (the CLI's ``-q``: WARNING, ``-v``:
    DEBUG), instead of leaving them to the application's logging configuration."""
    LOG.handlers = [h for h in LOG.handlers if not isinstance(h, LineHandler)]
    LOG.addHandler(LineHandler())
    LOG.setLevel(level)
    LOG.propagate = False


def _log(level: int, message: str) -> None:
    if not LOG.handlers:  # unless the application gave the logger a handler, the lines go to stderr
        show_messages()
    LOG.log(level, message)


@contextlib.contextmanager
def messages_through(write: Callable[[str], None]) -> Iterator[None]:
    """Send the lines of :class:`LineHandler` through ``write`` while active (a progress bar's writer, which
    moves the bar below the line instead of appending the line to the bar)."""
    _write.append(write)
    try:
        yield
    finally:
        _write.remove(write)


def warn(message: str) -> None:
    """Log a one-line warning (a documented recovery, not an error)."""
    _log(logging.WARNING, message)


def notice(message: str) -> None:
    """Log a one-line notice (information the user should see once)."""
    _log(logging.INFO, message)


def detail(message: str) -> None:
    """Log a line of detail at DEBUG level (shown by the CLI's ``-v``)."""
    _log(logging.DEBUG, message)
