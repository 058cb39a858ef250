"""Reading whitespace-separated number files (poses, matrices, calibrations) with line-level errors."""

from __future__ import annotations

from pathlib import Path

from ..errors import UserError


def read_number_rows(path: Path, width: int | None = None) -> list[tuple[int, list[float]]]:
    """(line number, numbers) of every non-empty line not starting with '#' (commas count as spaces).

    Args:
        path: the file.
        width: numbers every row must have, or None for any.

    Raises:
        UserError: the file is missing, or a line holds something other than ``width`` numbers.
    """
    if not path.is_file():
        raise UserError("file not found", path=path)
    rows = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(x) for x in line.replace(",", " ").split()]
        except ValueError:
            raise UserError(f"line {lineno}: not a row of numbers: {line[:60]!r}", path=path) from None
        if width is not None and len(values) != width:
            raise UserError(f"line {lineno}: expected {width} numbers, got {len(values)}", path=path)
        rows.append((lineno, values))
    return rows
