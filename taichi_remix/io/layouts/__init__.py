"""One module per dataset layout, each with the same small interface (:class:`Reader`)."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from ..frame import Sequence
from . import generic, replica, scannet, threedmatch, tum
from ._common import Options


class Reader(Protocol):
    """What every layout module provides."""

    NAME: str
    NEEDS: str  # what a folder must hold, for "unknown layout" errors

    def detect(self, root: Path) -> bool:
        """Whether ``root`` has this layout's marker files (cheap: no parsing)."""

    def read(self, root: Path, options: Options) -> Sequence:
        """Open the sequence in ``root`` (pixels stay on disk)."""


READERS: dict[str, Reader] = {m.NAME: m for m in (tum, threedmatch, replica, scannet, generic)}

# Most specific markers first: ScanNet and every other layout can also have color/ and depth/ folders,
# so the generic reader is the fallback, and ScanNet (generic plus pose/ or intrinsic/) just before it.
DETECTION_ORDER: tuple[str, ...] = ("tum", "replica", "3dmatch", "scannet", "generic")

__all__ = ["DETECTION_ORDER", "READERS", "Options", "Reader"]
