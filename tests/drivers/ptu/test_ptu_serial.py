"""FlirPanTilt against the twin's PTU on a real pseudo-terminal."""

from __future__ import annotations

import math
import os
import time
from collections.abc import AsyncIterator, Iterator

import pytest

from cellctl.faults import PtuError, PtuTimeout
from cellctl.twin.ptu_sim import PtuSimulator
from drivers.ptu.interface import PanTilt
from drivers.ptu.serial import FlirPanTilt

# Threads, TCP sockets and ptys opened by a test must be gone at its end (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("no_leaks")


STEP_RAD = math.radians(185.1428 / 3600)


@pytest.fixture
def sim() -> Iterator[PtuSimulator]:
    with PtuSimulator(speed=20.0) as unit:
        yield unit


@pytest.fixture
async def ptu(sim: PtuSimulator) -> AsyncIterator[FlirPanTilt]:
    unit = FlirPanTilt(sim.device_path, timeout_s=1.0)
    await unit.open()
    yield unit
    await unit.close()


def test_satisfies_protocol() -> None:
    assert isinstance(FlirPanTilt("/dev/null"), PanTilt)


async def test_open_reads_resolution_and_limits(ptu: FlirPanTilt) -> None:
    assert ptu.resolution_rad == pytest.approx((STEP_RAD, STEP_RAD))
    (plo, phi), (tlo, thi) = ptu.limits_rad
    assert plo == pytest.approx(-3090 * STEP_RAD) and phi == pytest.approx(3090 * STEP_RAD)
    assert tlo == pytest.approx(-1555 * STEP_RAD) and thi == pytest.approx(604 * STEP_RAD)


async def test_move_to_arrives_and_reports(sim: PtuSimulator, ptu: FlirPanTilt) -> None:
    await ptu.move_to(math.radians(40), math.radians(-55), timeout_s=5.0)
    pan, tilt = await ptu.position()
    # The unit works in whole steps: within half a step of the request.
    assert pan == pytest.approx(math.radians(40), abs=STEP_RAD / 2)
    assert tilt == pytest.approx(math.radians(-55), abs=STEP_RAD / 2)
    assert not sim.moving
    assert sim.angles() == pytest.approx((pan, tilt), abs=1e-9)


async def test_set_speed_converts_to_steps(sim: PtuSimulator, ptu: FlirPanTilt) -> None:
    await ptu.set_speed(math.radians(30), math.radians(10))
    s = sim.axis_settings()
    assert s["pan"]["speed_sps"] == round(math.radians(30) / STEP_RAD)
    assert s["tilt"]["speed_sps"] == round(math.radians(10) / STEP_RAD)


async def test_speed_beyond_the_unit_is_refused(ptu: FlirPanTilt) -> None:
    with pytest.raises(PtuError, match="Maximum allowable Pan speed"):
        await ptu.set_speed(math.radians(1000), math.radians(10))
    with pytest.raises(ValueError):
        await ptu.set_speed(-1.0, 1.0)


async def test_target_beyond_limits_moves_nothing(sim: PtuSimulator, ptu: FlirPanTilt) -> None:
    with pytest.raises(PtuError, match="tilt") as err:
        await ptu.move_to(math.radians(10), math.radians(-85), timeout_s=5.0)
    assert err.value.context["max_steps"] == 604
    assert sim.axis_settings()["pan"]["dest_steps"] == 0
    with pytest.raises(ValueError):
        await ptu.move_to(math.nan, 0.0, timeout_s=1.0)


async def test_stall_gives_ptu_timeout_then_recovers(sim: PtuSimulator, ptu: FlirPanTilt) -> None:
    sim.stall(0.5)
    with pytest.raises(PtuTimeout):
        await ptu.position()
    deadline = time.monotonic() + 5.0
    while sim._stalled() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert await ptu.position() == (0.0, 0.0)


async def test_move_not_arrived_in_time_is_timeout_and_late_answer_is_discarded() -> None:
    with PtuSimulator(speed=5.0) as slow:
        async with FlirPanTilt(slow.device_path, timeout_s=2.0) as ptu:
            # 3000 steps at 1000 steps/s, 2000 steps/s^2: 3.5 s cell time, 0.7 s wall.
            with pytest.raises(PtuTimeout):
                await ptu.move_to(3000 * STEP_RAD, 0.0, timeout_s=0.05)
            # The unit's late `*` for A must not be taken as the answer to PP.
            pan, tilt = await ptu.position()
            assert pan == pytest.approx(3000 * STEP_RAD)
            assert tilt == 0.0


async def test_unit_with_echo_and_verbose_feedback_is_tamed() -> None:
    with PtuSimulator(speed=20.0, echo=True, terse=False) as unit:
        async with FlirPanTilt(unit.device_path) as ptu:
            await ptu.move_to(0.1, 0.05, timeout_s=5.0)
            pan, tilt = await ptu.position()
            assert pan == pytest.approx(0.1, abs=STEP_RAD / 2)
            assert tilt == pytest.approx(0.05, abs=STEP_RAD / 2)


async def test_stop_halts(sim: PtuSimulator, ptu: FlirPanTilt) -> None:
    await ptu.stop()
    assert not sim.moving


async def test_missing_port_is_ptu_error(tmp_path: object) -> None:
    ptu = FlirPanTilt(os.path.join(str(tmp_path), "nope"))
    with pytest.raises(PtuError, match="cannot open"):
        await ptu.open()
    with pytest.raises(PtuError, match="not open"):
        await ptu.position()


async def test_silent_device_is_ptu_timeout() -> None:
    # A pty nobody answers on: the unit is unplugged at the far end.
    master, slave = os.openpty()
    try:
        ptu = FlirPanTilt(os.ttyname(slave), timeout_s=0.1)
        with pytest.raises(PtuTimeout):
            await ptu.open()
    finally:
        os.close(master)
        os.close(slave)
