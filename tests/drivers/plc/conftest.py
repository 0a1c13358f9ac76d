"""Fixtures for the PLC driver tests: fail a test that leaks threads, sockets or asyncio tasks."""

from __future__ import annotations

import asyncio
import gc
import os
import socket
import threading
import time
from collections.abc import AsyncIterator, Iterator

import pytest


def socket_fds() -> set[str]:
    """The inode names of this process's open sockets."""
    out: set[str] = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:"):
            out.add(target)
    return out


def free_port(host: str = "127.0.0.1") -> int:
    """A port nobody listens on right now (bound and released)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@pytest.fixture(autouse=True)
def no_leaked_threads_or_sockets() -> Iterator[None]:
    threads = set(threading.enumerate())
    sockets = socket_fds()
    yield
    deadline = time.monotonic() + 3.0
    while True:
        gc.collect()
        new_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        new_sockets = socket_fds() - sockets
        if not new_threads and not new_sockets:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not new_threads, f"test leaked threads: {new_threads}"
    assert not new_sockets, f"test leaked sockets: {new_sockets}"


@pytest.fixture(autouse=True)
async def no_leaked_tasks() -> AsyncIterator[None]:
    yield
    for _ in range(3):
        await asyncio.sleep(0)
    current = asyncio.current_task()
    pending = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    assert not pending, f"test left tasks pending: {pending}"
