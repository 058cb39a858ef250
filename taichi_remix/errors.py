"""The one exception type for mistakes a user can fix; the CLI prints it as one line, exit code 2."""

from __future__ import annotations

import contextlib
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


def _print(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


_write: list[Callable[[str], None]] = [_print]


@contextlib.contextmanager
def messages_through(write: Callable[[str], None]) -> Iterator[None]:
    """Send warnings and notices through ``write`` while active (a progress bar's writer, which moves the
    bar below the line instead of appending the line to the bar)."""
    _write.append(write)
    try:
        yield
    finally:
        _write.remove(write)


def warn(message: str) -> None:
    """Print a one-line warning on stderr (a documented recovery, not an error)."""
    _write[-1](f"warning: {message}")


def notice(message: str) -> None:
    """Print a one-line notice on stderr (information the user should see once)."""
    _write[-1](f"notice: {message}")
