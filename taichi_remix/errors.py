"""The one exception type for mistakes a user can fix; the CLI prints it as one line, exit code 2."""

from __future__ import annotations

import sys
from os import PathLike


class UserError(Exception):
    """A problem with the user's input (a file, a flag, a config value), not a bug.

    The message names the file or setting and the problem, e.g.
    ``UserError("depth/0001.png: not a readable image", path=...)``.
    """

    def __init__(self, message: str, path: str | PathLike | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


def warn(message: str) -> None:
    """Print a one-line warning on stderr (a documented recovery, not an error)."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


def notice(message: str) -> None:
    """Print a one-line notice on stderr (information the user should see once)."""
    print(f"notice: {message}", file=sys.stderr, flush=True)
