"""PLC HALT during a robot motion stops the robot and faults the cell with PlcHalt (issue 9).

The twin and the production daemon run as separate processes on a free loopback address (`bench.halt_latency`'s
rig): the HALT goes over Modbus from the PLC simulator to the daemon, the stop over RTDE from ur_rtde to the UR
emulator. The checks are on behaviour only (waits are bounded, no latency is asserted): a stop command arrives,
the arm stands still, the cell reports fault 4, stays still and refuses RESET while HALT is held, and accepts it
once HALT is released.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bench.halt_latency import HaltRig
from cellctl.faults import PlcHalt
from cellctl.fsm import State

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(180)]


def test_halt_during_motion_stops_the_robot_and_faults_the_cell(tmp_path: Path) -> None:
    with HaltRig(tmp_path, speed=2.0) as rig:
        rig.wait_state({int(State.IDLE)}, 120.0)
        assert rig.press("start")
        st, ur = rig.wait_moving(60.0)
        assert int(st["state_code"]) != State.FAULT and ur["moving"]

        pressed = rig.press("halt")
        stop = rig.first_stop_after(int(pressed["pressed_mono_ns"]), timeout_s=5.0)
        assert stop is not None, "no stop command reached the robot after HALT"

        still = rig.wait_still(10.0)
        assert not still["moving"] and still["qd_max_rps"] <= 1e-4
        st = rig.wait_state({int(State.FAULT)}, 10.0)
        assert int(st["fault_code"]) == PlcHalt.code == 4
        # The first stop went out from the PLC driver's HALT watch thread, not behind the event loop.
        assert "stop sent from the HALT watch" in (tmp_path / "daemon.log").read_text()

        # HALT held: the arm stays still and a RESET is refused.
        rig.press("reset")
        time.sleep(1.0)
        st, ur = rig.status(), rig.ur()
        assert int(st["state_code"]) == State.FAULT and int(st["fault_code"]) == 4
        assert not ur["moving"] and ur["qd_max_rps"] <= 1e-4

        # Released: the next RESET is accepted and the cell leaves fault.
        rig.press("release_halt")
        time.sleep(0.1)
        rig.press("reset")
        st = rig.wait_state({int(s) for s in State if s is not State.FAULT}, 10.0)
        assert int(st["fault_code"]) == 0
