"""RobotDoLaser switches the configured robot digital outputs."""

from __future__ import annotations

import pytest

from drivers.laser.interface import Laser
from drivers.laser.robot_do import RobotDoLaser


class Outputs:
    """Records digital-output writes like a robot controller's output table; can fail one index."""

    def __init__(self, fail_index: int | None = None) -> None:
        self.values: dict[int, bool] = {}
        self.writes: list[tuple[int, bool]] = []
        self.fail_index = fail_index

    async def set_digital_out(self, index: int, value: bool) -> None:
        self.writes.append((index, value))
        if index == self.fail_index:
            raise ConnectionError(f"DO{index} write failed")
        self.values[index] = value


async def test_default_map_single_do0_grid_do1() -> None:
    io = Outputs()
    laser = RobotDoLaser(io.set_digital_out)
    assert isinstance(laser, Laser)
    await laser.set("single", True)
    await laser.set("grid", True)
    assert io.values == {0: True, 1: True}
    await laser.set("single", False)
    assert io.values == {0: False, 1: True}
    await laser.off()
    assert io.values == {0: False, 1: False}


async def test_custom_outputs() -> None:
    io = Outputs()
    laser = RobotDoLaser(io.set_digital_out, single_do=4, grid_do=7)
    await laser.set("grid", True)
    assert io.writes == [(7, True)]
    assert laser.output("single") == 4


async def test_unknown_pointer_and_bad_map_are_refused() -> None:
    io = Outputs()
    laser = RobotDoLaser(io.set_digital_out)
    with pytest.raises(ValueError, match="unknown laser pointer"):
        await laser.set("cross", True)  # type: ignore[arg-type]
    assert io.writes == []
    with pytest.raises(ValueError):
        RobotDoLaser(io.set_digital_out, single_do=1, grid_do=1)


async def test_off_tries_both_outputs_and_reports_the_failure() -> None:
    io = Outputs(fail_index=0)
    laser = RobotDoLaser(io.set_digital_out)
    with pytest.raises(ConnectionError, match="DO0"):
        await laser.off()
    assert io.writes == [(0, False), (1, False)]
