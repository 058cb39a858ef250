"""A dropped volume's Taichi fields go to the next volume of its layout (taichi_remix/volume/storage.py)."""

import gc

import numpy as np
import pytest

from scenes import SMALL, colour_image, plane_depth

pytestmark = pytest.mark.usefixtures("taichi_backend")


def test_a_volume_dropped_in_a_reference_cycle_gives_its_fields_to_the_next_one():
    """Taichi keeps some kernel arguments in reference cycles, so a dropped volume waits for the cycle
    collector: new fields for each next volume killed a test module on its tenth (SIGSEGV in CI)."""
    from taichi_remix.volume.sparse import SparseVolume

    gc.disable()  # as when the collector has not run since the volume was dropped
    try:
        vol = SparseVolume(0.01, 0.03, 40.0, extent=(20.0, 20.0, 20.0), with_color=False)
        vol.integrate(plane_depth(SMALL, np.eye(4), [0, 0, 1], 1.0), colour_image(SMALL), SMALL, np.eye(4))
        assert vol.allocated > 0
        fields = vol.fields
        vol.itself = vol
        del vol
        again = SparseVolume(0.01, 0.03, 40.0, extent=(20.0, 20.0, 20.0), with_color=False)
    finally:
        gc.enable()
    assert again.fields is fields and again.allocated == 0  # the same fields, cleared
