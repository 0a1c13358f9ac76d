"""`RtdeArmProcess` beyond the `RobotArm` contract: what the child process is for.

A flapping link (every connection closed every 50 ms for 2 s, the twin's `rtde_drop`) makes ur_rtde 1.6.5's
control interface reconnect from its own receive thread and multiply that thread: in-process it can take the
whole daemon down with SIGSEGV. Here the caller must hear `RobotLinkLost` at once, keep running, and get a
working arm from the next `connect()`. The emulator runs in a child process on its own loopback address.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from collections.abc import AsyncIterator, Iterator

import numpy as np
import pytest
import pytest_asyncio

from cellctl.faults import RobotLinkLost, RobotMotionFailed
from cellctl.twin.ur_emulator import HOME_Q
from cellctl.twin.ur_emulator_process import UrEmulatorProcess, free_loopback_host
from drivers.robot.rtde_process import RtdeArmProcess

pytest.importorskip("rtde_control")
pytestmark = pytest.mark.asyncio(loop_scope="module")


@pytest.fixture(scope="module")
def emulator() -> Iterator[UrEmulatorProcess]:
    proc = UrEmulatorProcess(host=free_loopback_host(), speed=5.0)
    proc.start()
    yield proc
    proc.stop()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def arm(emulator: UrEmulatorProcess) -> AsyncIterator[RtdeArmProcess]:
    a = RtdeArmProcess(emulator.host, reconnect_attempts=4, reconnect_backoff_s=0.2, motion_timeout_s=30.0)
    await a.connect()
    try:
        yield a
    finally:
        await a.close()


def _flap(emu: UrEmulatorProcess, seconds: float, period_s: float = 0.05) -> threading.Thread:
    def run() -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            emu.drop_connections(0.0)
            time.sleep(period_s)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


async def _long_move(arm: RtdeArmProcess, emu: UrEmulatorProcess) -> asyncio.Task[None]:
    await arm.connect()
    await arm.recover_protective_stop()
    await arm.move_joints(np.asarray(HOME_Q), speed_rps=3.0, accel_rps2=10.0)
    q1 = np.asarray(HOME_Q)
    q1[0] += 2.0
    move = asyncio.ensure_future(arm.move_joints(q1, speed_rps=0.3, accel_rps2=1.0))
    deadline = time.monotonic() + 5.0
    while not emu.get("moving"):
        assert time.monotonic() < deadline
        await asyncio.sleep(0.005)
    return move


async def _usable_again(arm: RtdeArmProcess, emu: UrEmulatorProcess, pid_before: int | None) -> None:
    await arm.connect()
    assert arm.child_pid is not None and arm.child_pid != pid_before  # a fresh child, never the lost one
    await arm.recover_protective_stop()
    q = np.asarray(HOME_Q)
    q[5] += 0.2
    await arm.move_joints(q, speed_rps=2.0, accel_rps2=5.0)
    np.testing.assert_allclose(emu.q, q, atol=1e-12)
    await arm.set_digital_out(1, True)
    await arm.set_digital_out(1, False)


@pytest.mark.parametrize("round_", range(3))
async def test_flapping_link_fails_the_motion_at_once_and_a_fresh_child_takes_over(
    arm: RtdeArmProcess, emulator: UrEmulatorProcess, round_: int
) -> None:
    move = await _long_move(arm, emulator)
    pid = arm.child_pid
    flapping = _flap(emulator, 2.0)
    with pytest.raises(RobotLinkLost):
        await move
    assert flapping.is_alive()  # heard during the outage: not after the link came back, nor the motion's end
    with pytest.raises(RobotLinkLost):
        arm.state()
    with pytest.raises(RobotLinkLost):  # a lost child takes no motion
        await arm.move_joints(np.asarray(HOME_Q), speed_rps=1.0, accel_rps2=1.0)
    await asyncio.to_thread(flapping.join)
    await _usable_again(arm, emulator, pid)


async def test_killed_child_is_a_link_loss_then_connect_recovers(
    arm: RtdeArmProcess, emulator: UrEmulatorProcess
) -> None:
    move = await _long_move(arm, emulator)
    pid = arm.child_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)  # what a segfault in ur_rtde looks like from here
    with pytest.raises(RobotLinkLost, match="ended"):
        await move
    with pytest.raises(RobotLinkLost):
        arm.state()
    with pytest.raises(RobotLinkLost):
        arm.stop_now()
    await _usable_again(arm, emulator, pid)


async def test_stop_now_from_another_thread_stops_the_motion(arm: RtdeArmProcess, emulator: UrEmulatorProcess) -> None:
    move = await _long_move(arm, emulator)
    seen_before = list(emulator.get("commands_seen"))
    await asyncio.to_thread(arm.stop_now, 3.0)
    with pytest.raises(RobotMotionFailed, match="from the target"):
        await move
    assert not emulator.get("moving")
    assert len(emulator.get("commands_seen")) > len(seen_before) and 34 in emulator.get("commands_seen")  # stopJ
    with pytest.raises(ValueError):
        arm.stop_now(0.0)


async def test_quiet_child_is_a_lost_stream(arm: RtdeArmProcess, emulator: UrEmulatorProcess) -> None:
    await arm.connect()
    arm.state()
    pid = arm.child_pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # hung: alive but silent
    try:
        deadline = time.monotonic() + arm.state_stale_s + 2.0
        while True:
            try:
                arm.state()
            except RobotLinkLost as exc:
                assert "no word" in str(exc)
                break
            assert time.monotonic() < deadline
            await asyncio.sleep(0.02)
    finally:
        os.kill(pid, signal.SIGCONT)


async def test_unstarted_and_closed_arms_refuse_with_link_lost(emulator: UrEmulatorProcess) -> None:
    a = RtdeArmProcess(emulator.host)
    with pytest.raises(RobotLinkLost):
        a.state()
    with pytest.raises(RobotLinkLost):
        await a.move_joints(np.asarray(HOME_Q), speed_rps=1.0, accel_rps2=1.0)
    await a.close()  # nothing to close: fine
    with pytest.raises(ValueError):
        RtdeArmProcess(emulator.host, frequency_hz=900.0)  # the driver's own checks, at construction
    with pytest.raises(ValueError):
        RtdeArmProcess(emulator.host, state_stale_s=0.0)


async def test_the_stop_thread_runs_at_the_nice_value_asked_for() -> None:
    emu = UrEmulatorProcess(host=free_loopback_host(), speed=5.0)  # its own: one control client per controller
    emu.start()
    a = RtdeArmProcess(emu.host, stop_nice=7)  # raising nice needs no privilege; -10 needs RLIMIT_NICE
    try:
        await a.connect()
        pid = a.child_pid
        assert pid is not None
        nice = {int(t): os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        assert sorted(nice.values()).count(7) == 1, nice  # that one thread, the rest as they were
        assert nice[pid] == os.getpriority(os.PRIO_PROCESS, os.getpid())
    finally:
        await a.close()
        emu.stop()
