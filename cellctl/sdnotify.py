"""systemd's notify protocol in a few lines of stdlib: READY, STATUS, WATCHDOG, STOPPING.

A no-op without NOTIFY_SOCKET (development, tests, `cellctl sim`). Watchdog pings go out only when the
caller says the control loop made progress: a blind timer would keep a hung daemon alive.
"""

from __future__ import annotations

import os
import socket
import time


class SdNotifier:
    """Sends datagrams to `$NOTIFY_SOCKET`; silently does nothing when it is unset."""

    def __init__(self, socket_path: str | None = None) -> None:
        path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._addr: str | None = None
        if path:
            # A leading '@' names a socket in the abstract namespace.
            self._addr = "\0" + path[1:] if path.startswith("@") else path
        self._sock: socket.socket | None = None
        self.watchdog_interval_s = self._watchdog_interval()
        self._last_ping = 0.0

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured."""
        return self._addr is not None

    @staticmethod
    def _watchdog_interval() -> float | None:
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec or (pid and pid != str(os.getpid())):
            return None
        try:
            return int(usec) / 2e6  # ping at half the timeout, as sd_watchdog_enabled(3) advises
        except ValueError:
            return None

    def notify(self, *fields: str) -> bool:
        """Send `KEY=value` fields in one datagram; False when disabled or the send failed."""
        if self._addr is None:
            return False
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
        except OSError:
            return False
        return True

    def ready(self, status: str = "ready") -> bool:
        """READY=1 with a status line and our PID."""
        return self.notify("READY=1", f"STATUS={status}", f"MAINPID={os.getpid()}")

    def status(self, text: str) -> bool:
        """STATUS=text (shown by `systemctl status`)."""
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        """STOPPING=1."""
        return self.notify("STOPPING=1", "STATUS=stopping")

    def watchdog(self, progressed: bool, now_s: float | None = None) -> bool:
        """WATCHDOG=1, at most every half watchdog period, and only if the loop `progressed`."""
        if not progressed or self.watchdog_interval_s is None:
            return False
        now = time.monotonic() if now_s is None else now_s
        if now - self._last_ping < self.watchdog_interval_s:
            return False
        self._last_ping = now
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
