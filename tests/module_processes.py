"""Each test module runs in a forked child process of its own; a test marked ``own_process`` runs alone.

Why: Taichi 1.7.4 holds about 16 pointer SNodes per process and cannot re-initialise with other
settings, and Taichi's or torch's thread pools started in one process break the processes forked from
it. The parent (pytest itself) only collects and reports: it never starts Taichi or torch's threads, so
every child starts clean, while the tests of one module still share their module fixtures and the
kernels they compiled. A child sends each test's reports back through a pipe as it finishes them; a
child that dies (a segfault) fails the test it was running, and the module goes on in a new child.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import sys
from collections.abc import Iterator

import pytest
from _pytest.runner import runtestprotocol

_HEADER = struct.Struct("<Q")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "own_process: run this test alone in a fresh process")


def _batches(items: list[pytest.Item]) -> Iterator[list[pytest.Item]]:
    """Consecutive items of one module, each ``own_process`` item alone."""
    batch: list[pytest.Item] = []
    for item in items:
        alone = item.get_closest_marker("own_process") is not None
        if batch and (alone or batch[0].path != item.path or batch[0].get_closest_marker("own_process")):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def _send(fd: int, message: tuple) -> None:
    data = pickle.dumps(message)
    view = memoryview(_HEADER.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(stream, n: int) -> bytes | None:
    data = stream.read(n)
    return data if data is not None and len(data) == n else None


def _messages(fd: int) -> Iterator[tuple]:
    with os.fdopen(fd, "rb") as stream:
        while (header := _read_exact(stream, _HEADER.size)) is not None:
            body = _read_exact(stream, _HEADER.unpack(header)[0])
            if body is None:
                return
            yield pickle.loads(body)


def _run_child(items: list[pytest.Item], fd: int) -> None:
    """In the child: run ``items`` in order, sending ("start", index) and ("report", data) messages."""
    hook = items[0].config.hook
    for i, item in enumerate(items):
        _send(fd, ("start", i))
        nextitem = items[i + 1] if i + 1 < len(items) else None
        for report in runtestprotocol(item, nextitem=nextitem, log=False):
            _send(fd, ("report", hook.pytest_report_to_serializable(config=item.config, report=report)))
    os.close(fd)


def _crash_report(item: pytest.Item, status: int) -> pytest.TestReport:
    how = (f"signal {signal.Signals(os.WTERMSIG(status)).name}" if os.WIFSIGNALED(status)
           else f"exit status {os.WEXITSTATUS(status)}")
    return pytest.TestReport(item.nodeid, item.location, {k: 1 for k in item.keywords}, "failed",
                             f"the test's process died ({how}) while it ran", "call", [])


def _log_start(item: pytest.Item) -> None:
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)


def _log_finish(item: pytest.Item) -> None:
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)


def _run_batch(session: pytest.Session, items: list[pytest.Item]) -> None:
    """Run ``items`` in forked children, reporting as they go; a crash restarts after the crashed item."""
    hook = session.config.hook
    while items:
        read_fd, write_fd = os.pipe()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            os.close(read_fd)
            code = 0
            try:
                _run_child(items, write_fd)
            except BaseException:  # a report that cannot be sent: the parent fails the test in progress
                code = 1
            os._exit(code)
        os.close(write_fd)
        current, done = None, False
        for kind, value in _messages(read_fd):
            if kind == "start":
                if current is not None:
                    _log_finish(items[current])
                current, done = value, False
                _log_start(items[current])
            else:
                report = hook.pytest_report_from_serializable(config=session.config, data=value)
                items[current].ihook.pytest_runtest_logreport(report=report)
                done = report.when == "teardown"
            if session.shouldfail or session.shouldstop:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                return
        _, status = os.waitpid(pid, 0)
        if current is None:  # died before its first test
            current = 0
            _log_start(items[0])
        if not done:
            items[current].ihook.pytest_runtest_logreport(report=_crash_report(items[current], status))
        _log_finish(items[current])
        items = items[current + 1:]


@pytest.hookimpl(tryfirst=True)
def pytest_runtestloop(session: pytest.Session) -> bool | None:
    """Replace pytest's loop: every batch of :func:`_batches` in its own child process."""
    if session.config.option.collectonly or not session.items or not hasattr(os, "fork"):
        return None
    if session.testsfailed and not session.config.option.continue_on_collection_errors:
        raise session.Interrupted(f"{session.testsfailed} error{'s' if session.testsfailed != 1 else ''} "
                                  "during collection")
    session.config._tmp_path_factory.getbasetemp()  # one base folder for every child
    for batch in _batches(session.items):
        _run_batch(session, batch)
        if session.shouldfail:
            raise session.Failed(session.shouldfail)
        if session.shouldstop:
            raise session.Interrupted(session.shouldstop)
    return True
