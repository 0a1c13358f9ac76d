"""The daemon's catch point: a state handler's own fault reaches it as itself, the state budget as StateTimeout.

CameraTimeout, PtuTimeout and OutfeedTimeout are `TimeoutError`s too; the wrapper that enforces a state's time
budget once turned every one of them into StateTimeout (code 90, a STOP) instead of a retried device timeout.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from cellctl.context import CellContext, Devices, StateHandler
from cellctl.daemon import Daemon
from cellctl.faults import CameraTimeout, OutfeedTimeout, PtuTimeout, StateTimeout
from cellctl.fsm import State
from cellctl.settings import Settings


def _daemon(tmp_path: Path, handler: StateHandler) -> Daemon:
    settings = Settings.model_validate({"cell": {"state_dir": str(tmp_path / "state")}})
    devices = Devices(robot=None, plc=None, cameras={}, ptu=None, laser=None)
    return Daemon(settings, devices, {handler.state: handler})


class _Raises(StateHandler):
    state = State.LASER_SCAN
    timeout_s = 30.0

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    async def run(self, ctx: CellContext) -> str:
        await asyncio.sleep(0)
        raise self.exc


class _Overruns(StateHandler):
    state = State.LASER_SCAN
    timeout_s = 0.05

    async def run(self, ctx: CellContext) -> str:
        await asyncio.sleep(30.0)
        return "scanned"


@pytest.mark.parametrize("exc", [CameraTimeout("no frame"), PtuTimeout("no answer"), OutfeedTimeout("no outfeed")])
async def test_a_device_timeout_is_not_a_state_timeout(tmp_path: Path, exc: Exception) -> None:
    daemon = _daemon(tmp_path, _Raises(exc))
    daemon._start_handler(State.LASER_SCAN)
    assert daemon._task is not None
    with pytest.raises(type(exc)) as info:
        await asyncio.wait_for(daemon._task, 10.0)
    assert info.value is exc and info.value.code != StateTimeout.code


async def test_the_state_budget_is_a_state_timeout(tmp_path: Path) -> None:
    daemon = _daemon(tmp_path, _Overruns())
    daemon._start_handler(State.LASER_SCAN)
    assert daemon._task is not None
    with pytest.raises(StateTimeout, match=r"laser_scan took longer than 0\.05 s"):
        await asyncio.wait_for(daemon._task, 10.0)
