"""`RtdeRobotArm._await_motion` across a path's script restart: ur_rtde's movePath stops the control script and
uploads it again, so the receive stream can show the program not running after the path was handed over. That gap
is waited out (`SCRIPT_RESTART_GRACE_S`, controller time) before the path has run; a program that stops after it ran,
a single move's stopped program, or a gap longer than the grace still fail the motion."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import numpy as np
import pytest

from cellctl.faults import RobotMotionFailed
from drivers.robot.interface import ArmState
from drivers.robot.rtde import SCRIPT_RESTART_GRACE_S, RtdeRobotArm

TARGET = np.zeros(6)


def _state(t: float, running: bool, q: np.ndarray = TARGET) -> ArmState:
    z = np.zeros(6)
    return ArmState(
        t_s=t,
        q=q,
        qd=z,
        tcp_pose=z,
        tcp_force=z,
        robot_mode=7,
        safety_mode=1,
        protective_stopped=False,
        emergency_stopped=False,
        program_running=running,
        digital_out_bits=0,
        digital_in_bits=0,
    )


class _Scripted(RtdeRobotArm):
    """The driver's wait on a scripted receive stream and progress register (no controller behind it)."""

    def __init__(self, samples: list[tuple[ArmState, int]]) -> None:
        super().__init__("127.0.0.1", poll_period_s=0.001, motion_timeout_s=5.0)
        self._script: Iterator[tuple[ArmState, int]] = iter(samples)
        self._now: tuple[ArmState, int] = samples[0]

    def _sample(self) -> ArmState:
        self._now = next(self._script, self._now)  # the last sample repeats (a stream that stopped changing)
        return self._now[0]

    async def _progress(self) -> int:
        return self._now[1]

    async def stop(self, decel_rps2: float = 2.0) -> None:
        return None


def _wait(arm: _Scripted, path: bool) -> None:
    def arrived(st: ArmState) -> bool:
        return float(np.max(np.abs(st.q - TARGET))) < 1e-3

    asyncio.run(arm._await_motion("movePath", -2, 0, arrived, stall_target=TARGET if path else None))


AWAY = np.full(6, 0.5)


def test_a_paths_script_restart_is_waited_out_and_the_path_then_judged_as_ever() -> None:
    gap = [(_state(0.002 * k, False, AWAY), -2) for k in range(20)]  # 40 ms without a program
    ran = [(_state(0.04 + 0.002 * k, True, AWAY), 0) for k in range(10)] + [(_state(0.1, True), -1)]
    _wait(_Scripted(gap + ran), path=True)  # no fault: the path ran and ended at its target


def test_a_program_not_running_longer_than_the_grace_fails_the_path() -> None:
    n = int(SCRIPT_RESTART_GRACE_S / 0.01) + 2
    gap = [(_state(0.01 * k, False, AWAY), -2) for k in range(n)]
    with pytest.raises(RobotMotionFailed, match="control program stopped"):
        _wait(_Scripted(gap), path=True)


def test_a_program_that_stops_after_the_path_ran_fails_it_at_once() -> None:
    ran = [(_state(0.002 * k, True, AWAY), 0) for k in range(5)]
    stop = [(_state(0.01 + 0.002 * k, False, AWAY), -1) for k in range(3)]  # 6 ms: far inside the grace
    with pytest.raises(RobotMotionFailed, match="control program stopped"):
        _wait(_Scripted(ran + stop), path=True)


def test_a_single_moves_stopped_program_fails_it_at_once() -> None:
    with pytest.raises(RobotMotionFailed, match="control program stopped"):
        _wait(_Scripted([(_state(0.0, False, AWAY), -2), (_state(0.002, True), 0)]), path=False)
