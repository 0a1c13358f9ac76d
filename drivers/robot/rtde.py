"""`RobotArm` over `ur_rtde` 1.6.5: receive, control, IO and dashboard interfaces of a UR e-Series controller.

Threading: ur_rtde objects are not thread-safe, so every control-interface call holds `_control_lock`, and
IO and dashboard calls hold their own locks; blocking calls run in a small thread pool so the event loop keeps
running. Motions are sent asynchronous (`moveJ(..., asynchronous=True)` returns as soon as the controller has
started the motion) and completion is polled from the receive stream (the control script's async progress
register and the safety/runtime words), so the control lock is free while an arm moves and `stop()` goes out
within milliseconds. Stops are sent asynchronous too (the deceleration is watched on the receive stream, not
under the lock), and only one at a time: a stop asked for while another is being sent does not queue behind
it (`stop_now` returns at once, `stop()` waits for that one). If the control interface is busy with something
else for long (a call stuck in its 4 s ready wait), the stop falls back to the dashboard's `stop`, which ends the
program and with it the motion.

After a halt the control program must still run: a dashboard `stop` fallback taken only because a second stop
waited behind a synchronous first one (which held the lock for the whole deceleration) ended the program at
most halts ("RTDE control script is not running!" from the waiting stopJ), so the next reset had to re-upload
it, and a re-upload is only done once the control interface's own stream says PLAYING: the receive stream may
say so first, and a moveJ sent in between is refused silently (fault 12 "moveJ refused", 2-6 % of resets).

Measured with the real client: the 1.6.5 bindings release the GIL in blocking calls such as `moveJ` but keep
it in the constructors (`RTDEReceiveInterface` blocks until its first data package arrives), so a connect
stalls the event loop for its duration (tens of ms against a healthy controller).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np

from cellctl.faults import (
    CellFault,
    EmergencyStop,
    ProtectiveStop,
    RobotLinkLost,
    RobotMotionFailed,
    RobotNotReady,
)
from drivers.robot.interface import (
    ROBOT_MODE_IDLE,
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_POWER_ON,
    ROBOT_MODE_RUNNING,
    SAFETY_MODE_PROTECTIVE_STOP,
    ArmState,
    FloatArray,
    PathMove,
)

T = TypeVar("T")

# Judging where a finished motion left the arm (`RtdeRobotArm._move`). The receive stream may lag the control
# interface's progress register; on a loaded host (load 12 on 2 cores) it still showed a `place` move 0.7 mm
# short 0.3 s after the motion was reported done. After CATCH_UP_WALL_S the arm counts as stopped short once the
# stream has shown it at rest for CATCH_UP_REST_S of controller time, or once the stream, its last sample at rest,
# has not advanced for CATCH_UP_STALL_S (a stale stream, e.g. a dropping link, is not catching up); while it shows
# the arm moving the judge waits, at most CATCH_UP_CAP_S -- also when it stalls there: at load 10 on the pallet
# bench the stream stopped for 0.65 s with its last sample 1.1 rad from a `place` target at full speed, and the
# arm stood at the target when it came back (judged at the stall, that was a false RobotMotionFailed).
CATCH_UP_WALL_S = 0.3
CATCH_UP_REST_S = 0.05
CATCH_UP_STALL_S = 0.1
CATCH_UP_CAP_S = 3.0

SCRIPT_RESTART_GRACE_S = 1.0
"""ur_rtde's `movePath` stops the control script, uploads it again with the path and waits until the program runs;
its own view of "running" can still be the old script's, and then the receive stream shows the restart's gap (the
program not running) after the path was handed over: seen before the path has run, "not running" fails the path
only once it has lasted this long (controller time). Nothing moves while no program runs, and a safety stop still
fails it at once. (One README demo run of 4 at load 14-20 failed 0.17 s into a carry path this way.)"""

PATH_STALL_REST_S = 0.5
"""A path the controller runs ends at its last waypoint, with no stop on the way longer than a blend's turn: once
the receive stream has shown the arm at rest short of that waypoint for this long (controller time, after the path
was handed over), with the program running, the path has stalled (`RtdeRobotArm.move_path`). Its own start takes a
cycle or two; a stop at a waypoint with no blend none (the next move starts in the same cycle)."""


def catch_up_over(wall_s: float, rest_controller_s: float, stalled_s: float, moving: bool = False) -> bool:
    """Whether to stop waiting for the receive stream to show the arm at its target: `wall_s` since the motion
    was reported done, `rest_controller_s` of controller time the stream has shown the arm at rest (0: moving),
    `stalled_s` of wall time since the stream's controller clock last advanced, `moving`: its last sample shows
    the arm moving."""
    if wall_s >= CATCH_UP_CAP_S:
        return True
    stale_at_rest = stalled_s >= CATCH_UP_STALL_S and not moving
    return wall_s >= CATCH_UP_WALL_S and (rest_controller_s >= CATCH_UP_REST_S or stale_at_rest)


_QUARANTINE: list[Any] = []
"""ur_rtde objects that cannot be torn down safely after a link loss; kept alive on purpose."""


def _retire(obj: Any) -> None:
    """Keep a ur_rtde object alive for the life of the process (its destructor may crash after a link loss)."""
    if obj is None:
        return
    import ctypes

    _QUARANTINE.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))  # survives interpreter teardown: never destroyed


_PROTECTIVE_BIT = 1 << 2
_ESTOP_BITS = (1 << 5) | (1 << 6) | (1 << 7)
_RUNTIME_PLAYING = 2
_FLAG_UPLOAD_SCRIPT = 1
_FLAG_UPPER_RANGE_REGISTERS = 8
_FLAG_NO_WAIT = 16


def _vector(values: Any, n: int, what: str) -> list[float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return [float(v) for v in arr]


def _positive(value: float, what: str) -> float:
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{what} must be a positive number, got {value!r}")
    return float(value)


class RtdeRobotArm:
    """A UR e-Series arm over ur_rtde.

    Args:
        host: controller address (the client's ports are fixed: 30004, 30003, 29999 unless `dashboard_port`).
        frequency_hz: RTDE stream rate (500 for e-Series).
        reconnect_attempts: connection attempts after a link loss before `RobotLinkLost`.
        reconnect_backoff_s: wait before the second attempt; doubles for each further attempt.
        dashboard_port: dashboard server port.
        motion_timeout_s: longest a motion may take (wall time) before it is stopped and failed.
        poll_period_s: how often a motion's progress is polled.
        joint_tolerance_rad, linear_tolerance_m: how close to the target a finished motion must be.
        io_confirm_timeout_s: how long a digital output may take to show up in the receive stream.
        recover_timeout_s: how long unlock and program restart may take.
        power_on_timeout_s: how long `power on` may take to reach IDLE, and `brake release` to reach RUNNING,
            each (a real e-Series arm boots its joints in several seconds).
        upper_range_registers: use the upper register range (registers 24-47) for the control script.
    """

    def __init__(
        self,
        host: str,
        *,
        frequency_hz: float = 500.0,
        reconnect_attempts: int = 3,
        reconnect_backoff_s: float = 0.5,
        dashboard_port: int = 29999,
        motion_timeout_s: float = 300.0,
        poll_period_s: float = 0.004,
        joint_tolerance_rad: float = 1e-3,
        linear_tolerance_m: float = 1e-3,
        io_confirm_timeout_s: float = 1.0,
        recover_timeout_s: float = 10.0,
        upper_range_registers: bool = False,
        power_on_timeout_s: float = 30.0,
    ) -> None:
        if not 0 < frequency_hz <= 500:
            raise ValueError(f"frequency_hz must be in (0, 500], got {frequency_hz}")
        if reconnect_attempts < 0:
            raise ValueError(f"reconnect_attempts must be >= 0, got {reconnect_attempts}")
        self.host = host
        self.frequency_hz = float(frequency_hz)
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_backoff_s = float(reconnect_backoff_s)
        self.dashboard_port = int(dashboard_port)
        self.motion_timeout_s = _positive(motion_timeout_s, "motion_timeout_s")
        self.poll_period_s = _positive(poll_period_s, "poll_period_s")
        self.joint_tolerance_rad = joint_tolerance_rad
        self.linear_tolerance_m = linear_tolerance_m
        self.io_confirm_timeout_s = io_confirm_timeout_s
        self.recover_timeout_s = recover_timeout_s
        self.power_on_timeout_s = _positive(power_on_timeout_s, "power_on_timeout_s")
        self._reg = 24 if upper_range_registers else 0
        self._upper = upper_range_registers

        self._receive: Any = None
        self._control: Any = None
        self._io: Any = None
        self._dashboard: Any = None
        self._control_lock = threading.Lock()
        self._stop_lock = threading.Lock()  # held while a stop is being sent: a stop "in flight"
        self._stop_sent_ns = 0  # monotonic ns when the last stop went out (for stop() callers behind it)
        self._motion_sent_ns = 0  # monotonic ns when the controller last took a motion command
        self._io_lock = threading.Lock()
        self._dash_lock = threading.Lock()
        self._connect_lock = asyncio.Lock()
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="rtde")
        self._tcp = [0.0] * 6
        self._program_stopped_by_us = False
        self._io_closing: Any = None
        self._link_lost = False
        self._variables = [
            "timestamp",
            "actual_q",
            "actual_qd",
            "actual_TCP_pose",
            "actual_TCP_force",
            "robot_mode",
            "safety_mode",
            "safety_status_bits",
            "runtime_state",
            "robot_status_bits",
            "actual_digital_output_bits",
            "actual_digital_input_bits",
        ]

    # --- plumbing -----------------------------------------------------------------------------------------------

    async def _run(self, fn: Callable[[], T]) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn)

    def _locked_control(self, fn: Callable[[Any], T], what: str) -> T:
        with self._control_lock:
            return self._locked_control_held(fn, what)

    def _sent_motion(self, send: Callable[[Any], bool], what: str) -> bool:
        with self._control_lock:  # the stamp under the same hold as the send: ordered against the stops
            ok = self._locked_control_held(send, what)
            if ok:
                self._motion_sent_ns = time.monotonic_ns()
            return ok

    def _locked_control_held(self, fn: Callable[[Any], T], what: str) -> T:
        c = self._control
        if c is None:
            raise RobotLinkLost(f"{what}: control interface not connected", host=self.host)
        try:
            return fn(c)
        except RuntimeError as exc:
            raise RobotLinkLost(f"{what}: {exc}", host=self.host) from exc

    def _dash_call(self, fn: Callable[[Any], T], what: str) -> T:
        with self._dash_lock:
            d = self._dashboard
            if d is None:
                raise RobotLinkLost(f"{what}: dashboard not connected", host=self.host)
            try:
                if not d.isConnected():
                    d.connect()
                return fn(d)
            except RuntimeError as exc:
                raise RobotLinkLost(f"dashboard {what}: {exc}", host=self.host) from exc

    def _links_up(self) -> bool:
        # the IO and dashboard clients do not notice a dead link; the receive stream does within 2.5 s
        up = all(x is not None and x.isConnected() for x in (self._receive, self._control))
        return up and self._io is not None and self._dashboard is not None

    # --- connect / close ----------------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Connect every interface; a no-op when connected, else a bounded reconnect with back-off.

        Raises:
            RobotLinkLost: the controller did not answer within the attempts.
        """
        async with self._connect_lock:
            if self._links_up():
                return
            attempts = max(1, self.reconnect_attempts)
            last: BaseException | None = None
            for k in range(attempts):
                if k:
                    await asyncio.sleep(self.reconnect_backoff_s * 2 ** (k - 1))
                try:
                    await self._run(self._connect_blocking)
                    return
                except (RuntimeError, RobotLinkLost) as exc:  # ur_rtde raises RuntimeError for refused links
                    last = exc
            raise RobotLinkLost(f"cannot connect to the UR controller at {self.host}: {last}", host=self.host)

    def _connect_blocking(self) -> None:
        import dashboard_client
        import rtde_control
        import rtde_io
        import rtde_receive

        relink = self._link_lost or (self._receive is not None and not self._receive.isConnected())
        if relink:
            # Measured with 1.6.5: after a link loss RTDEReceiveInterface.reconnect() reports success but its
            # receive thread stays dead (stale data), and a reused RTDEControlInterface reconnects in a loop.
            # Build fresh ones; the old objects are retired, never destroyed (their teardown can crash).
            self._link_lost = True
            with self._control_lock:
                _retire(self._receive)
                _retire(self._control)
                self._receive = None
                self._control = None
        if self._receive is None:
            self._receive = rtde_receive.RTDEReceiveInterface(
                self.host, self.frequency_hz, self._variables, False, self._upper
            )
        with self._dash_lock:
            if self._dashboard is None:
                self._dashboard = dashboard_client.DashboardClient(self.host, self.dashboard_port)
            if relink or not self._dashboard.isConnected():
                # after a link loss the dashboard client still claims to be connected: reconnect it
                with contextlib.suppress(RuntimeError):
                    self._dashboard.disconnect()
                self._dashboard.connect()
        st = self._sample()
        # A controller in a protective stop refuses the control program: connect without uploading it, so
        # the cell can report the stop and recover on request instead of timing out here.
        can_run = st.robot_mode == ROBOT_MODE_RUNNING and not st.protective_stopped and not st.emergency_stopped
        with self._control_lock:
            if self._control is None:
                # Without the upload flag ur_rtde 1.6.5 waits up to a minute (holding the GIL: the whole daemon
                # freezes) for someone else's program to run, unless told not to wait: FLAG_NO_WAIT. The program
                # is uploaded later, by the explicit recovery (`recover_protective_stop`, `power_on`).
                flags = _FLAG_UPLOAD_SCRIPT if can_run else _FLAG_NO_WAIT
                flags |= _FLAG_UPPER_RANGE_REGISTERS if self._upper else 0
                self._control = rtde_control.RTDEControlInterface(self.host, self.frequency_hz, flags)
            elif not self._control.isConnected():
                self._control.reconnect()
            # ur_rtde's reconnect does not always leave the script running: re-upload (the known trap).
            if can_run and not self._control.isProgramRunning():
                self._control.reuploadScript()
        with self._io_lock:
            if self._io is None:
                self._io = rtde_io.RTDEIOInterface(self.host, False, self._upper)
            elif relink or not self._io.isConnected():
                # RTDEIOInterface never notices a dead link (it only writes), and disconnecting it then aborts
                # the process (it waits for a pause reply on a closed socket): reconnect it with the others.
                self._io.reconnect()
        if can_run:
            self._wait_blocking(self._script_running, 5.0, "control program did not start")
        self._link_lost = False

    async def close(self) -> None:
        """Disconnect every interface (each ur_rtde disconnect sleeps 0.5 s; they run in parallel)."""
        link_ok = self._receive is not None and self._receive.isConnected()

        def disc(obj: Any, lock: threading.Lock) -> None:
            if obj is None:
                return
            with lock:
                if obj is self._io_closing and not link_ok:
                    # ur_rtde 1.6.5's RTDEIOInterface aborts the process when it disconnects over a dead link
                    # (it waits for a pause reply): bring the link back first, or keep the object forever.
                    try:
                        obj.reconnect()
                    except RuntimeError:
                        _retire(obj)
                        return
                with contextlib.suppress(RuntimeError):
                    obj.disconnect()

        objs = [
            (self._control, self._control_lock),
            (self._io, self._io_lock),
            (self._receive, threading.Lock()),
            (self._dashboard, self._dash_lock),
        ]
        self._io_closing = self._io
        self._control = self._io = self._receive = self._dashboard = None
        await asyncio.gather(*(self._run(functools.partial(disc, o, lk)) for o, lk in objs))

    # --- state ----------------------------------------------------------------------------------------------------

    def _sample(self) -> ArmState:
        r = self._receive
        if r is None:
            raise RobotLinkLost("receive interface not connected", host=self.host)
        if not r.isConnected():
            self._link_lost = True
            raise RobotLinkLost("RTDE receive stream lost", host=self.host)
        # Each getter reads the newest packet, so fields can come from two packets. The runtime state is read
        # before the safety fields: a program seen stopped is then never paired with an older packet's normal
        # safety mode (a protective stop that ends the program read as a plain "program stopped").
        running = int(r.getRuntimeState()) == _RUNTIME_PLAYING
        bits = int(r.getSafetyStatusBits())
        safety = int(r.getSafetyMode())
        return ArmState(
            t_s=float(r.getTimestamp()),
            q=np.asarray(r.getActualQ(), dtype=float),
            qd=np.asarray(r.getActualQd(), dtype=float),
            tcp_pose=np.asarray(r.getActualTCPPose(), dtype=float),
            tcp_force=np.asarray(r.getActualTCPForce(), dtype=float),
            robot_mode=int(r.getRobotMode()),
            safety_mode=safety,
            protective_stopped=bool(bits & _PROTECTIVE_BIT) or safety == SAFETY_MODE_PROTECTIVE_STOP,
            emergency_stopped=bool(bits & _ESTOP_BITS) or safety in (6, 7),
            program_running=running,
            digital_out_bits=int(r.getActualDigitalOutputBits()),
            digital_in_bits=int(r.getActualDigitalInputBits()),
        )

    def state(self) -> ArmState:
        """The latest RTDE sample.

        Raises:
            RobotLinkLost: not connected or the stream died.
        """
        return self._sample()

    async def _progress(self) -> int:
        # The async progress register (output_int_register_2) is in the control interface's own recipe; the
        # receive interface refuses to read it. Value: progress while running, else (op id % 2) - 2. A pure
        # read of the interface's mutex-protected state cache, so it does not take the control lock (which
        # must stay free for stop()).
        c = self._control
        if c is None:
            raise RobotLinkLost("control interface not connected", host=self.host)
        try:
            return int(c.getAsyncOperationProgress())
        except RuntimeError as exc:
            raise RobotLinkLost(f"async progress: {exc}", host=self.host) from exc

    def _script_running(self) -> bool:
        """The control program runs as both the receive stream and the control interface's own stream see it.

        The control interface refuses a command at once (False, no message) while ITS latest package says
        STOPPED, whatever the receive stream says; the two streams are separate sockets read by separate
        threads, so after a (re)start one may see PLAYING milliseconds before the other. A read of the
        interface's state cache: no control lock (it must stay free for a stop).
        """
        if not self._sample().program_running:
            return False
        c = self._control
        try:
            return c is not None and bool(c.isProgramRunning())
        except RuntimeError as exc:
            raise RobotLinkLost(f"program state: {exc}", host=self.host) from exc

    def tool_digital_in(self, index: int) -> bool:
        """Tool digital input 0 or 1 from the latest sample.

        Raises:
            ValueError: index outside 0..1.
            RobotLinkLost: no stream.
        """
        return self._sample().tool_digital_in(index)

    # --- readiness and faults -------------------------------------------------------------------------------------

    def _raise_for_safety(self, st: ArmState, what: str) -> None:
        if st.emergency_stopped:
            raise EmergencyStop(f"{what}: emergency stop active", safety_mode=st.safety_mode)
        if st.protective_stopped:
            raise ProtectiveStop(f"{what}: protective stop", safety_mode=st.safety_mode)

    async def _ensure_ready(self, what: str) -> None:
        if not self._links_up():
            await self.connect()
        st = self._sample()
        self._raise_for_safety(st, what)
        if st.robot_mode != ROBOT_MODE_RUNNING:
            raise RobotNotReady(f"{what}: robot mode {st.robot_mode} (not RUNNING)", robot_mode=st.robot_mode)
        if not st.program_running:
            if not self._program_stopped_by_us:
                raise RobotNotReady(f"{what}: control program not running", runtime_state="stopped")
            # our own stop fallback ended the program: restart it (no safety event involved)
            await self._run(lambda: self._locked_control(lambda c: c.reuploadScript(), "reupload"))
            await self._wait(self._script_running, 5.0, "control program did not restart")
            self._program_stopped_by_us = False

    def _refused(self, what: str) -> CellFault:
        try:
            st = self._sample()
        except RobotLinkLost as exc:
            return exc
        try:
            self._raise_for_safety(st, what)
        except CellFault as exc:
            return exc
        if not st.program_running:
            return RobotNotReady(f"{what}: refused, control program not running")
        return RobotMotionFailed(f"{what}: refused by the controller")

    def _wait_blocking(self, cond: Callable[[], bool], timeout_s: float, why: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise RobotNotReady(why, timeout_s=timeout_s)
            time.sleep(0.005)

    async def _wait(self, cond: Callable[[], bool], timeout_s: float, why: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise RobotNotReady(why, timeout_s=timeout_s)
            await asyncio.sleep(0.005)

    # --- motions --------------------------------------------------------------------------------------------------

    async def move_joints(self, q: FloatArray, *, speed_rps: float, accel_rps2: float) -> None:
        """Joint move to q (leading axis at speed_rps / accel_rps2); returns when the arm is there.

        Raises:
            ValueError: malformed q or non-positive speed/acceleration.
            ProtectiveStop, EmergencyStop: the safety controller stopped the arm.
            RobotNotReady: not running / program not running.
            RobotMotionFailed: refused, stopped before the target, or timed out.
            RobotLinkLost: the link died.
        """
        target = _vector(q, 6, "q")
        v = _positive(speed_rps, "speed_rps")
        a = _positive(accel_rps2, "accel_rps2")

        def reached(st: ArmState) -> float:
            return float(np.max(np.abs(st.q - np.asarray(target))))

        await self._move("moveJ", lambda c: c.moveJ(target, v, a, True), reached, self.joint_tolerance_rad)

    async def move_linear(self, pose: FloatArray, *, speed_mps: float, accel_mps2: float) -> None:
        """Straight TCP move to a UR pose vector [x, y, z, rx, ry, rz]; returns when the arm is there.

        Raises:
            ValueError: malformed pose or non-positive speed/acceleration.
            ProtectiveStop, EmergencyStop, RobotNotReady, RobotMotionFailed, RobotLinkLost: as `move_joints`.
        """
        target = _vector(pose, 6, "pose")
        v = _positive(speed_mps, "speed_mps")
        a = _positive(accel_mps2, "accel_mps2")

        def reached(st: ArmState) -> float:
            return float(np.linalg.norm(st.tcp_pose[:3] - np.asarray(target[:3])))

        await self._move("moveL", lambda c: c.moveL(target, v, a, True), reached, self.linear_tolerance_m)

    async def move_path(self, moves: Sequence[PathMove]) -> None:
        """Consecutive moves as one motion (ur_rtde `movePath`: the control script runs them as movej / movel
        lines), blended where a move has a blend radius; returns when the arm is at the last move's q.

        The same command, progress and end judgement as a single move (`_move`): a stop, a halt, a cancellation, a
        protective stop and a link drop act on it as on `move_joints`. The waypoints are joint angles for both
        kinds (a linear move goes to their forward kinematics on the controller), so the arm's branch is the
        caller's; the client writes them with 6 significant digits (at most 5e-6 rad off; the end is judged
        within `joint_tolerance_rad`).

        Raises:
            ValueError: no moves, an unknown kind, malformed q, non-positive speed/acceleration, a negative blend
                radius, or a last move with one (the last waypoint is stopped at).
            ProtectiveStop, EmergencyStop, RobotNotReady, RobotMotionFailed, RobotLinkLost: as `move_joints`.
        """
        import rtde_control

        if not moves:
            raise ValueError("a path needs at least one move")
        checked: list[tuple[str, list[float], float, float, float]] = []
        for k, m in enumerate(moves):
            if m.kind not in ("joint", "linear"):
                raise ValueError(f"path move {k}: kind must be 'joint' or 'linear', got {m.kind!r}")
            blend = float(m.blend_m)
            if not (blend >= 0.0 and math.isfinite(blend)):
                raise ValueError(f"path move {k}: blend radius must be >= 0, got {m.blend_m!r}")
            q = _vector(m.q, 6, f"path move {k} q")
            checked.append((m.kind, q, _positive(m.speed, "speed"), _positive(m.accel, "accel"), blend))
        if checked[-1][4] != 0.0:
            raise ValueError(f"the last move of a path must have blend radius 0, got {checked[-1][4]}")
        target = checked[-1][1]

        def send(c: Any) -> bool:
            path = rtde_control.Path()
            for kind, q, v, a, r in checked:
                move_type = rtde_control.PathEntry.MoveJ if kind == "joint" else rtde_control.PathEntry.MoveL
                path.addEntry(rtde_control.PathEntry(move_type, rtde_control.PathEntry.PositionJoints, [*q, v, a, r]))
            return bool(c.movePath(path, True))

        def reached(st: ArmState) -> float:
            return float(np.max(np.abs(st.q - np.asarray(target))))

        await self._move("movePath", send, reached, self.joint_tolerance_rad, stall_target=target)

    async def _move(
        self,
        what: str,
        send: Callable[[Any], bool],
        error_of: Callable[[ArmState], float],
        tol: float,
        stall_target: Sequence[float] | None = None,
    ) -> None:
        await self._ensure_ready(what)
        before = await self._progress()
        since_ns = time.monotonic_ns()
        try:
            # A cancellation can land while the worker thread is handing the command over, or after the
            # controller took it but before this coroutine resumed: the arm may be moving either way.
            ok = await self._run(lambda: self._sent_motion(send, what))
            if not ok:
                raise self._refused(what)
            await self._await_motion(
                what,
                before,
                since_ns,
                lambda st: error_of(st) <= tol and float(np.max(np.abs(st.qd))) < 1e-3,
                stall_target=stall_target,
            )
        except asyncio.CancelledError:
            # a cancelled motion must not keep the arm moving
            with contextlib.suppress(CellFault):
                await asyncio.shield(self.stop())
            raise
        # The control interface's stream (progress register) and the receive stream are separate sockets:
        # give the receive stream time to catch up before judging where the arm ended (`catch_up_over`).
        t0 = advanced_at = time.monotonic()
        rest_from: float | None = None  # controller time of the first sample of the current rest
        last_t: float | None = None
        while True:
            st = self._sample()
            self._raise_for_safety(st, what)
            err = error_of(st)
            moving = float(np.max(np.abs(st.qd))) >= 1e-3
            if err <= tol and not moving:
                return
            now = time.monotonic()
            if last_t is None or st.t_s > last_t:
                last_t, advanced_at = st.t_s, now
            rest_from = None if moving else (st.t_s if rest_from is None else rest_from)
            rest_s = 0.0 if rest_from is None else st.t_s - rest_from
            if catch_up_over(now - t0, rest_s, now - advanced_at, moving):
                break
            await asyncio.sleep(self.poll_period_s)
        if not st.program_running:
            raise RobotMotionFailed(f"{what}: control program stopped during the motion", error=err)
        if moving:
            raise RobotMotionFailed(
                f"{what}: reported done, but the arm still shown moving {err:.4g} from the target after "
                f"{CATCH_UP_CAP_S:g} s (receive stream behind or stalled)",
                error=err,
            )
        raise RobotMotionFailed(f"{what}: stopped {err:.4g} from the target", error=err)

    async def _await_motion(
        self,
        what: str,
        before: int,
        since_ns: int,
        arrived: Callable[[ArmState], bool] | None = None,
        *,
        stall_target: Sequence[float] | None = None,
    ) -> None:
        """Wait until the controller reports the motion done (`arrived`: or the arm at rest at its target).

        With `stall_target` (a path's last waypoint): the arm at rest short of it for `PATH_STALL_REST_S` of
        controller time, the program running, is a stalled path: stopped and failed at once (RobotMotionFailed,
        where it stands and where it was going), whatever the progress register shows, instead of waiting for
        `motion_timeout_s`.
        """
        deadline = time.monotonic() + self.motion_timeout_s
        seen_running = False
        rest_from: float | None = None  # controller time of the first sample of the current rest
        stopped_from: float | None = None  # controller time of the first "not running" sample before our op ran
        while True:
            try:
                st = self._sample()
            except RobotLinkLost:
                with contextlib.suppress(RobotLinkLost):
                    await self.connect()
                    raise RobotMotionFailed(f"{what}: RTDE link dropped during the motion (reconnected)") from None
                raise
            self._raise_for_safety(st, what)
            if not st.program_running:
                # A path's script restart (`SCRIPT_RESTART_GRACE_S`) until our op was seen running, else at once.
                stopped_from = st.t_s if stopped_from is None else stopped_from
                if seen_running or stall_target is None or st.t_s - stopped_from >= SCRIPT_RESTART_GRACE_S:
                    raise RobotMotionFailed(f"{what}: control program stopped during the motion")
                if time.monotonic() > deadline:
                    raise RobotMotionFailed(f"{what}: control program not running after {self.motion_timeout_s} s")
                await asyncio.sleep(self.poll_period_s)
                continue
            progress = await self._progress()
            # done: not running, and the op id parity moved on (the controller started and ended our op), or our
            # op was seen running, or a stop went out since it was sent (an asynchronous stopJ is an op of its
            # own: it replaces ours and moves the parity on once more)
            stopped = self._stop_sent_ns >= since_ns
            if progress < 0 and (before >= 0 or progress != before or seen_running or stopped):
                return
            # A path's op moves the id parity on twice (the script's move thread signals the start, then the path's
            # first `signal_async_progress(0)` does again), so its end looks like "not started" to the parity test
            # above; a poll that never saw it running (a loop stalled for the whole path) would wait for the
            # timeout. Not running with the arm at rest at the target is done too.
            if progress < 0 and arrived is not None and arrived(st):
                return
            seen_running = seen_running or progress >= 0
            if stall_target is not None and arrived is not None and not arrived(st):
                at_rest = float(np.max(np.abs(st.qd))) < 1e-3
                rest_from = None if not at_rest else (st.t_s if rest_from is None else rest_from)
                if rest_from is not None and st.t_s - rest_from >= PATH_STALL_REST_S:
                    with contextlib.suppress(CellFault):
                        await self.stop()
                    to = np.asarray(stall_target, dtype=float)
                    err = float(np.max(np.abs(st.q - to)))
                    raise RobotMotionFailed(
                        f"{what}: stalled {err:.4g} rad short of its last waypoint (at rest "
                        f"{st.t_s - rest_from:.2f} s, program running): at {np.round(st.q, 4).tolist()}, going to "
                        f"{np.round(to, 4).tolist()}",
                        error=err,
                        q=str(np.round(st.q, 5).tolist()),  # strings: a fault's context crosses a process as is
                        target=str(np.round(to, 5).tolist()),
                    )
            if time.monotonic() > deadline:
                with contextlib.suppress(CellFault):
                    await self.stop()
                raise RobotMotionFailed(f"{what}: not done after {self.motion_timeout_s} s")
            await asyncio.sleep(self.poll_period_s)

    async def stop(self, decel_rps2: float = 2.0) -> None:
        """Decelerate to a stop (stopJ) and return when the arm stands still; falls back to the dashboard `stop`
        when the control link is busy. A stop already being sent by another caller is waited for, not repeated.

        Raises:
            ValueError: non-positive deceleration.
            RobotLinkLost: neither the control interface nor the dashboard could send the stop.
        """
        a = _positive(decel_rps2, "decel_rps2")
        await self._run(lambda: self._stop_blocking(a))

    def stop_now(self, decel_rps2: float = 2.0) -> None:
        """Send the stop from the calling thread and return once it is sent (no wait for the arm to stand still).

        For a caller outside the event loop that must not wait for it (the PLC's HALT watch thread);
        thread-safe. Never waits on a lock when a stop is already in flight: it returns at once, the stop being
        sent is the same stop. `stop()` is the awaitable form that also waits for standstill.

        Raises:
            ValueError: non-positive deceleration.
            RobotLinkLost: neither the control interface nor the dashboard could send the stop.
        """
        a = _positive(decel_rps2, "decel_rps2")
        if not self._stop_lock.acquire(blocking=False):
            return  # a stop is on its way this moment
        try:
            self._send_stop(a)
        finally:
            self._stop_lock.release()

    def _stop_blocking(self, decel: float) -> None:
        t_call = time.monotonic_ns()
        with self._stop_lock:  # in a worker thread: waiting here for a stop in flight blocks no one
            # a stop that went out since this call began, with no motion command after it, is this stop
            if not (self._stop_sent_ns >= t_call and self._stop_sent_ns > self._motion_sent_ns):
                self._send_stop(decel)
        # return once the arm stands still (the dashboard path ends the program; the arm still decelerates)
        deadline = time.monotonic() + 10.0
        with contextlib.suppress(RobotLinkLost):
            while float(np.max(np.abs(self._sample().qd))) > 1e-4 and time.monotonic() < deadline:
                time.sleep(0.004)

    def _send_stop(self, decel: float) -> None:
        """Send one stop; the caller holds `_stop_lock`.

        Always the asynchronous stopJ: the control lock is free again as soon as the controller has the command
        (a synchronous one holds it for the whole deceleration, so any other stop or command behind it waited
        and the stop fell back to the dashboard's `stop`, which ends the program).
        """
        if self._control_lock.acquire(timeout=0.2):
            try:
                c = self._control
                if c is not None and c.isConnected() and c.isProgramRunning():
                    try:
                        c.stopJ(decel, True)  # returns None in 1.6.5: nothing to check
                        self._stop_sent_ns = time.monotonic_ns()
                        return
                    except RuntimeError:
                        pass  # fall through to the dashboard
                elif c is not None and c.isConnected():
                    # program not running: the arm is not under script control; nothing moves it
                    with contextlib.suppress(RobotLinkLost):
                        if float(np.max(np.abs(self._sample().qd))) < 1e-4:
                            self._stop_sent_ns = time.monotonic_ns()
                            return
            finally:
                self._control_lock.release()
        reply = self._dash_call(lambda d: d.stop(), "stop")
        self._stop_sent_ns = time.monotonic_ns()
        self._program_stopped_by_us = True
        del reply

    # --- I/O, TCP, kinematics, recovery -----------------------------------------------------------------------

    async def set_digital_out(self, index: int, value: bool) -> None:
        """Set DO `index` (0-7 standard, 8-15 configurable, 16-17 tool) and wait until the controller reports it.

        Raises:
            ValueError: index outside 0..17.
            RobotLinkLost: IO link down or the output did not show up in time.
        """
        if not 0 <= index <= 17:
            raise ValueError(f"digital output index must be 0..17, got {index}")
        if not self._links_up():
            await self.connect()
        val = bool(value)

        def send() -> bool:
            with self._io_lock:
                io = self._io
                if io is None:
                    raise RobotLinkLost("IO interface not connected", host=self.host)
                try:
                    if index < 8:
                        return bool(io.setStandardDigitalOut(index, val))
                    if index < 16:
                        return bool(io.setConfigurableDigitalOut(index - 8, val))
                    return bool(io.setToolDigitalOut(index - 16, val))
                except RuntimeError as exc:
                    raise RobotLinkLost(f"set_digital_out {index}: {exc}", host=self.host) from exc

        if not await self._run(send):
            raise RobotLinkLost(f"set_digital_out {index}: refused by the IO interface", host=self.host)
        try:
            await self._wait(lambda: self._sample().digital_out(index) == val, self.io_confirm_timeout_s, "")
        except RobotNotReady:
            raise RobotLinkLost(
                f"digital output {index} not reported {val} within {self.io_confirm_timeout_s} s", host=self.host
            ) from None

    async def set_tcp(self, pose: FloatArray) -> None:
        """Set the controller's active TCP (flange-frame pose vector).

        Raises:
            ValueError: malformed pose.
            RobotNotReady, ProtectiveStop, RobotLinkLost: the program cannot take the command.
        """
        tcp = _vector(pose, 6, "tcp pose")
        await self._ensure_ready("setTcp")
        if not await self._run(lambda: self._locked_control(lambda c: c.setTcp(tcp), "setTcp")):
            raise self._refused("setTcp")
        self._tcp = tcp

    async def forward_kinematics(self, q: FloatArray) -> FloatArray:
        """The controller's TCP pose for q (its nominal model, the active TCP).

        Raises:
            ValueError: malformed q.
            RobotNotReady, ProtectiveStop, RobotLinkLost: the program cannot take the command.
        """
        qq = _vector(q, 6, "q")
        await self._ensure_ready("getForwardKinematics")
        # pass the TCP explicitly: without it the script reads stale argument registers (ur_rtde quirk)
        pose = await self._run(
            lambda: self._locked_control(lambda c: c.getForwardKinematics(qq, list(self._tcp)), "FK")
        )
        if len(pose) != 6:
            raise self._refused("getForwardKinematics")
        return np.asarray(pose, dtype=float)

    async def power_on(self) -> None:
        """Power the arm on and release its brakes on the dashboard, then start the control program.

        Only on an explicit request (the operator's RESET): after a power loss or an emergency stop a UR arm
        stays powered off until told otherwise. Each step is confirmed from the receive stream (the dashboard
        answers at once, long before the joints have booted); a safety stop meanwhile aborts with its fault.

        Raises:
            EmergencyStop, ProtectiveStop: the safety system holds a stop (never overridden from here).
            RobotNotReady: the controller did not power on or release the brakes in time, or the program did
                not start.
            RobotLinkLost: no link.
        """
        if not self._links_up():
            await self.connect()
        st = self._sample()
        self._raise_for_safety(st, "power on")
        if st.robot_mode in (ROBOT_MODE_POWER_OFF, ROBOT_MODE_POWER_ON):
            if st.robot_mode == ROBOT_MODE_POWER_OFF:
                await self._run(lambda: self._dash_call(lambda d: d.powerOn(), "power on"))
            await self._wait_mode({ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING}, "power on")
            st = self._sample()
        if st.robot_mode == ROBOT_MODE_IDLE:
            await self._run(lambda: self._dash_call(lambda d: d.brakeRelease(), "brake release"))
            await self._wait_mode({ROBOT_MODE_RUNNING}, "brake release")
        elif st.robot_mode != ROBOT_MODE_RUNNING:
            raise RobotNotReady(f"power on: robot mode {st.robot_mode} cannot be powered on", robot_mode=st.robot_mode)
        if not self._sample().program_running:
            await self._run(lambda: self._locked_control(lambda c: c.reuploadScript(), "reuploadScript"))
            await self._wait(
                self._script_running,
                self.recover_timeout_s,
                "control program did not start after power on",
            )
        self._program_stopped_by_us = False

    async def _wait_mode(self, modes: set[int], what: str) -> None:
        deadline = time.monotonic() + self.power_on_timeout_s
        while True:
            st = self._sample()
            self._raise_for_safety(st, what)
            if st.robot_mode in modes:
                return
            if time.monotonic() > deadline:
                raise RobotNotReady(
                    f"{what}: robot mode {st.robot_mode} after {self.power_on_timeout_s} s", robot_mode=st.robot_mode
                )
            await asyncio.sleep(0.02)

    async def recover_protective_stop(self) -> None:
        """Unlock a protective stop on the dashboard, then re-upload and start the control program.

        Raises:
            EmergencyStop: an emergency stop is active (not recoverable from here).
            RobotNotReady: the controller refused the unlock or the program did not start.
            RobotLinkLost: no link.
        """
        if not self._links_up():
            await self.connect()
        st = self._sample()
        if st.emergency_stopped:
            raise EmergencyStop("cannot recover: emergency stop active", safety_mode=st.safety_mode)
        if st.protective_stopped:
            try:
                await self._run(lambda: self._dash_call(lambda d: d.unlockProtectiveStop(), "unlock protective stop"))
            except RobotLinkLost as exc:
                if "Unlock protective stop failure" in str(exc):
                    raise RobotNotReady(str(exc)) from exc
                raise
            await self._wait(
                lambda: not self._sample().protective_stopped,
                self.recover_timeout_s,
                "protective stop did not clear after unlock",
            )
            with contextlib.suppress(RobotLinkLost):
                await self._run(lambda: self._dash_call(lambda d: d.closeSafetyPopup(), "close safety popup"))
        if not self._sample().program_running:
            await self._run(lambda: self._locked_control(lambda c: c.reuploadScript(), "reuploadScript"))
            await self._wait(
                self._script_running,
                self.recover_timeout_s,
                "control program did not start after recovery",
            )
        self._program_stopped_by_us = False
