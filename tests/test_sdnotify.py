"""sd_notify datagrams arrive on a real AF_UNIX socket; nothing is sent without NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from cellctl.sdnotify import SdNotifier


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


def test_ready_status_stopping_arrive(notify_socket: tuple[socket.socket, str]) -> None:
    sock, path = notify_socket
    n = SdNotifier(path)
    assert n.ready("running")
    assert sock.recv(4096).decode().split("\n") == ["READY=1", "STATUS=running", f"MAINPID={os.getpid()}"]
    assert n.status("layer 3")
    assert sock.recv(4096) == b"STATUS=layer 3"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1\nSTATUS=stopping"
    n.close()


def test_abstract_namespace_socket() -> None:
    name = f"cellctl-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = SdNotifier("@" + name)
        assert n.ready()
        assert sock.recv(4096).startswith(b"READY=1")
        n.close()
    finally:
        sock.close()


def test_watchdog_only_on_progress(notify_socket: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch) -> None:
    sock, path = notify_socket
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = SdNotifier(path)
    assert n.watchdog_interval_s == 1.0
    assert not n.watchdog(progressed=False, now_s=100.0)
    assert n.watchdog(progressed=True, now_s=100.0)
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert not n.watchdog(progressed=True, now_s=100.5)  # too soon: half the watchdog period
    assert n.watchdog(progressed=True, now_s=101.1)
    assert sock.recv(4096) == b"WATCHDOG=1"
    n.close()


def test_watchdog_for_another_pid_is_ignored(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", "1")
    assert SdNotifier(str(tmp_path / "x")).watchdog_interval_s is None


def test_noop_without_notify_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SdNotifier()
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog(progressed=True)
