"""Device actions done side by side to save cell time keep what the frames depend on: each cue frame shows exactly
its LED pattern, the dark frames no laser, each shot's frame the head at that shot with the grid on; a failure
is raised as itself with nothing left switching behind it."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import states.laser_scan as laser_scan
from cellctl.faults import PtuTimeout, RobotLinkLost
from cellctl.settings import Settings
from cellctl.vision.cues import frames_needed, lit_in_frame
from states.common import capture_cues, set_outputs
from states.laser_scan import acquire, scan_plan
from states.place import Place

CORNER = np.array([0.85, -0.30, 0.204])


@dataclass
class _Arm:
    q: tuple[float, ...] = (0.0,) * 6
    qd: tuple[float, ...] = (0.0,) * 6


class _Robot:
    """Outputs switch after a short round trip; `fail` names an output whose switch raises."""

    def __init__(self, fail: int | None = None) -> None:
        self.do: dict[int, bool] = {}
        self.fail = fail
        self.switched_after_failure = 0
        self._failed = False

    async def set_digital_out(self, index: int, value: bool) -> None:
        await asyncio.sleep(0.002 if index != self.fail else 0.0)
        if index == self.fail and value:
            self._failed = True
            raise RobotLinkLost(f"set_digital_out {index}: link down")
        if self._failed:
            self.switched_after_failure += 1
        self.do[index] = value

    def state(self) -> _Arm:
        return _Arm()


class _Head:
    def __init__(self, fail: bool = False) -> None:
        self.at: tuple[float, float] | None = None
        self.fail = fail

    async def move_to(self, pan_rad: float, tilt_rad: float, *, timeout_s: float) -> None:
        await asyncio.sleep(0.003)
        if self.fail:
            raise PtuTimeout("no answer")
        self.at = (pan_rad, tilt_rad)


class _Camera:
    """Records, per frame, the robot's outputs and the head's angles when it was taken."""

    def __init__(self, robot: _Robot, head: _Head, log: list[tuple[dict[int, bool], Any]]) -> None:
        self.robot, self.head, self.log = robot, head, log

    async def capture(self, timeout_s: float) -> Any:
        self.log.append((dict(self.robot.do), self.head.at))
        await asyncio.sleep(0.001)
        return SimpleNamespace(image=np.zeros((8, 8), np.uint8), t_acq_ns=len(self.log))


def _ctx(robot: _Robot, head: _Head | None = None) -> tuple[SimpleNamespace, list[tuple[dict[int, bool], Any]]]:
    s = Settings()
    head = head or _Head()
    log: list[tuple[dict[int, bool], Any]] = []
    cams = {c: _Camera(robot, head, log) for c in ("cam0", "cam1")}
    devices = SimpleNamespace(robot=robot, ptu=head, cameras=cams)
    return SimpleNamespace(settings=s, recipe=s.recipes["bag-50kg"], devices=devices, recorder=None, csm=None), log


async def test_outputs_switched_together_all_end_as_asked() -> None:
    robot = _Robot()
    ctx, _ = _ctx(robot)
    await set_outputs(ctx, {3: True, 4: True, 5: False})  # type: ignore[arg-type]
    assert robot.do == {3: True, 4: True, 5: False}


async def test_a_failed_switch_is_raised_as_itself_and_nothing_switches_after_it() -> None:
    robot = _Robot(fail=4)
    ctx, _ = _ctx(robot)
    with pytest.raises(RobotLinkLost):
        await set_outputs(ctx, {3: True, 4: True, 5: True, 6: True})  # type: ignore[arg-type]
    await asyncio.sleep(0.02)  # anything still switching would land now
    assert robot.switched_after_failure == 0


async def test_each_cue_frame_shows_exactly_its_pattern_and_the_leds_end_off() -> None:
    robot = _Robot()
    ctx, log = _ctx(robot)
    leds = ctx.settings.robot.io.cue_led_do
    n = len(ctx.settings.tool.cue_positions_m)
    repeats = ctx.settings.csm.cue_frames
    await capture_cues(ctx)  # type: ignore[arg-type]
    lit = [{do for do, on in do_state.items() if on and do in leds} for do_state, _ in log[::2]]  # one per round
    want = [set()] * repeats
    for b in range(frames_needed(n)):
        want += [{leds[k] for k in lit_in_frame(n, b)}] * repeats
    assert lit == want
    assert not any(robot.do.get(do, False) for do in leds)


async def test_a_failed_led_leaves_no_cue_led_on() -> None:
    leds = Settings().robot.io.cue_led_do
    robot = _Robot(fail=leds[1])
    ctx, _ = _ctx(robot)
    with pytest.raises(RobotLinkLost):
        await capture_cues(ctx)  # type: ignore[arg-type]
    assert not any(robot.do.get(do, False) for do in leds)


async def test_the_scan_takes_its_dark_frames_unlit_and_each_shot_with_the_head_there_and_the_grid_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The vision is not what is tested here: no models, no spots.
    monkeypatch.setattr(laser_scan, "mean_pose_shifts", lambda ctx, darks, centre: {c: (0.0, 0.0) for c in darks[0]})
    monkeypatch.setattr(laser_scan, "views_for", lambda ctx, aim, cache: None)
    monkeypatch.setattr(laser_scan, "shot_rois", lambda views, cam, size, memo=None: (None, None))
    robot = _Robot()
    ctx, log = _ctx(robot)
    plan = scan_plan(ctx, CORNER, 0.0, 0)  # type: ignore[arg-type]
    grid = ctx.settings.robot.io.grid_laser_do
    p = await acquire(ctx, plan, CORNER, CORNER, 0, 0)  # type: ignore[arg-type]
    rounds = log[::2]
    darks, shots = rounds[: ctx.settings.laser.dark_frames], rounds[ctx.settings.laser.dark_frames :]
    assert len(p.darks) == len(darks) and len(shots) == len(plan.shots) == len(p.shots)
    assert not any(do.get(grid, False) for do, _ in darks)
    for (do, at), shot in zip(shots, plan.shots, strict=True):
        assert do.get(grid) is True
        assert at == (shot.pan_rad, shot.tilt_rad)
    assert robot.do[grid] is False


async def test_the_heads_turn_toward_the_next_pass_never_fails_the_delivery() -> None:
    robot = _Robot()
    ctx, _ = _ctx(robot, _Head(fail=True))
    plan = scan_plan(ctx, CORNER, 0.0, 0)  # type: ignore[arg-type]
    await Place._aim_quietly(ctx, laser_scan.aim_head(ctx, plan))  # type: ignore[arg-type]
