"""The one place that initialises Taichi: arch cpu / cuda / auto, CPU threads, offline kernel cache.

Everything that needs Taichi calls :func:`init_backend` first; nothing else calls ``ti.init``. The arch
and thread count come from the arguments, else the environment (``TAICHI_REMIX_ARCH``,
``TAICHI_REMIX_THREADS``), else ``auto`` and every core. Compiled kernels are cached on disk
(``TAICHI_REMIX_CACHE``, else ``$XDG_CACHE_HOME/taichi-remix/kernels``; in the :data:`CACHE_LAYOUT` folder
there), so later runs skip compilation.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import UserError, detail, notice

if TYPE_CHECKING:
    import torch

ARCHES = ("auto", "cpu", "cuda")


class TaichiLock:
    """A reentrant lock around Taichi work that two threads share, whose holder can hand it over at a
    safe point (:meth:`handover`).

    Taichi 1.7.4 is not thread-safe, and its kernel launches hold the GIL for the kernel's duration (a
    30 M-iteration kernel starves a Python thread beside it: 1.5 % of its rate), so the worker gains
    nothing from running Taichi beside the tracker; it overlaps with tracking in torch's GIL-free ops.
    The tracking thread holds the lock for a whole frame and hands it over between its search
    iterations and before fusion: a mapping step needs it about ten times (hash grid, coarse queries),
    and each of those waited for the end of a frame. On the 300-frame 640x480 room with the full preset
    (mapping beside tracking most of the run) that took the run from 1.27 to 1.36 and from 1.37 to 1.42
    frames/s in two alternating pairs (mapping steps beside tracking 364 -> 344 ms).
    """

    def __init__(self):
        self._lock = threading.RLock()
        self._owner: int | None = None
        """The holding thread's ident."""
        self._depth = 0
        """How many times the owner holds it (changed only by the owner)."""
        self._cond = threading.Condition()
        self._waiting = 0
        self._taken = 0
        """Acquisitions by threads that had to wait for it."""

    def __enter__(self) -> "TaichiLock":
        if not self._lock.acquire(blocking=False):
            with self._cond:
                self._waiting += 1
            self._lock.acquire()
            with self._cond:
                self._waiting -= 1
                self._taken += 1
                self._cond.notify_all()
        self._owner = threading.get_ident()
        self._depth += 1
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if not self._depth:
            self._owner = None
        self._lock.release()

    def handover(self, timeout: float = 0.05) -> None:
        """Called by a thread that holds the lock once, at a point where another thread's Taichi work may
        run: when a thread waits for the lock, let it take the lock (for at most ``timeout`` seconds of
        waiting for it to do so), then take it back."""
        with self._cond:
            if not self._waiting or self._owner != threading.get_ident() or self._depth != 1:
                return
            seen = self._taken
        self._depth, self._owner = 0, None
        self._lock.release()
        try:
            with self._cond:
                self._cond.wait_for(lambda: self._taken != seen, timeout)
        finally:
            self._lock.acquire()
            self._depth, self._owner = 1, threading.get_ident()


TAICHI_LOCK = TaichiLock()
"""Held around Taichi work when two threads share the runtime (tracking and the mapping worker)."""


@dataclass(frozen=True)
class Backend:
    """What :func:`init_backend` set up."""

    requested: str
    """The arch asked for: auto, cpu or cuda."""
    arch: str
    """The arch Taichi runs on: cpu or cuda."""
    threads: int
    """CPU threads Taichi and torch may use."""
    cache_dir: Path
    """Folder of the offline kernel cache."""
    debug: bool
    """Taichi debug mode (bounds checks; slow, for tests)."""


_backend: Backend | None = None

CACHE_LAYOUT = "dynamic-cpu-loops"
"""The subfolder of :func:`kernel_cache_dir` that holds the compiled kernels. Taichi's offline cache key
leaves out ``make_cpu_multithreading_loop``, so kernels compiled before :func:`init_backend` turned it off
(with their static split of every loop) would be read back unchanged; a new folder recompiles them."""


def kernel_cache_dir() -> Path:
    """The offline kernel cache folder (created on first use)."""
    if "TAICHI_REMIX_CACHE" in os.environ:
        return Path(os.environ["TAICHI_REMIX_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "taichi-remix" / "kernels"


def _requested_threads(threads: int | None) -> int:
    if threads is None:
        raw = os.environ.get("TAICHI_REMIX_THREADS")
        if raw is None:
            return os.cpu_count() or 1
        try:
            threads = int(raw)
        except ValueError:
            raise UserError(f"TAICHI_REMIX_THREADS must be a whole number, got '{raw}'") from None
    if threads < 1:
        raise UserError(f"thread count must be at least 1, got {threads}")
    return threads


def init_backend(arch: str | None = None, threads: int | None = None, debug: bool = False) -> Backend:
    """Initialise Taichi (and torch's CPU threads) once for this process.

    Args:
        arch: ``auto`` (CUDA when there is a device, else CPU with a notice), ``cpu`` or ``cuda``
            (falls back to CPU with a notice where there is no CUDA device). Default: ``$TAICHI_REMIX_ARCH``
            or ``auto``.
        threads: CPU threads. Default: ``$TAICHI_REMIX_THREADS`` or every core.
        debug: Taichi debug mode (out-of-bounds checks); tests use it.

    ``TAICHI_REMIX_KERNEL_PROFILER=1`` turns on Taichi's kernel profiler (``ti.profiler``; the benches'
    ``--kernels``), ``TAICHI_REMIX_OFFLINE_CACHE=0`` its kernel cache off.

    Returns:
        The backend in use. A later call returns it again when the arguments it gives (arch, threads,
        debug=True) agree with it.

    Raises:
        UserError: an unknown arch or a bad thread count.
        RuntimeError: Taichi was already initialised with other settings.
    """
    global _backend
    if _backend is not None:
        wanted_arch = arch.lower() if arch else None
        if ((wanted_arch is not None and wanted_arch not in (_backend.requested, _backend.arch))
                or (threads is not None and threads != _backend.threads) or (debug and not _backend.debug)):
            raise RuntimeError(f"Taichi is already initialised as {_backend}; it can be initialised once")
        return _backend
    requested = (arch or os.environ.get("TAICHI_REMIX_ARCH") or "auto").lower()
    if requested not in ARCHES:
        raise UserError(f"unknown arch '{requested}' (choose {', '.join(ARCHES)})")
    n_threads = _requested_threads(threads)

    import taichi as ti
    from taichi.lang import impl

    cache_dir = kernel_cache_dir() / CACHE_LAYOUT
    cache_dir.mkdir(parents=True, exist_ok=True)
    # make_cpu_multithreading_loop=False: Taichi's CPU pass of that name splits every parallel loop into one
    # contiguous chunk per thread of at least 512 iterations, so a loop of under 1024 ran on one thread (the
    # hash grid's backward, one iteration per level; the refinement's point chunks) and uneven work (particles
    # dropped early, rays) left a thread idle. Without it the thread pool hands out blocks as threads free up:
    # on the 640x480 Kinect room (100 frames, 2 threads, 3 alternating pairs) tracking took 103-136 against
    # 145-173 ms a frame and fusion 90-104 against 112-123 ms; a mapping step's table backward 24 against
    # 32 ms. Results do not depend on the split (the kernels sum over chunks of their own, not per thread):
    # the trajectories came out bit-identical.
    with contextlib.redirect_stdout(io.StringIO()) as said:  # ti.init prints "[Taichi] Starting on arch=..."
        ti.init(arch=ti.cpu if requested == "cpu" else ti.cuda, cpu_max_num_threads=n_threads, debug=debug,
                offline_cache=os.environ.get("TAICHI_REMIX_OFFLINE_CACHE", "1") != "0",
                offline_cache_file_path=str(cache_dir), log_level=ti.ERROR, default_fp=ti.f32, default_ip=ti.i32,
                kernel_profiler=os.environ.get("TAICHI_REMIX_KERNEL_PROFILER") == "1",
                make_cpu_multithreading_loop=False)
    detail(f"taichi {'.'.join(map(str, ti.__version__))}: {' '.join(said.getvalue().split())}")
    actual = "cuda" if impl.current_cfg().arch == ti.cuda else "cpu"
    if requested != actual:
        notice(f"arch={requested}: no CUDA device available, running on the CPU ({n_threads} threads)")
    import torch

    torch.set_num_threads(n_threads)
    _backend = Backend(requested, actual, n_threads, cache_dir, debug)
    return _backend


def current_backend() -> Backend | None:
    """The backend set up by :func:`init_backend`, or None before it ran."""
    return _backend


def device_summary(backend: Backend) -> str:
    """What a run's tensors and kernels run on, for ``taichi-remix backend``: the processor or GPU, its
    memory, and torch's device (the run's, :func:`torch_device`)."""
    import torch

    if backend.arch == "cuda":
        props = torch.cuda.get_device_properties(0)
        name, memory = props.name, props.total_memory
    else:
        name = platform.processor() or platform.machine()
        with contextlib.suppress(OSError):
            with open("/proc/cpuinfo") as f:
                name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), name)
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else 0
    return f"device {name}, {memory / 2**30:.1f} GiB; torch {torch.__version__} on {torch_device()}"


def gpu_memory_used() -> int | None:
    """Bytes in use on the run's GPU by every process on it (its total less its free memory), or None when
    the run's tensors are on the CPU. The caller's process must already use the GPU through torch (the
    query would otherwise create a CUDA context of its own)."""
    if torch_device().type != "cuda":
        return None
    import torch

    free, total = torch.cuda.mem_get_info()
    return total - free


def torch_device() -> torch.device:
    """The device of a run's torch tensors (keyframe rays, the residual network, the pose MLP, their
    optimisers): Taichi's, so that tensors cross to Taichi kernels as ndarrays without copies. CUDA where
    Taichi runs on CUDA, else (and before :func:`init_backend`) the CPU."""
    import torch

    return torch.device("cuda" if _backend is not None and _backend.arch == "cuda" else "cpu")
