"""`RobotArm` with ur_rtde in a child process of its own: a link that drops can crash ur_rtde, not the cell.

Why. ur_rtde 1.6.5's `RTDEControlInterface` reconnects by itself from its receive thread when the stream
breaks, and that `reconnect()` starts a second receive thread while the first one keeps running. On a link that
drops again and again (a flapping cable or switch; the twin's `rtde_drop` closes every connection every 50 ms
for 2 s) the threads multiply and read the same socket, and the process dies with SIGSEGV within seconds:
measured in 2 of 3 `rtde_drop` end-to-end runs, 2.3 s after the drop, before the daemon had recorded the fault
(and with it the PLC link, the HALT watch and the recording). Nothing in the binding stops that thread from
outside. So the driver (`drivers.robot.rtde.RtdeRobotArm`, unchanged) runs in a child process
(`drivers.robot.rtde_child`), and this side:

- forwards every call over a socket pair and keeps the latest state sample the child pushes (every 4 ms, and
  before each call's answer, so a motion that returned is never followed by an older sample);
- on a link loss (a `RobotLinkLost` from the child's stream or from a call, or the child gone) fails every
  pending call at once with `RobotLinkLost` and cancels it in the child (a cancelled motion stops the arm);
  `stop()` and `stop_now()` still go to that child (its dashboard client may still reach the controller);
- never reuses a child after a loss: the next `connect()` kills it (SIGKILL: no ur_rtde destructor runs, its
  threads cannot fight the new connection for the control program) and starts a fresh one;
- never blocks the event loop on ur_rtde (its constructors hold the GIL of the process they run in).

The HALT watch's `stop_now()` is one message each way (measured in `bench/halt_latency.py`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cellctl.faults import CellFault, RobotLinkLost
from drivers.robot.interface import ArmState, FloatArray, PathMove
from drivers.robot.rtde import RtdeRobotArm, _positive

# Calls the child runs for us (coroutines of `RtdeRobotArm`). `stop` and `close` may still help after a loss.
CALLS = frozenset(
    {
        "connect",
        "close",
        "move_joints",
        "move_linear",
        "move_path",
        "stop",
        "set_digital_out",
        "set_tcp",
        "forward_kinematics",
        "recover_protective_stop",
        "power_on",
    }
)
_AFTER_LOSS = frozenset({"stop", "close"})


def pack_error(exc: BaseException) -> tuple[Any, ...]:
    """An exception as plain picklable data (a `CellFault` keeps its class, message and context)."""
    if isinstance(exc, CellFault):
        context = {k: v for k, v in exc.context.items() if isinstance(v, (str, int, float, bool, type(None)))}
        return ("fault", type(exc), exc.message, context)
    kind = type(exc) if type(exc) in (ValueError, TypeError, RuntimeError) else RuntimeError
    return ("plain", kind, f"{type(exc).__name__}: {exc}" if kind is RuntimeError else str(exc))


def unpack_error(packed: tuple[Any, ...]) -> BaseException:
    """The exception `pack_error` described."""
    if packed[0] == "fault":
        _, cls, message, context = packed
        return cls(message, **context)  # type: ignore[no-any-return]
    _, cls, message = packed
    return cls(message)  # type: ignore[no-any-return]


def _again(exc: BaseException) -> BaseException:
    """A fresh copy of a fault raised many times over (re-raising one instance grows its traceback)."""
    if isinstance(exc, CellFault):
        return type(exc)(exc.message, **exc.context)
    return exc


@dataclass
class _Pending:
    method: str
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future[Any] | None = None
    event: threading.Event | None = None  # stop_now: a thread waits
    outcome: list[Any] = field(default_factory=list)  # stop_now's ("ok", value) or ("err", exc)


class _Child:
    """One child process and the reader thread that takes its messages."""

    def __init__(self, kwargs: dict[str, Any], stop_nice: int | None) -> None:
        ours, theirs = socket.socketpair()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.robot.rtde_child", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
        )
        theirs.close()
        self.conn = Connection(ours.detach())
        self.conn.send({"arm": kwargs, "stop_nice": stop_nice})
        self.send_lock = threading.Lock()
        self.lock = threading.Lock()
        self.pending: dict[int, _Pending] = {}
        self.ready = threading.Event()
        self.state: ArmState | None = None
        self.state_error: BaseException | None = None
        self.heard_s = time.monotonic()
        self.connected = False  # a connect() answered OK: from here a RobotLinkLost is a loss
        self.lost: RobotLinkLost | None = None
        self.dead = False
        self.reader = threading.Thread(target=self._read, name="rtde-child-reader", daemon=True)
        self.reader.start()

    def send(self, msg: tuple[Any, ...]) -> None:
        with self.send_lock:
            try:
                self.conn.send(msg)
            except (OSError, ValueError) as exc:
                raise RobotLinkLost(f"robot link process unreachable: {exc}") from exc

    def _read(self) -> None:
        while True:
            try:
                msg = self.conn.recv()
            except Exception as exc:  # EOF, a closed socket, or a message that does not unpickle: the link is gone
                code = self.proc.poll()
                why = "ended" if isinstance(exc, (EOFError, OSError)) else f"sent garbage ({exc!r})"
                self._lose(RobotLinkLost(f"robot link process {why} (exit code {code})"), dead=True)
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                return
            self.heard_s = time.monotonic()
            kind = msg[0]
            if kind == "state":
                _, st, err = msg
                if st is not None:
                    self.state, self.state_error = st, None
                else:
                    fault = unpack_error(err)
                    self.state_error = fault
                    if self.connected and isinstance(fault, RobotLinkLost):
                        self._lose(fault)
            elif kind == "ready":
                self.ready.set()
            elif kind in ("ok", "err"):
                _, call_id, payload = msg
                value = unpack_error(payload) if kind == "err" else payload
                with self.lock:
                    p = self.pending.pop(call_id, None)
                if kind == "ok" and p is not None and p.method == "connect":
                    self.connected = True
                if kind == "err" and self.connected and isinstance(value, RobotLinkLost):
                    self._lose(value)
                if p is not None:
                    _resolve(p, kind == "ok", value)

    def _lose(self, exc: RobotLinkLost, *, dead: bool = False) -> None:
        """Fail the pending calls (all of them when the child is gone) and cancel them in the child."""
        with self.lock:
            if self.lost is None:
                self.lost = exc
            self.dead = self.dead or dead
            failed = [(i, p) for i, p in self.pending.items() if dead or p.method not in _AFTER_LOSS]
            for i, _ in failed:
                del self.pending[i]
        for i, p in failed:
            _resolve(p, False, _again(exc))
            if not dead:
                with contextlib.suppress(RobotLinkLost):
                    self.send(("cancel", i))

    def add(self, call_id: int, p: _Pending) -> None:
        with self.lock:
            if self.dead or (self.lost is not None and p.method not in _AFTER_LOSS):
                raise _again(self.lost) if self.lost is not None else RobotLinkLost("robot link process ended")
            self.pending[call_id] = p

    def forget(self, call_id: int) -> None:
        with self.lock:
            self.pending.pop(call_id, None)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(5.0)
        with contextlib.suppress(OSError):
            self.conn.close()
        self.reader.join(1.0)


def _resolve(p: _Pending, ok: bool, value: Any) -> None:
    if p.event is not None:
        p.outcome[:] = [ok, value]
        p.event.set()
        return
    assert p.loop is not None and p.future is not None
    fut = p.future

    def done() -> None:
        if fut.done():
            return
        if ok:
            fut.set_result(value)
        else:
            fut.set_exception(value)

    with contextlib.suppress(RuntimeError):  # the loop is closed: no one waits any more
        p.loop.call_soon_threadsafe(done)


class RtdeArmProcess:
    """A UR e-Series arm over ur_rtde, the client in a child process (see the module docstring).

    Args:
        host: controller address.
        state_stale_s: `state()` raises `RobotLinkLost` when the child has not been heard from for this long
            (it speaks every 4 ms; its stream's own 2.5 s deadline still applies to the controller).
        start_timeout_s: how long the child may take to start (imports) before `connect()` fails.
        stop_timeout_s: how long `stop_now()` waits for the child to confirm the stop was sent.
        stop_nice: the nice value of the child's thread that takes `stop_now()` (Linux: per thread), like the
            HALT watch's (`plc.halt_watch_nice`): on a loaded CPU the stop must not wait behind other processes.
            Needs RLIMIT_NICE (systemd `LimitNICE=`), else the thread keeps the default.
        close_timeout_s: how long `close()` waits for a clean disconnect before the child is killed.
        **arm_kwargs: `RtdeRobotArm`'s keyword arguments (checked here, at construction).
    """

    def __init__(
        self,
        host: str,
        *,
        state_stale_s: float = 1.0,
        start_timeout_s: float = 20.0,
        stop_timeout_s: float = 1.0,
        close_timeout_s: float = 10.0,
        stop_nice: int | None = None,
        **arm_kwargs: Any,
    ) -> None:
        RtdeRobotArm(host, **arm_kwargs)  # the same argument checks, here and now (nothing connects)
        self.host = host
        self.state_stale_s = _positive(state_stale_s, "state_stale_s")
        self.start_timeout_s = _positive(start_timeout_s, "start_timeout_s")
        self.stop_timeout_s = _positive(stop_timeout_s, "stop_timeout_s")
        self.close_timeout_s = _positive(close_timeout_s, "close_timeout_s")
        self.stop_nice = stop_nice
        self._kwargs = {"host": host, **arm_kwargs}
        self._child: _Child | None = None
        self._ids = itertools.count(1)
        self._connect_lock = asyncio.Lock()
        self._tcp: list[float] | None = None

    # --- the child --------------------------------------------------------------------------------------------

    async def _fresh_child(self) -> _Child:
        old, self._child = self._child, None
        if old is not None:
            await asyncio.to_thread(old.kill)
        try:
            child = _Child(self._kwargs, self.stop_nice)
        except OSError as exc:
            raise RobotLinkLost(f"cannot start the robot link process: {exc}", host=self.host) from exc
        self._child = child
        if not await asyncio.to_thread(child.ready.wait, self.start_timeout_s) or child.dead:
            await asyncio.to_thread(child.kill)
            raise RobotLinkLost(f"robot link process did not start (exit code {child.proc.poll()})", host=self.host)
        return child

    async def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        child = self._child
        if child is None:
            raise RobotLinkLost(f"{method}: not connected", host=self.host)
        loop = asyncio.get_running_loop()
        call_id = next(self._ids)
        p = _Pending(method, loop=loop, future=loop.create_future())
        assert p.future is not None
        child.add(call_id, p)
        try:
            child.send(("call", call_id, method, args, kwargs))
        except RobotLinkLost:
            child.forget(call_id)
            raise
        try:
            return await p.future
        except asyncio.CancelledError:
            # like the in-process driver: a cancelled motion stops the arm before the cancellation completes
            with contextlib.suppress(RobotLinkLost):
                child.send(("cancel", call_id))
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(asyncio.shield(p.future), self.close_timeout_s)
            raise
        finally:
            child.forget(call_id)

    # --- RobotArm ---------------------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Connect (a fresh child after a loss or a failed connect); a no-op when connected.

        Raises:
            RobotLinkLost: the controller did not answer within the attempts, or the child did not start.
        """
        async with self._connect_lock:
            child = self._child
            if child is None or child.dead or child.lost is not None or not child.connected:
                await self._fresh_child()
                await self._call("connect")
                if self._tcp is not None:  # a fresh control program starts with the default TCP
                    await self._call("set_tcp", self._tcp)
                return
            await self._call("connect")

    async def close(self) -> None:
        """Disconnect cleanly (the child's `close()`), then end the child; killed if it does not answer."""
        child, self._child = self._child, None
        if child is None:
            return
        if not child.dead:
            self._child = child
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._call("close"), self.close_timeout_s)
            self._child = None
            with contextlib.suppress(RobotLinkLost):
                child.send(("exit",))
            with contextlib.suppress(subprocess.TimeoutExpired):
                await asyncio.to_thread(child.proc.wait, 2.0)
        await asyncio.to_thread(child.kill)

    def state(self) -> ArmState:
        """The latest sample the child pushed.

        Raises:
            RobotLinkLost: not connected, the link was lost, or the child has gone quiet.
        """
        child = self._child
        if child is None:
            raise RobotLinkLost("not connected", host=self.host)
        if child.lost is not None:
            raise _again(child.lost)
        quiet = time.monotonic() - child.heard_s
        if quiet > self.state_stale_s:
            raise RobotLinkLost(f"no word from the robot link process for {quiet:.2f} s", host=self.host)
        if child.state_error is not None:
            raise _again(child.state_error)
        if child.state is None:
            raise RobotLinkLost("no state sample yet", host=self.host)
        return child.state

    def tool_digital_in(self, index: int) -> bool:
        """Tool digital input 0 or 1 from the latest sample.

        Raises:
            ValueError: index outside 0..1.
            RobotLinkLost: no stream.
        """
        return self.state().tool_digital_in(index)

    async def move_joints(self, q: FloatArray, *, speed_rps: float, accel_rps2: float) -> None:
        """As `RtdeRobotArm.move_joints`."""
        await self._call("move_joints", np.asarray(q, dtype=float), speed_rps=speed_rps, accel_rps2=accel_rps2)

    async def move_linear(self, pose: FloatArray, *, speed_mps: float, accel_mps2: float) -> None:
        """As `RtdeRobotArm.move_linear`."""
        await self._call("move_linear", np.asarray(pose, dtype=float), speed_mps=speed_mps, accel_mps2=accel_mps2)

    async def move_path(self, moves: Sequence[PathMove]) -> None:
        """As `RtdeRobotArm.move_path`."""
        plain = [PathMove(m.kind, tuple(float(v) for v in m.q), m.speed, m.accel, m.blend_m) for m in moves]
        await self._call("move_path", plain)

    async def stop(self, decel_rps2: float = 2.0) -> None:
        """As `RtdeRobotArm.stop` (also sent to a child whose link was lost: its dashboard may still answer)."""
        await self._call("stop", decel_rps2)

    def stop_now(self, decel_rps2: float = 2.0) -> None:
        """As `RtdeRobotArm.stop_now`: from any thread; returns once the child has sent the stop.

        Raises:
            ValueError: non-positive deceleration.
            RobotLinkLost: no child, or it did not confirm within `stop_timeout_s`, or neither of its paths
                could send the stop.
        """
        decel = _positive(decel_rps2, "decel_rps2")
        child = self._child
        if child is None:
            raise RobotLinkLost("stop: not connected", host=self.host)
        call_id = next(self._ids)
        p = _Pending("stop", event=threading.Event())
        child.add(call_id, p)
        try:
            child.send(("stop_now", call_id, decel))
            assert p.event is not None
            if not p.event.wait(self.stop_timeout_s):
                raise RobotLinkLost(f"stop: no answer from the robot link process in {self.stop_timeout_s} s")
        finally:
            child.forget(call_id)
        ok, value = p.outcome
        if not ok:
            raise value

    async def set_digital_out(self, index: int, value: bool) -> None:
        """As `RtdeRobotArm.set_digital_out` (the child checks the arguments: a ValueError comes back as one)."""
        await self._call("set_digital_out", int(index), bool(value))

    async def set_tcp(self, pose: FloatArray) -> None:
        """As `RtdeRobotArm.set_tcp`; set again on a fresh child after a loss."""
        tcp = [float(v) for v in np.asarray(pose, dtype=float).ravel()]
        await self._call("set_tcp", tcp)
        self._tcp = tcp

    async def forward_kinematics(self, q: FloatArray) -> FloatArray:
        """As `RtdeRobotArm.forward_kinematics`."""
        return np.asarray(await self._call("forward_kinematics", np.asarray(q, dtype=float)), dtype=float)

    async def recover_protective_stop(self) -> None:
        """As `RtdeRobotArm.recover_protective_stop`."""
        await self._call("recover_protective_stop")

    async def power_on(self) -> None:
        """As `RtdeRobotArm.power_on`."""
        await self._call("power_on")

    @property
    def child_pid(self) -> int | None:
        """The child's process id (for tests and tools), None when there is none."""
        child = self._child
        return None if child is None or child.dead else child.proc.pid


__all__ = ["CALLS", "RtdeArmProcess", "pack_error", "unpack_error"]

if os.name != "posix":  # pass_fds and socketpair as used here
    raise ImportError("drivers.robot.rtde_process needs a POSIX system")
