"""Shared fixtures: the real RGB-D fixtures in ../shared/data and a tiny synthetic sequence."""

from __future__ import annotations

import importlib
import os
import shutil
from pathlib import Path

import pytest

pytest_plugins = ["module_processes", "pytester"]  # each test module in a process of its own

# Taichi's import warns (a DeprecationWarning of its own, on stderr). A whole run imports it while collecting
# the modules that import it at their top, before any test; a module run alone would first import it inside
# a CLI test, whose captured stderr then holds the warning. Importing it here makes both runs alike (the
# import starts no thread: the forked test processes stay clean).
importlib.import_module("taichi")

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
    """Taichi without debug checks, for long end-to-end runs: debug mode
    makes kernels several times slower, and the unit tests already run every kernel with bounds checks."""
    from taichi_remix.backend import init_backend

    arch = os.environ.get("TAICHI_REMIX_TEST_ARCH", "cpu")
    return init_backend(arch, threads=int(os.environ.get("TAICHI_REMIX_TEST_THREADS", "2")), debug=False)


# ----- the CLI catalogue of mistakes (test_bad_input.py, test_run_faults.py; helpers in cli_catalogue.py)
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    """The catalogue's tiny synthetic sequence, written once per module."""
    from cli_catalogue import tiny_sequence

    return tiny_sequence(tmp_path_factory.mktemp("synth") / "seq")


@pytest.fixture
def seq(synthetic, tmp_path) -> Path:
    """A fresh copy of the catalogue's tiny synthetic TUM-layout sequence, to break."""
    return Path(shutil.copytree(synthetic, tmp_path / "seq"))


@pytest.fixture
def no_taichi(monkeypatch):
    """Fail the test if the command starts Taichi: these mistakes are found before any work starts."""
    def refuse(*args, **kwargs):
        raise AssertionError("the command started Taichi before reporting the mistake")

    monkeypatch.setattr("taichi_remix.backend.init_backend", refuse)
