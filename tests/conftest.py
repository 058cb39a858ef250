"""Shared fixtures: the real RGB-D fixtures in ../shared/data and a tiny synthetic sequence."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real fixtures (Replica office0, 3DMatch Kinect frames) beside the repository."""
    path = Path(os.environ.get("TAICHI_REMIX_SHARED_DATA", REPO.parent / "shared" / "data"))
    if not path.is_dir():
        pytest.skip(f"real fixtures not found at {path} (set TAICHI_REMIX_SHARED_DATA)")
    return path


@pytest.fixture(scope="session")
def taichi_backend():
    """Taichi initialised once for the test session: CPU in debug mode (bounds checks) unless
    ``TAICHI_REMIX_TEST_ARCH=cuda`` asks for the GPU."""
    from taichi_remix.backend import init_backend

    arch = os.environ.get("TAICHI_REMIX_TEST_ARCH", "cpu")
    return init_backend(arch, threads=int(os.environ.get("TAICHI_REMIX_TEST_THREADS", "2")), debug=arch == "cpu")


@pytest.fixture(scope="session")
def taichi_release_backend():
    """Taichi without debug checks, for long end-to-end runs in their own (forked) process: debug mode
    makes kernels several times slower, and the unit tests already run every kernel with bounds checks."""
    from taichi_remix.backend import init_backend

    arch = os.environ.get("TAICHI_REMIX_TEST_ARCH", "cpu")
    return init_backend(arch, threads=int(os.environ.get("TAICHI_REMIX_TEST_THREADS", "2")), debug=False)
