"""HALT and SAFETY_OK on their own short poll, in their own thread, with their own Modbus TCP connection.

The main poll (`ModbusCellPlc`) runs on the daemon's event loop: a HALT it reads waits for the loop to get
round to the poll task, then for the task that sends the stop, and under load (a state handler computing on
the loop, worker threads holding the GIL) that wait made the tail of the halt latency (p99 69 ms, issue 9).
This watcher reads only the PLC -> cell command and status words every `period_s` (2 ms by default) with a
blocking socket in a thread, and calls `on_trip` from that thread the moment HALT rises or SAFETY_OK falls:
the caller sends the robot stop right there, with no event-loop hop.

It holds no policy and raises nothing to the caller: link faults, stale heartbeats and invalid registers stay
the main poll's business (it reports them as faults); the watcher just reconnects. The PLC must accept one more
Modbus TCP connection (an S7-1200 needs one more MB_SERVER instance; see docs/plc.md).
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import threading
import time
from collections.abc import Callable

from .registers import PlcCommand, PlcStatus, RegisterMap

TripCallback = Callable[[str, dict[str, int]], None]
"""Called from the watcher thread with "halt" or "safety_lost" and the poll's timing (monotonic ns: `request`
sent, `reply` received, `previous_request`; `kernel_wait`: ns the reply sat in the socket buffer before the thread
read it, -1 if unknown); must be quick and thread-safe."""

_FC_READ_HOLDING = 3
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux
_TIMESPEC = struct.Struct("@qq")


class HaltWatch:
    """A thread polling the PLC's command and status registers for HALT and SAFETY_OK.

    Args:
        host, port, unit_id: the PLC, as for `ModbusCellPlc`.
        registers: register map (the command and status addresses are read in one request).
        on_trip: called (from the thread) when HALT rises or SAFETY_OK falls, and once at start if either
            already holds.
        period_s: poll period.
        timeout_s: connect and reply timeout; a failed link is retried after `period_s * 50` (at least 0.1 s).
        nice: the thread's own nice value (Linux: per thread), e.g. -10 so that a loaded CPU runs it first; needs
            CAP_SYS_NICE or RLIMIT_NICE (systemd `LimitNICE=`), else it stays as it is (`nice_applied` False).

    Raises:
        ValueError: non-positive period or timeout.
    """

    def __init__(
        self,
        host: str,
        port: int,
        unit_id: int,
        registers: RegisterMap,
        on_trip: TripCallback,
        *,
        period_s: float = 0.002,
        timeout_s: float = 0.25,
        nice: int | None = None,
    ) -> None:
        if not period_s > 0 or not timeout_s > 0:
            raise ValueError(f"period_s and timeout_s must be > 0, got {period_s}, {timeout_s}")
        self.host, self.port, self.unit_id = host, port, unit_id
        self.on_trip = on_trip
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.nice = nice
        self.nice_applied = False
        lo = min(registers.command, registers.plc_status)
        self._start_addr = lo
        self._count = abs(registers.command - registers.plc_status) + 1
        self._cmd_index = registers.command - lo
        self._status_index = registers.plc_status - lo
        self._tid = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.polls = 0
        self.trips = 0
        self.link_errors = 0
        self.callback_errors = 0
        self.kernel_wait_ns = -1  # the last reply's time in the socket buffer before the thread read it

    def start(self) -> None:
        """Start the thread (it connects by itself)."""
        if self._thread is not None:
            raise RuntimeError("HaltWatch already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"plc-halt-watch {self.host}:{self.port}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close its connection. Idempotent."""
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(timeout=2.0)
        self._close()

    # --- the thread -----------------------------------------------------------------------------------------

    def _close(self) -> None:
        s, self._sock = self._sock, None
        if s is not None:
            with contextlib.suppress(OSError):
                s.close()

    def _connect(self) -> socket.socket:
        s = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(self.timeout_s)
        with contextlib.suppress(OSError, AttributeError):  # kernel receive stamps: diagnostics only
            s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self._sock = s
        return s

    def _read(self, s: socket.socket) -> tuple[int, int]:
        self._tid = (self._tid + 1) & 0xFFFF
        s.sendall(
            struct.pack(">HHHBBHH", self._tid, 0, 6, self.unit_id, _FC_READ_HOLDING, self._start_addr, self._count)
        )
        head = self._recv_first(s, 7)
        tid, proto, length, _unit = struct.unpack(">HHHB", head)
        body = self._recv(s, length - 1)
        if proto != 0 or tid != self._tid or length < 2:
            raise OSError(f"bad Modbus reply header (tid {tid}, protocol {proto}, length {length})")
        if body[0] != _FC_READ_HOLDING or body[1] != 2 * self._count:
            raise OSError(f"Modbus exception or short reply: {body[:3].hex()}")
        words = struct.unpack(f">{self._count}H", body[2 : 2 + 2 * self._count])
        return words[self._cmd_index], words[self._status_index]

    def _recv_first(self, s: socket.socket, n: int) -> bytes:
        """The reply's first bytes, noting how long the reply waited in the kernel before this thread ran."""
        data, anc, _flags, _addr = s.recvmsg(n, socket.CMSG_SPACE(_TIMESPEC.size))
        now = time.time_ns()
        if not data:
            raise OSError("connection closed by the PLC")
        self.kernel_wait_ns = -1
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack(raw[: _TIMESPEC.size])
                self.kernel_wait_ns = now - (sec * 1_000_000_000 + nsec)
        return data + self._recv(s, n - len(data)) if len(data) < n else data

    @staticmethod
    def _recv(s: socket.socket, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = s.recv(n - len(buf))
            if not chunk:
                raise OSError("connection closed by the PLC")
            buf += chunk
        return bytes(buf)

    def _run(self) -> None:
        if self.nice is not None:
            with contextlib.suppress(OSError, AttributeError):
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
                self.nice_applied = True
        tripped = {"halt": False, "safety_lost": False}
        retry_s = max(0.1, 50 * self.period_s)
        next_t = time.monotonic()
        t_prev = 0
        while not self._stop.is_set():
            try:
                s = self._sock or self._connect()
                t_req = time.monotonic_ns()
                cmd, status = self._read(s)
                t_rep = time.monotonic_ns()
            except OSError:
                self.link_errors += 1
                self._close()
                self._stop.wait(retry_s)
                next_t = time.monotonic()
                continue
            self.polls += 1
            now_tripped = {"halt": bool(cmd & PlcCommand.HALT), "safety_lost": not (status & PlcStatus.SAFETY_OK)}
            for reason, level in now_tripped.items():
                if level and not tripped[reason]:
                    self.trips += 1
                    try:
                        timing = {"request": t_req, "reply": t_rep, "previous_request": t_prev}
                        self.on_trip(reason, {**timing, "kernel_wait": self.kernel_wait_ns})
                    except Exception:  # the caller's bug must not end the watch; counted for diagnostics
                        self.callback_errors += 1
            tripped = now_tripped
            t_prev = t_req
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay <= 0:
                next_t = time.monotonic()  # overran: no burst to catch up
            elif self._stop.wait(delay):
                break
        self._close()
