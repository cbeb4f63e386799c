"""Shared test configuration.

The ``_no_leaks`` fixture (autouse) fails a test that leaves behind an open file descriptor
(pty, socket, pipe, file), a running thread or a python-can ``virtual`` channel, as
python-can's own ``test/conftest.py`` does for virtual channels (STYLE item 10). A test
that deliberately keeps something across tests must say so with
``@pytest.mark.allow_leaks``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator

import pytest

try:
    from hypothesis import HealthCheck, settings

    settings.register_profile(
        "stickslip",
        max_examples=60,
        deadline=None,
        database=None,  # no .hypothesis directory, no files left open between tests
        derandomize=True,  # the same examples on every run and machine: seeded, like every lock-step test
        suppress_health_check=[HealthCheck.too_slow],
    )
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "stickslip"))
except ImportError:  # pragma: no cover - hypothesis is a test dependency
    pass


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "allow_leaks: the test may leave fds/threads/CAN channels open")


def _open_fds() -> set[int]:
    try:
        names = os.listdir("/proc/self/fd")
    except FileNotFoundError:  # not Linux: nothing to compare
        return set()
    fds = set()
    for name in names:
        fd = int(name)
        try:
            os.fstat(fd)
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue  # the descriptor listdir itself used
        if "/mpl-data/fonts/" in target:
            continue  # matplotlib keeps its font files open in a process-wide cache, by design
        fds.add(fd)
    return fds


def _describe_fd(fd: int) -> str:
    try:
        return f"{fd} -> {os.readlink(f'/proc/self/fd/{fd}')}"
    except OSError:
        return str(fd)


def _virtual_channels() -> set[object]:
    try:
        from can.interfaces import virtual
    except ImportError:  # pragma: no cover
        return set()
    with virtual.channels_lock:
        return set(virtual.channels)


@pytest.fixture(autouse=True)
def _no_leaks(request: pytest.FixtureRequest) -> Iterator[None]:
    if request.node.get_closest_marker("allow_leaks"):
        yield
        return
    fds = _open_fds()
    threads = set(threading.enumerate())
    channels = _virtual_channels()
    yield
    # give closing threads (pty forwarders, servers) a moment to finish
    deadline = time.monotonic() + 2.0
    while True:
        new_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        new_fds = _open_fds() - fds
        new_channels = _virtual_channels() - channels
        if not (new_threads or new_fds or new_channels) or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    problems = []
    if new_fds:
        problems.append("file descriptors: " + ", ".join(_describe_fd(fd) for fd in sorted(new_fds)))
    if new_threads:
        problems.append("threads: " + ", ".join(t.name for t in new_threads))
    if new_channels:
        problems.append("python-can virtual channels: " + ", ".join(map(str, new_channels)))
    if problems:
        pytest.fail("test leaked " + "; ".join(problems), pytrace=False)
