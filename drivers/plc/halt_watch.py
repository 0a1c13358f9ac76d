"""HALT and SAFETY_OK on their own short poll, in their own thread, with their own Modbus TCP connection.

The main poll (`ModbusCellPlc`) runs on the daemon's event loop: a HALT it reads waits for the loop to get
round to the poll task, then for the task that sends the stop, and under load (a state handler computing on
the loop, worker threads holding the GIL) that wait made the tail of the halt latency (p99 69 ms, issue 9).
This watcher reads only the PLC -> cell command and status words every `period_s` (2 ms by default) with a
blocking socket in a thread, and calls `on_trip` from that thread the moment HALT rises or SAFETY_OK falls:
the caller sends the robot stop right there, with no event-loop hop.

The poll itself runs without the GIL (`engine="numba"`, the default): a compiled loop (numba, nogil) calls the C
library's send/recv/clock_nanosleep on the socket and returns to Python only when HALT rises or SAFETY_OK falls
(or the link fails). A Python thread needs the GIL at every wake-up, send and receive, and in the daemon's
process each of those waited for whatever held it (vision compute, ur_rtde calls): with one busy Python thread
beside it the poll gaps went from 2 ms to p99 50-100 ms. Now only the trip itself (the stop call) needs the GIL,
once. `engine="python"` is the previous pure-Python loop, kept as the reference the tests compare against.
The loop is loaded (numba's disk cache; compiled on the first run of a checkout) when the first watch starts, at
the daemon's boot, in a thread of its own while the Python loop already watches; `warm_up()` does it up front.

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
from typing import Any

import numpy as np

from .halt_watch_layout import (
    _FC_READ_HOLDING,
    _RC_LINK,
    _RC_PROTOCOL,
    _RC_TRIP,
    _S_GAPS_10,
    _S_GAPS_25,
    _S_HALT,
    _S_LOST,
    _S_MAX_GAP,
    _S_MAX_RTT,
    _S_NEXT,
    _S_POLLS,
    _S_REASONS,
    _S_RTTS_10,
    _S_T_PREV,
    _S_T_REP,
    _S_T_REQ,
    _S_WORDS,
)
from .registers import PlcCommand, PlcStatus, RegisterMap

TripCallback = Callable[[str, dict[str, int]], None]
"""Called from the watcher thread with "halt" or "safety_lost" and the poll's timing (monotonic ns: `request`
sent, `reply` received, `previous_request`; `kernel_wait`: ns the reply sat in the socket buffer before the thread
read it, -1 if unknown); must be quick and thread-safe."""

_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux
_TIMESPEC = struct.Struct("@qq")
ENGINES = ("numba", "python")

# --- the GIL-free poll loop (drivers/plc/halt_watch_kernel.py) ------------------------------------------------

_kernel: Any = None
_kernel_lock = threading.Lock()


def warm_up() -> None:
    """Compile the GIL-free poll loop now (the first `HaltWatch` start does it otherwise, on its own thread)."""
    global _kernel
    with _kernel_lock:
        if _kernel is not None:
            return
        from .halt_watch_kernel import poll_until_trip

        # one call on a closed descriptor compiles every specialisation the thread uses (returns a link error)
        st = np.zeros(_S_WORDS, np.int64)
        poll_until_trip(
            -1,
            np.zeros(12, np.uint8),
            np.zeros(64, np.uint8),
            2,
            0,
            1,
            2_000_000,
            1,
            st,
            np.zeros(1, np.int64),
            np.zeros(2, np.int64),
        )
        _kernel = poll_until_trip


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
        engine: str = "numba",
    ) -> None:
        if not period_s > 0 or not timeout_s > 0:
            raise ValueError(f"period_s and timeout_s must be > 0, got {period_s}, {timeout_s}")
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.engine = engine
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
        self._polls_py = 0
        self._st = np.zeros(_S_WORDS, np.int64)  # the compiled loop's state, live while it runs
        self.trips = 0
        self.link_errors = 0
        self.callback_errors = 0
        self.kernel_wait_ns = -1  # the last reply's time in the socket buffer before the thread read it
        self._stop_flag = np.zeros(1, np.int64)

    @property
    def polls(self) -> int:
        """Polls answered so far."""
        return self._polls_py + int(self._st[_S_POLLS])

    @property
    def max_gap_ns(self) -> int:
        """The longest time between two polls' requests, ns (numba engine; 0 for python)."""
        return int(self._st[_S_MAX_GAP])

    @property
    def gaps_over_10ms(self) -> int:
        """Poll gaps longer than 10 ms (numba engine)."""
        return int(self._st[_S_GAPS_10])

    @property
    def max_rtt_ns(self) -> int:
        """The longest request-to-reply time, ns (numba engine): the PLC's answer plus this thread's wake-up."""
        return int(self._st[_S_MAX_RTT])

    @property
    def rtts_over_10ms(self) -> int:
        """Round trips longer than 10 ms (numba engine)."""
        return int(self._st[_S_RTTS_10])

    @property
    def gaps_over_25ms(self) -> int:
        """Poll gaps longer than 25 ms (numba engine)."""
        return int(self._st[_S_GAPS_25])

    def start(self) -> None:
        """Load (or compile) the poll loop, then start the thread (it connects by itself).

        With the numba engine the first start in a process loads the compiled loop from numba's cache (about a
        second; several on a fresh checkout, which compiles it once) in a thread of its own; meanwhile the watch
        polls with the Python loop, so it is armed from the start and the caller (the daemon's boot, on its event
        loop) does not wait.
        """
        if self._thread is not None:
            raise RuntimeError("HaltWatch already started")
        if self.engine == "numba" and _kernel is None:
            # load it beside the watch: until it is there the watch polls with the Python loop
            threading.Thread(target=warm_up, name="plc-halt-watch-load", daemon=True).start()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"plc-halt-watch {self.host}:{self.port}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close its connection. Idempotent."""
        self._stop.set()
        self._stop_flag[0] = 1  # the compiled loop sees it within one period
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
        if self.engine == "numba":
            levels = self._run_python(until_compiled=True)
            if not self._stop.is_set():
                self._run_compiled(levels)
        else:
            self._run_python()

    def _trip(self, reason: str, timing: dict[str, int]) -> None:
        self.trips += 1
        try:
            self.on_trip(reason, timing)
        except Exception:  # the caller's bug must not end the watch; counted for diagnostics
            self.callback_errors += 1

    def _connect_blocking(self) -> socket.socket:
        """A connection for the compiled loop: a blocking descriptor (a Python timeout makes it non-blocking) with
        the kernel's own send and receive timeouts."""
        s = self._connect()
        s.settimeout(None)
        tv = struct.pack("@ll", int(self.timeout_s), int((self.timeout_s % 1.0) * 1e6))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)
        return s

    def _run_compiled(self, levels: dict[str, bool]) -> None:
        kernel = _kernel
        req = np.frombuffer(
            struct.pack(">HHHBBHH", 0, 0, 6, self.unit_id, _FC_READ_HOLDING, self._start_addr, self._count), np.uint8
        ).copy()
        rep = np.zeros(7 + 3 + 2 * self._count + 256, np.uint8)
        st = self._st
        st[_S_HALT], st[_S_LOST] = int(levels["halt"]), int(levels["safety_lost"])  # carried over: no false edge
        ts = np.zeros(2, np.int64)
        retry_s = max(0.1, 50 * self.period_s)
        period_ns, timeout_ns = int(self.period_s * 1e9), int(self.timeout_s * 1e9)
        while not self._stop.is_set():
            try:
                s = self._sock or self._connect_blocking()
            except OSError:
                self.link_errors += 1
                self._close()
                self._stop.wait(retry_s)
                continue
            st[_S_NEXT] = time.monotonic_ns()
            st[_S_T_REQ] = 0
            rc = kernel(
                s.fileno(),
                req,
                rep,
                self._count,
                self._cmd_index,
                self._status_index,
                period_ns,
                timeout_ns,
                st,
                self._stop_flag,
                ts,
            )
            if rc == _RC_TRIP:
                timing = {
                    "request": int(st[_S_T_REQ]),
                    "reply": int(st[_S_T_REP]),
                    "previous_request": int(st[_S_T_PREV]),
                    "kernel_wait": -1,
                    "max_gap": self.max_gap_ns,
                    "gaps_over_10ms": self.gaps_over_10ms,
                    "gaps_over_25ms": self.gaps_over_25ms,
                    "max_rtt": self.max_rtt_ns,
                    "rtts_over_10ms": self.rtts_over_10ms,
                    "polls": self.polls,
                }
                reasons = int(st[_S_REASONS])
                if reasons & 1:
                    self._trip("halt", timing)
                if reasons & 2:
                    self._trip("safety_lost", timing)
                st[_S_T_REQ] = 0  # the callback's time is not a poll gap
                continue
            if rc in (_RC_LINK, _RC_PROTOCOL):
                self.link_errors += 1
                self._close()
                self._stop.wait(retry_s)  # the levels seen last are kept: a HALT held across it is not a new edge
        self._close()

    def _run_python(self, until_compiled: bool = False) -> dict[str, bool]:
        """The pure-Python poll loop (the reference); with `until_compiled` it hands over (closing its connection,
        returning the levels it saw last) as soon as the compiled loop is loaded."""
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
            self._polls_py += 1
            now_tripped = {"halt": bool(cmd & PlcCommand.HALT), "safety_lost": not (status & PlcStatus.SAFETY_OK)}
            for reason, level in now_tripped.items():
                if level and not tripped[reason]:
                    timing = {"request": t_req, "reply": t_rep, "previous_request": t_prev}
                    self._trip(reason, {**timing, "kernel_wait": self.kernel_wait_ns})
            tripped = now_tripped
            t_prev = t_req
            if until_compiled and _kernel is not None:
                break
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay <= 0:
                next_t = time.monotonic()  # overran: no burst to catch up
            elif self._stop.wait(delay):
                break
        self._close()
        return tripped
