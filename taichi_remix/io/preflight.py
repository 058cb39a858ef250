"""Checks on the first frames of a sequence before a run starts, so that bad files fail at open time."""

from __future__ import annotations

import numpy as np

from ..errors import warn
from .frame import Sequence

PROBE_FRAMES = 3
"""Frames read before a run: enough to catch a wrong format, cheap on any sequence."""

PLAUSIBLE_MEDIAN_DEPTH = (0.05, 20.0)
"""Median depth range in metres; outside it the depth scale is almost always wrong."""


def preflight(seq: Sequence, probe_frames: int = PROBE_FRAMES) -> None:
    """Load the first ``probe_frames`` frames of ``seq`` and check their depth scale.

    A missing, unreadable, 8-bit or mis-sized image among them raises here, before any work starts;
    the reader's one-line warnings (NaN/inf depth, a frame without depth) appear now rather than mid-run.
    A median depth outside :data:`PLAUSIBLE_MEDIAN_DEPTH` gets a one-line warning naming ``--depth-scale``.

    Raises:
        UserError: from loading a frame (naming its file and the problem).
    """
    depths = [seq[i].depth for i in range(min(probe_frames, len(seq)))]
    valid = np.concatenate([d[d > 0] for d in depths]) if depths else np.zeros(0)
    if not valid.size:
        return
    median = float(np.median(valid))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH
    if not lo <= median <= hi:
        warn(f"{seq.path}: median depth {median:.3g} m of the first {len(depths)} frames is implausible; is "
             f"the depth scale ({seq.depth_scale:g} units per metre) right? Set it with --depth-scale")
