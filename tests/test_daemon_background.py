"""Background work (the next layer's scan started during place): its fault surfaces in laser_scan as itself, and
a halt, a fault or leaving for another state cancels it. The arm motion meter counts only a moving arm."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cellctl import activity
from cellctl.context import CellContext, Devices, StateHandler
from cellctl.daemon import Daemon, moving_share
from cellctl.faults import CameraTimeout, PlcHalt
from cellctl.fsm import State
from cellctl.settings import Settings
from states import background
from states.laser_scan import PRESCAN, LaserScan


@dataclass
class _Arm:
    q: tuple[float, ...] = (0.0,) * 6
    qd: tuple[float, ...] = (0.0,) * 6


class _Robot:
    def __init__(self) -> None:
        self.stops = 0
        self.arm = _Arm()

    async def stop(self) -> None:
        self.stops += 1

    def state(self) -> _Arm:
        return self.arm


@dataclass
class _Survey:
    corner_m: tuple[float, float, float] = (0.85, -0.30, 0.204)
    yaw_rad: float = 0.0


def _daemon(tmp_path: Path, *handlers: StateHandler) -> Daemon:
    settings = Settings.model_validate({"cell": {"state_dir": str(tmp_path / "state")}})
    devices = Devices(robot=_Robot(), plc=None, cameras={}, ptu=None, laser=None)
    return Daemon(settings, devices, {h.state: h for h in handlers})


async def _forever() -> None:
    await asyncio.sleep(3600)


class _PlaceStartsScan(StateHandler):
    """Starts background work, then waits for the outfeed (forever)."""

    state = State.PLACE
    timeout_s = 60.0

    def __init__(self) -> None:
        self.task: asyncio.Task[Any] | None = None

    async def run(self, ctx: CellContext) -> str:
        self.task = background.start(ctx, PRESCAN, _forever())
        await asyncio.sleep(3600)
        return "placed"


async def test_a_fault_in_the_background_scan_is_laser_scans_fault(tmp_path: Path) -> None:
    daemon = _daemon(tmp_path)
    ctx = daemon.ctx
    ctx.survey = _Survey()
    exc = CameraTimeout("no frame from cam1")

    async def fails() -> None:
        await asyncio.sleep(0)
        raise exc

    background.start(ctx, PRESCAN, fails())
    with pytest.raises(CameraTimeout) as info:
        await asyncio.wait_for(LaserScan().run(ctx), 10.0)
    assert info.value is exc
    assert background.get(ctx, PRESCAN) is None  # consumed: a re-run scans afresh


async def test_a_halt_cancels_the_background_scan(tmp_path: Path) -> None:
    place = _PlaceStartsScan()
    daemon = _daemon(tmp_path, place)
    daemon.model.state = State.PLACE.label
    daemon._start_handler(State.PLACE)
    for _ in range(100):
        await asyncio.sleep(0.01)
        if place.task is not None:
            break
    assert place.task is not None and not place.task.done()
    await daemon._halt(PlcHalt("PLC HALT"))
    await asyncio.sleep(0.01)
    assert place.task.cancelled()
    assert daemon.state is State.FAULT and daemon.devices.robot.stops >= 1


@pytest.mark.parametrize(("cycle_stop", "dest", "kept"), [(True, State.HOME, False), (False, State.LASER_SCAN, True)])
async def test_only_laser_scan_keeps_the_background_scan(
    tmp_path: Path, cycle_stop: bool, dest: State, kept: bool
) -> None:
    daemon = _daemon(tmp_path)
    daemon.model.state = State.PLACE.label
    daemon.ctx.cycle_stop_requested = cycle_stop
    daemon.ctx.resample_needed = False
    task = background.start(daemon.ctx, PRESCAN, _forever())
    assert await daemon._fire("placed")
    await asyncio.sleep(0.01)
    assert daemon.state is dest
    assert task.cancelled() is not kept
    task.cancel()


@given(st.floats(0.0, 1.0), st.booleans(), st.booleans())
def test_moving_share_counts_half_an_interval_per_moving_end(dt: float, was: bool, now: bool) -> None:
    share = moving_share(dt, was, now)
    assert share == pytest.approx(dt * (int(was) + int(now)) / 2)
    assert 0.0 <= share <= dt


async def test_the_motion_meter_counts_only_a_moving_arm(tmp_path: Path) -> None:
    daemon = _daemon(tmp_path)
    robot = daemon.devices.robot
    for _ in range(5):  # standing: nothing, however long
        daemon._meter_motion(robot.state())
        await asyncio.sleep(0.01)
    assert daemon.arm_motion_s == 0.0
    robot.arm = _Arm(qd=(0.0, 0.3, 0.0, 0.0, 0.0, 0.0))
    daemon._meter_motion(robot.state())
    await asyncio.sleep(0.05)
    daemon._meter_motion(robot.state())
    robot.arm = _Arm()
    daemon._meter_motion(robot.state())
    assert 0.0 < daemon.arm_motion_s < 1.0
    assert math.isclose(daemon.ctx.motion_s, daemon.arm_motion_s)


async def test_the_still_time_goes_to_what_the_cell_waits_on_and_a_moving_arm_charges_none(tmp_path: Path) -> None:
    daemon = _daemon(tmp_path)
    robot = daemon.devices.robot
    meter = activity.METER
    daemon._meter_motion(robot.state())
    cam0 = meter.still_s["camera"]
    with activity.doing("camera"):
        await asyncio.sleep(0.02)
        daemon._meter_motion(robot.state())
    assert meter.still_s["camera"] > cam0
    assert daemon.arm_motion_s == 0.0
    robot.arm = _Arm(qd=(0.0, 0.3, 0.0, 0.0, 0.0, 0.0))
    daemon._meter_motion(robot.state())  # it started inside this tick: half of it still
    still = dict(meter.still_s)
    with activity.doing("ptu"):
        await asyncio.sleep(0.02)
        daemon._meter_motion(robot.state())
    assert meter.still_s == still
    assert daemon.arm_motion_s > 0.0
