"""Where the arm waits out the next layer's scan when the place pose is in its sight lines (`states.place`): a pose
clear of every sight line of the pass, reached from the place pose by one joint move that keeps the tool out of the
stack, nearer the next insertion than home, the pass started on the way only once the arm is out of it; with no
such pose, none (`laser_scan` parks the arm at home)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cellctl.csm.kinematics import ELBOW, dh_for, forward, matrix_to_pose, within_limits
from cellctl.faults import RobotMotionFailed
from cellctl.poses import face_axes
from cellctl.settings import Settings
from cellctl.twin.ur_emulator_motion import joint_move_duration_s, linear_move_duration_s
from cellctl.vision.scan import plan_scan
from states.common import juncture_q
from states.insert import APPROACH_STANDOFF_M
from states.laser_scan import ptu_mount, scan_region
from states.occlusion import TOOL_BOX, free_of, pose_clear, sight_segments
from states.place import NextLayer, Place, wait_poses
from states.sample import work_seed
from states.transfer import TOOL_MARGIN_M, Move, StackBox, empty_tool_points, moves_clear_of_stack

S = Settings()
DH = dh_for("ur10e")
RECIPE = S.recipes["bag-50kg"]
HOME = np.asarray(S.robot.home_q_rad, dtype=float)
PLACE = np.asarray(S.place.place_q_rad, dtype=float)
TOOL = empty_tool_points(S.tool.juncture_m[2])
# The pan/tilt head and the three cameras' centres (from their CSM models) of a default-pallet sim's lower layers.
SENSORS = np.array([[-0.754, -0.458, 1.287], [-0.413, -1.403, 1.142], [0.3, -0.95, 1.01], [0.698, -1.862, 1.386]])
CORNER = np.array([0.8407, -0.2975, 0.3321])  # the survey's corner (top of the full stack), yaw 0.14 deg
YAW = np.radians(0.1412)


def _layer(k: int) -> tuple[NextLayer, StackBox, np.ndarray, np.ndarray]:
    """Layer k's scan as the place state sees it: the next layer, its stack, the pass's sight lines."""
    corner = CORNER - np.array([0.0, 0.0, RECIPE.group_size_m[2] * k])
    along, _ = face_axes(YAW)
    target = corner + (RECIPE.gap_offset_m + RECIPE.gap_width_m / 2) * along
    target[2] -= RECIPE.group_size_m[2] - RECIPE.gap_height_m / 2
    nxt = NextLayer(SimpleNamespace(corner_m=tuple(corner), yaw_rad=YAW), target, False)
    lo, hi = scan_region(
        plan_scan(corner, YAW, RECIPE, ptu_mount(SimpleNamespace(settings=S)), pitch_deg=S.laser.pitch_deg)
    )
    starts, ends = free_of(DH, HOME, *sight_segments(lo, hi, SENSORS))  # as `laser_scan.scan_sight_lines`
    stack = StackBox(tuple(corner), YAW, (RECIPE.group_size_m[0], RECIPE.group_size_m[1]))
    return nxt, stack, starts, ends


def _ctx(**kw: Any) -> SimpleNamespace:
    return SimpleNamespace(settings=S, recipe=RECIPE, scratch={}, **kw)


def _way_s(q0: np.ndarray, moves: list[Move]) -> float:
    """The controller's rest-to-rest time of a way (the configured free-air speeds of `config/sim.toml`)."""
    t, q = 0.0, q0
    for m in moves:
        if m.kind == "joint":
            t += joint_move_duration_s(q, m.q, 2.0, 4.0, DH)
        else:
            t += linear_move_duration_s(matrix_to_pose(forward(DH, q)), matrix_to_pose(forward(DH, m.q)), 0.5, 1.5)
        q = m.q
    return t


@pytest.mark.parametrize("k", range(2, 8))
def test_the_lower_layers_wait_clear_of_their_pass_nearer_the_insertion_than_home(k: int) -> None:
    nxt, stack, starts, ends = _layer(k)
    assert not pose_clear(DH, PLACE, starts, ends, TOOL_BOX)  # the place pose is in the way of this pass
    ctx = _ctx()
    q_wait = wait_poses(ctx, nxt)[0]  # type: ignore[arg-type]
    assert within_limits(DH, q_wait) and q_wait[ELBOW] < 0  # the working branch, as the insertion
    assert pose_clear(DH, q_wait, starts, ends, TOOL_BOX)
    there = moves_clear_of_stack(DH, PLACE, q_wait, TOOL, stack, TOOL_MARGIN_M, S.place.clearance_m)
    assert there is not None and [m.kind for m in there] == ["joint"]
    _, into = face_axes(YAW)
    q_app = juncture_q(ctx, nxt.target_m - into * APPROACH_STANDOFF_M, into, work_seed(HOME))  # type: ignore[arg-type]
    on = moves_clear_of_stack(DH, q_wait, q_app, TOOL, stack, TOOL_MARGIN_M, S.place.clearance_m)
    assert on is not None
    home = moves_clear_of_stack(DH, PLACE, HOME, TOOL, stack, TOOL_MARGIN_M, S.place.clearance_m)
    back = moves_clear_of_stack(DH, HOME, q_app, TOOL, stack, TOOL_MARGIN_M, S.place.clearance_m)
    assert home is not None and back is not None
    # by the controller's profiles, the way through the waiting pose is the shorter one by more than a second
    assert _way_s(PLACE, there) + _way_s(q_wait, on) < _way_s(PLACE, home) + _way_s(HOME, back) - 1.0


@dataclass
class _Robot:
    """Joint moves in small steps along the straight joint path, so the arm is seen on its way."""

    q: np.ndarray
    fail: bool = False
    moves: list[np.ndarray] = field(default_factory=list)

    def state(self) -> SimpleNamespace:
        return SimpleNamespace(q=self.q.copy(), qd=(0.0,) * 6)

    async def move_joints(self, q: Any, *, speed_rps: float, accel_rps2: float) -> None:
        q0, q1 = self.q.copy(), np.asarray(q, dtype=float)
        self.moves.append(q1)
        for u in np.linspace(0.0, 1.0, 41)[1:]:
            await asyncio.sleep(0.002)
            if self.fail and u > 0.5:
                raise RobotMotionFailed("stopped half way")
            self.q = q0 + u * (q1 - q0)


def _placing(k: int, **kw: Any) -> tuple[SimpleNamespace, _Robot, NextLayer, list[Any]]:
    nxt, _, _, _ = _layer(k)
    robot = _Robot(PLACE.copy(), **kw)
    decisions: list[Any] = []
    ctx = _ctx(
        devices=SimpleNamespace(robot=robot),
        survey=nxt.survey,
        decision=lambda name, inputs, outcome, reason="": decisions.append((name, outcome)),
    )
    return ctx, robot, nxt, decisions


async def test_the_waiting_pose_is_clear_of_the_pass_and_nothing_moves_to_choose_it() -> None:
    ctx, robot, nxt, decisions = _placing(4)
    _, _, starts, ends = _layer(4)
    q = await Place._wait_pose(ctx, PLACE, nxt, {"pass": (None, starts, ends)})  # type: ignore[arg-type]
    assert q is not None and pose_clear(DH, q, starts, ends, TOOL_BOX)
    assert robot.moves == [] and decisions == []


async def test_with_no_waiting_pose_clear_of_the_pass_there_is_none() -> None:
    ctx, robot, nxt, decisions = _placing(4)
    up = np.array([0.0, 0.0, 0.5])
    pts = [forward(DH, q)[:3, 3] for q in wait_poses(ctx, nxt)]  # type: ignore[arg-type]
    starts, ends = np.array([p - up for p in pts]), np.array([p + up for p in pts])  # through every tool
    assert await Place._wait_pose(ctx, PLACE, nxt, {"pass": (None, starts, ends)}) is None  # type: ignore[arg-type]
    assert robot.moves == [] and decisions == []


async def test_the_pass_starts_only_with_the_arm_clear_of_it_and_is_what_the_background_work_returns(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctx, robot, nxt, _ = _placing(4)
    _, _, starts, ends = _layer(4)
    q_wait = await Place._wait_pose(ctx, PLACE, nxt, {"pass": (None, starts, ends)})  # type: ignore[arg-type]
    seen: list[np.ndarray] = []

    async def acquire(ctx: Any, plan: Any, corner: Any, centre: Any, group: int, shift: int) -> str:
        seen.append(robot.q.copy())
        await asyncio.sleep(0.01)
        return f"pass of group {group}"

    monkeypatch.setattr("states.laser_scan.acquire", acquire)
    got = await Place._wait_and_scan(ctx, PLACE, q_wait, nxt, {"pass": (None, starts, ends)}, 5)  # type: ignore[arg-type]
    assert got == "pass of group 5"
    (q_at_start,) = seen
    assert pose_clear(DH, q_at_start, starts, ends, TOOL_BOX)  # nothing captured while the arm was in the way
    assert np.allclose(robot.q, q_wait)


async def test_a_failed_move_to_the_waiting_pose_raises_and_nothing_is_captured(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctx, _, nxt, _ = _placing(4, fail=True)
    _, _, starts, ends = _layer(4)
    q_wait = await Place._wait_pose(ctx, PLACE, nxt, {"pass": (None, starts, ends)})  # type: ignore[arg-type]
    seen: list[Any] = []

    async def acquire(*args: Any) -> None:
        seen.append(args)

    monkeypatch.setattr("states.laser_scan.acquire", acquire)
    with pytest.raises(RobotMotionFailed):
        await Place._wait_and_scan(ctx, PLACE, q_wait, nxt, {"pass": (None, starts, ends)}, 5)  # type: ignore[arg-type]
    assert seen == []
