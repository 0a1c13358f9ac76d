"""Halt, then reset, many times: the real ur_rtde client against the UR emulator, as the daemon does it.

Issue 9: after halts ur_rtde printed "RTDE control script is not running!" and 2-6 % of the resets after a halt
ended in fault 12 "moveJ refused". Cause: of the two or three stops a halt sends (the HALT watch thread's
`stop_now`, the daemon's `stop()`, the cancelled motion's own `stop()`), the first synchronous stopJ held the
control lock for the whole deceleration, the next one gave up on the lock after 0.2 s and took the dashboard
`stop`, which ends the control program (the waiting stopJ then printed the message). The reset re-uploaded the
program and waited for PLAYING on the receive stream; the control interface's own stream, read by another
thread, can trail it, and a moveJ sent in between is refused without a word. The emulator's
`control_stream_lag_s` makes that trailing stream deterministic (what a loaded client machine does to it).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from cellctl.faults import CellFault
from cellctl.twin.ur_emulator import HOME_Q
from cellctl.twin.ur_emulator_process import UrEmulatorProcess, free_loopback_host

pytest.importorskip("rtde_control")

HALTS = 6
LAG_S = 0.03


@pytest.fixture(scope="module")
def emulator() -> Iterator[UrEmulatorProcess]:
    proc = UrEmulatorProcess(host=free_loopback_host(), speed=2.0)
    proc.start()
    yield proc
    proc.stop()


async def _halt(arm: object, move: asyncio.Task[None]) -> None:
    """The daemon's halt: the watch thread's stop_now, the loop's stop(), the handler (the move) cancelled."""
    from drivers.robot.rtde import RtdeRobotArm

    assert isinstance(arm, RtdeRobotArm)
    errors: list[BaseException] = []

    def watch() -> None:
        try:
            arm.stop_now()
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=watch)
    thread.start()
    stopping = asyncio.ensure_future(asyncio.wait_for(arm.stop(), 5.0))
    await asyncio.sleep(0)
    move.cancel()
    with contextlib.suppress(asyncio.CancelledError, CellFault):
        await move
    await stopping
    thread.join(5.0)
    assert not errors, errors


async def _reset_and_home(arm: object, home: np.ndarray) -> None:
    """What `states/home.py` does on the operator's RESET: recover what needs it, then the move home."""
    from drivers.robot.rtde import RtdeRobotArm

    assert isinstance(arm, RtdeRobotArm)
    await arm.connect()
    st = arm.state()
    if st.protective_stopped or not st.program_running:
        await arm.recover_protective_stop()
    await arm.move_joints(home, speed_rps=3.0, accel_rps2=10.0)


async def test_halt_then_reset_repeatedly_keeps_the_program_and_homes(
    emulator: UrEmulatorProcess, capfd: pytest.CaptureFixture[str]
) -> None:
    from drivers.robot.rtde import RtdeRobotArm

    arm = RtdeRobotArm(emulator.host, motion_timeout_s=30.0)
    home = np.asarray(HOME_Q, dtype=float)
    await arm.connect()
    emulator.set("control_stream_lag_s", LAG_S)
    failures: list[str] = []
    try:
        await arm.move_joints(home, speed_rps=3.0, accel_rps2=10.0)
        started = len([e for e in emulator.get("events") if e[1] == "control script started"])
        for i in range(HALTS):
            sign = 1.0 if i % 2 == 0 else -1.0
            target = home + sign * 0.6 * np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            move = asyncio.ensure_future(arm.move_joints(target, speed_rps=0.8, accel_rps2=4.0))
            # halt in mid-motion: wait until the arm really moves
            for _ in range(500):
                if float(np.max(np.abs(arm.state().qd))) > 0.05:
                    break
                await asyncio.sleep(0.004)
            await _halt(arm, move)
            assert float(np.max(np.abs(arm.state().qd))) < 1e-3, "the arm still moves after the halt"
            try:
                await _reset_and_home(arm, home)
            except CellFault as exc:
                failures.append(f"halt {i}: reset then home failed with {exc.code} {exc.message}")
                with contextlib.suppress(CellFault):  # let the next round start from home
                    emulator.set("control_stream_lag_s", 0.0)
                    await _reset_and_home(arm, home)
                    emulator.set("control_stream_lag_s", LAG_S)
        events = [e[1] for e in emulator.get("events")]
    finally:
        emulator.set("control_stream_lag_s", 0.0)
        await arm.close()
    printed = capfd.readouterr()
    assert not failures, failures
    # a halt is a stop of the motion, not of the control program
    assert len([e for e in events if e == "control script started"]) == started, events[-12:]
    assert "control script is not running" not in printed.out + printed.err


async def test_a_restarted_program_takes_the_next_move_though_the_control_stream_trails(
    emulator: UrEmulatorProcess,
) -> None:
    # A protective stop ends the program; its recovery re-uploads it. The first move after must not be sent
    # before the control interface itself sees the program run.
    from drivers.robot.rtde import RtdeRobotArm

    arm = RtdeRobotArm(emulator.host, motion_timeout_s=30.0)
    home = np.asarray(HOME_Q, dtype=float)
    await arm.connect()
    try:
        await arm.move_joints(home, speed_rps=3.0, accel_rps2=10.0)
        emulator.set("control_stream_lag_s", LAG_S)
        for i in range(3):
            emulator.trigger_protective_stop(f"test {i}")
            for _ in range(500):
                if arm.state().protective_stopped:
                    break
                await asyncio.sleep(0.004)
            await arm.recover_protective_stop()
            await arm.move_joints(home + 0.05 * (i + 1), speed_rps=3.0, accel_rps2=10.0)
    finally:
        emulator.set("control_stream_lag_s", 0.0)
        await arm.close()


async def test_stop_now_does_not_wait_behind_a_stop_in_flight(emulator: UrEmulatorProcess) -> None:
    # A stop being sent holds the stop lock (and, while it hands the command over, the control lock): a second
    # caller from the HALT watch must return at once, neither queue behind it nor take the dashboard's `stop`.
    from drivers.robot.rtde import RtdeRobotArm

    arm = RtdeRobotArm(emulator.host, motion_timeout_s=30.0)
    await arm.connect()
    try:
        stops_before = len(emulator.get("stop_commands"))
        released = threading.Event()

        def in_flight() -> None:
            with arm._stop_lock, arm._control_lock:
                released.wait(10.0)

        holder = threading.Thread(target=in_flight)
        holder.start()
        try:
            caller = threading.Thread(target=arm.stop_now)
            caller.start()
            caller.join(5.0)  # bounded: a caller that waited would still be blocked here
            assert not caller.is_alive(), "stop_now waited behind the stop in flight"
        finally:
            released.set()
            holder.join(5.0)
        assert len(emulator.get("stop_commands")) == stops_before  # nothing sent twice, no dashboard stop
        assert arm.state().program_running
    finally:
        await arm.close()
