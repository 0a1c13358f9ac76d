"""Shared fixtures: the leak check that servers on loopback and ptys leave nothing behind."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator

import pytest
from hypothesis import settings as hypothesis_settings

# CI (`.ci/run` sets HYPOTHESIS_PROFILE=ci) draws the property tests' examples from a fixed sequence, so a clean
# clone's verdict does not depend on the draw; every other run keeps drawing new ones (they found the edge cases
# now pinned with @example).
hypothesis_settings.register_profile("ci", derandomize=True, print_blob=True)
hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


def _tcp_inodes() -> set[str]:
    inodes: set[str] = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(name) as f:
                inodes.update(line.split()[9] for line in list(f)[1:])
        except OSError:
            pass
    return inodes


def _resources() -> set[tuple[str, str]]:
    tcp = _tcp_inodes()
    out: set[tuple[str, str]] = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith(("/dev/pts/", "/dev/ptmx")) or (target.startswith("socket:[") and target[8:-1] in tcp):
            out.add((fd, target))
    return out


@contextlib.contextmanager
def _no_new_threads_or_fds(grace_s: float = 5.0) -> Iterator[None]:
    threads = set(threading.enumerate())
    before = _resources()
    yield
    deadline = time.monotonic() + grace_s
    while True:
        leaked_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        leaked = _resources() - before
        if not (leaked_threads or leaked) or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not leaked_threads, f"leaked threads: {leaked_threads}"
    assert not leaked, f"leaked fds: {leaked}"


@pytest.fixture
def no_leaks() -> Iterator[None]:
    """Fail the test if it leaves threads, TCP sockets or ptys open."""
    with _no_new_threads_or_fds():
        yield


@pytest.fixture(scope="module")
def no_leaks_module() -> Iterator[None]:
    """The same check over a whole module (for modules whose tests share a server)."""
    with _no_new_threads_or_fds():
        yield
