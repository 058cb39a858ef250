"""The run folder a user gets: config.yaml, meshes, trajectories, timings (each file written atomically)."""

import datetime
from pathlib import Path

from .errors import UserError


def make_run_dir(out: Path | None, runs_root: Path = Path("runs")) -> Path:
    """Create the run folder: ``out``, or a new timestamped folder under ``runs_root``.

    Raises:
        UserError: ``out`` is a file or cannot be created.
    """
    if out is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = runs_root / stamp
        n = 1
        while out.exists():
            n += 1
            out = runs_root / f"{stamp}-{n}"
    if out.exists() and not out.is_dir():
        raise UserError("output path exists and is not a folder", path=out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder ({e.strerror})", path=out) from None
    return out
