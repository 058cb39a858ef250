"""Backend: one ti.init per process, arch from flag or environment, CPU fallback with a notice."""

import os
import subprocess
import sys
import tempfile
import textwrap

import pytest

from taichi_remix.backend import init_backend
from taichi_remix.errors import UserError


def run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (Taichi initialises once per process; kernels need a file)."""
    with tempfile.TemporaryDirectory() as folder:
        script = os.path.join(folder, "script.py")
        with open(script, "w") as f:
            f.write(textwrap.dedent(code))
        return subprocess.run([sys.executable, script], capture_output=True, text=True,
                              env={**os.environ, **env}, timeout=120)


def test_initialises_once_and_refuses_other_settings(tmp_path):
    proc = run_python("""
        from taichi_remix.backend import init_backend, current_backend
        assert current_backend() is None
        a = init_backend("cpu", threads=1)
        assert init_backend() is a and init_backend("cpu", threads=1) is a and init_backend("cpu") is a
        try:
            init_backend("cpu", threads=2)
        except RuntimeError as e:
            print("refused:", e)
        print(a.arch, a.threads, a.cache_dir)
    """, TAICHI_REMIX_CACHE=str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr
    assert "refused: Taichi is already initialised" in proc.stdout
    assert f"cpu 1 {tmp_path / 'cache'}" in proc.stdout
    assert (tmp_path / "cache").is_dir()


def test_arch_and_threads_from_environment_and_auto_fallback(tmp_path):
    proc = run_python("""
        from taichi_remix.backend import init_backend
        b = init_backend()
        print(b.requested, b.arch, b.threads)
    """, TAICHI_REMIX_ARCH="auto", TAICHI_REMIX_THREADS="1", TAICHI_REMIX_CACHE=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    requested, arch, threads = proc.stdout.split()[-3:]
    assert (requested, threads) == ("auto", "1")
    if arch == "cpu":  # no CUDA device here: the fallback must be announced in one line
        assert "notice: arch=auto: no CUDA device available, running on the CPU" in proc.stderr


def test_kernels_compile_and_run_after_init(tmp_path):
    proc = run_python("""
        import numpy as np, taichi as ti
        from taichi_remix.backend import init_backend
        init_backend("cpu", threads=1, debug=True)
        @ti.kernel
        def fill(a: ti.types.ndarray()):
            for i in a:
                a[i] = i * 2
        x = np.zeros(5, np.int32)
        fill(x)
        print(x.tolist())
    """, TAICHI_REMIX_CACHE=str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "[0, 2, 4, 6, 8]" in proc.stdout


@pytest.mark.parametrize("kwargs, env, words", [
    ({"arch": "tpu"}, {}, "unknown arch 'tpu'"),
    ({"threads": 0}, {}, "at least 1"),
    ({}, {"TAICHI_REMIX_THREADS": "many"}, "TAICHI_REMIX_THREADS must be a whole number"),
])
def test_bad_settings_are_user_errors_before_taichi_starts(monkeypatch, kwargs, env, words):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(UserError, match=words):
        init_backend(**kwargs)


def test_the_taichi_lock_is_handed_to_a_waiting_thread_at_a_safe_point_only():
    import threading

    from taichi_remix.backend import TaichiLock

    lock, order = TaichiLock(), []
    waiting = threading.Event()

    def worker():
        waiting.set()
        with lock:
            order.append("worker")

    with lock:
        lock.handover()  # nobody waits: a no-op
        thread = threading.Thread(target=worker)
        thread.start()
        waiting.wait(5)
        while not lock._waiting:  # the worker is blocked on the lock
            threading.Event().wait(0.001)
        with lock:
            lock.handover(timeout=0.01)  # held twice (inside a nested section): not a safe point
        order.append("holder, nested")
        lock.handover(timeout=5)  # the worker takes it, runs, and gives it back
        order.append("holder, after the handover")
        assert lock._lock._is_owned() and lock._depth == 1
    thread.join(5)
    assert order == ["holder, nested", "worker", "holder, after the handover"]
