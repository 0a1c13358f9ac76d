"""From the slot to the outfeed on the default pallet: `lift` raises the group, `place` draws it back rising to the
place clearance and turns away at once (no rise and stop of its own) as one path, blended at its corners where the
cut is clear of the remaining stack, and no point of the load comes nearer the remaining stack than on the level
draw-back."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cellctl.csm.kinematics import dh_for, forward, inverse, pose_to_matrix
from cellctl.csm.positioning import joints_for_juncture
from cellctl.faults import NoIkSolution
from cellctl.settings import Settings
from states.blends import blend_entry_m, leg_q
from states.lift import Lift, rising_draw_back
from states.occlusion import load_box
from states.place import Place
from states.sample import work_seed
from states.transfer import load_points, remaining_stack, rise_over_stack_m

S = Settings()
DH = dh_for("ur10e")
RECIPE = S.recipes["bag-50kg"]
A = np.array([1.0, 0.0, 0.0])  # into the stack (yaw 0)
J = np.asarray(S.tool.juncture_m, dtype=float)
LOAD = load_points(
    load_box(RECIPE.group_size_m, RECIPE.gap_offset_m, RECIPE.gap_width_m, RECIPE.insert_depth_m, float(J[2]))
)
# The default pallet of the twin: corner (0.85, -0.30), 0.12 m groups; the top group's top and its gap centre
# (0.10 m below the top, 0.15 m along the face from the slot's end), top layers to bottom ones.
LAYERS = [(0.324 - 0.12 * k, np.array([0.85, -0.05, 0.224 - 0.12 * k])) for k in (0, 3, 6)]


@dataclass
class _Arm:
    q: np.ndarray
    qd: tuple[float, ...] = (0.0,) * 6


@dataclass
class _Robot:
    """Goes where it is told at once (nominal kinematics, as the controller reports poses); keeps the moves."""

    q: np.ndarray
    moves: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)

    def state(self) -> _Arm:
        return _Arm(self.q.copy())

    def tool_digital_in(self, index: int) -> bool:
        return True  # the press stays closed

    async def move_linear(self, pose: Any, *, speed_mps: float, accel_mps2: float) -> None:
        q1 = inverse(DH, pose_to_matrix(np.asarray(pose, dtype=float)), self.q)
        self.moves.append(("linear", self.q.copy(), q1))
        self.q = q1

    async def move_joints(self, q: Any, *, speed_rps: float, accel_rps2: float) -> None:
        self.moves.append(("joint", self.q.copy(), np.asarray(q, dtype=float)))
        self.q = np.asarray(q, dtype=float)

    async def move_path(self, moves: Any) -> None:
        assert moves[-1].blend_m == 0.0
        for m in moves:
            self.moves.append((m.kind, self.q.copy(), np.asarray(m.q, dtype=float)))
            self.q = np.asarray(m.q, dtype=float)


def _inserted(top: float, gap: np.ndarray) -> tuple[SimpleNamespace, _Robot]:
    """The cell with the finger in the slot of the group whose top is at `top` and the press closed."""
    q = joints_for_juncture(
        DH, gap + RECIPE.insert_depth_m * A, A, work_seed(np.asarray(S.robot.home_q_rad)), juncture_flange_m=J
    )
    robot = _Robot(np.asarray(q, dtype=float))
    ctx = SimpleNamespace(
        settings=S,
        recipe=RECIPE,
        devices=SimpleNamespace(robot=robot),
        survey=SimpleNamespace(corner_m=(0.85, -0.30, top), yaw_rad=0.0),
        insert_plan={"direction": A.tolist()},
        holding_load=True,
        decisions=[],
        scratch={},
        cycle_id=1,
    )
    ctx.decision = lambda name, inputs, outcome, reason="": ctx.decisions.append((name, outcome))
    return ctx, robot


def _load_z(q: np.ndarray) -> np.ndarray:
    T = forward(DH, q)
    return LOAD @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize(("top", "gap"), LAYERS)
async def test_the_draw_back_ends_at_the_place_clearance_and_place_turns_away_at_once(
    top: float, gap: np.ndarray
) -> None:
    ctx, robot = _inserted(top, gap)
    q_in = robot.q.copy()
    assert await Lift().run(ctx) == "lifted"  # type: ignore[arg-type]
    ((kind, _, q_lifted),) = robot.moves  # straight up, the blade still in the slot
    assert kind == "linear" and np.allclose(forward(DH, q_lifted)[:2, 3], forward(DH, q_in)[:2, 3])
    stack = remaining_stack(ctx)
    assert stack is not None and math.isclose(stack.corner_m[2], top - RECIPE.group_size_m[2])
    moves, radii = await Place._carry(ctx, np.asarray(S.place.place_q_rad))  # type: ignore[arg-type]
    # the draw-back ends with the load's lowest point over the remaining stack the place clearance above its top
    q_out = moves[0].q
    assert moves[0].kind == "linear"
    assert rise_over_stack_m(forward(DH, q_out), LOAD, stack, S.place.clearance_m) < 1e-6
    assert float(_load_z(q_out)[:, 2].min()) >= stack.corner_m[2] + S.place.clearance_m - 1e-6
    # no rise and stop before the place move: the base turn away from the stack, or (low layers) nothing at all
    name, outcome = ctx.decisions[-1]
    assert name == "place_path" and outcome["moves"] in (["draw_back", "turn", "place"], ["draw_back", "place"])
    assert [m.kind for m in moves] == ["linear"] + ["joint"] * (len(moves) - 1)
    if outcome["moves"][1] == "turn":
        assert np.allclose(moves[1].q[1:], q_out[1:])  # the base joint alone
    np.testing.assert_allclose(moves[-1].q, S.place.place_q_rad)
    # every corner blended (the default pallet leaves room), each blend's cut clear of the stack and the pallet
    assert radii[-1] == 0.0 and all(r > 0.0 for r in radii[:-1]) and outcome["blend_m"] == radii
    qs = [q_lifted] + [m.q for m in moves]
    for i, r in enumerate(radii[:-1]):
        qa = leg_q(DH, moves[i].kind, qs[i], qs[i + 1])
        qb = leg_q(DH, moves[i + 1].kind, qs[i + 1], qs[i + 2])
        assert qa is not None and qb is not None
        assert blend_entry_m(DH, qa, qb, r, LOAD, stack, S.place.margin_m, S.pallet.top_z_m) == 0.0


@pytest.mark.parametrize(("top", "gap"), LAYERS)
async def test_no_point_of_the_load_comes_nearer_the_stack_than_on_the_level_draw_back(
    top: float, gap: np.ndarray
) -> None:
    ctx, robot = _inserted(top, gap)
    await Lift().run(ctx)  # type: ignore[arg-type]
    moves, _ = await Place._carry(ctx, np.asarray(S.place.place_q_rad))  # type: ignore[arg-type]
    T_from, T_out = forward(DH, robot.q), forward(DH, moves[0].q)
    level = T_from.copy()
    level[:3, 3] -= A * (RECIPE.insert_depth_m + 0.10)
    assert np.allclose(T_out[:2, 3], level[:2, 3], atol=1e-6) and T_out[2, 3] > level[2, 3] + 0.01
    for s in np.linspace(0.0, 1.0, 11):  # the controller's straight line: same orientation, translation blended
        rising = LOAD @ T_from[:3, :3].T + T_from[:3, 3] + s * (T_out[:3, 3] - T_from[:3, 3])
        flat = LOAD @ T_from[:3, :3].T + T_from[:3, 3] + s * (level[:3, 3] - T_from[:3, 3])
        assert np.all(rising[:, 2] >= flat[:, 2] - 1e-9)
        assert np.allclose(rising[:, :2], flat[:, :2], atol=1e-6)


async def test_without_a_stack_estimate_or_out_of_reach_the_draw_back_stays_level(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    top, gap = LAYERS[0]
    ctx, robot = _inserted(top, gap)
    T = forward(DH, robot.q)
    T[:3, 3] -= A * 0.18
    ctx.survey = None
    assert np.array_equal(rising_draw_back(ctx, T), T)  # type: ignore[arg-type]
    ctx.survey = SimpleNamespace(corner_m=(0.85, -0.30, top), yaw_rad=0.0)

    def unreachable(*args: Any, **kwargs: Any) -> Any:
        raise NoIkSolution("out of reach")

    monkeypatch.setattr("cellctl.csm.kinematics.inverse", unreachable)
    assert np.array_equal(rising_draw_back(ctx, T), T)  # type: ignore[arg-type]


async def test_the_carry_planned_while_lifting_is_the_one_planned_from_the_lifted_pose() -> None:
    """`lift` plans the carry while the arm rises; `place` drives that plan, the one it would plan itself from
    where the arm stands, and records the same decision."""
    import states.place as place

    top, gap = LAYERS[0]
    ctx, robot = _inserted(top, gap)
    assert await Lift().run(ctx) == "lifted"  # type: ignore[arg-type]
    assert place.CARRY_KEY in ctx.scratch
    q_place = np.asarray(S.place.place_q_rad)
    fresh = await place.plan_carry(ctx, robot.q, q_place)  # type: ignore[arg-type]
    moves, radii = await Place._carry(ctx, q_place)  # type: ignore[arg-type]
    assert place.CARRY_KEY not in ctx.scratch  # taken once: a retried place plans anew
    assert radii == fresh.radii and [m.kind for m in moves] == [m.kind for m in fresh.moves]
    for m, f in zip(moves, fresh.moves, strict=True):
        np.testing.assert_allclose(m.q, f.q, atol=1e-9)
    assert ctx.decisions[-1] == ("place_path", fresh.decision[1])


async def test_place_plans_anew_when_the_arm_is_not_where_the_carry_was_planned_from() -> None:
    import states.place as place

    top, gap = LAYERS[1]
    ctx, robot = _inserted(top, gap)
    assert await Lift().run(ctx) == "lifted"  # type: ignore[arg-type]
    planned = ctx.scratch[place.CARRY_KEY][3]
    robot.q = robot.q + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3 * place.CARRY_PLAN_TOL_RAD])  # the wrist stopped off
    moves, _ = await Place._carry(ctx, np.asarray(S.place.place_q_rad))  # type: ignore[arg-type]
    fresh = await place.plan_carry(ctx, robot.q, np.asarray(S.place.place_q_rad))  # type: ignore[arg-type]
    np.testing.assert_allclose(moves[0].q, fresh.moves[0].q, atol=1e-12)  # from where the arm is
    assert not np.allclose(moves[0].q, planned.moves[0].q, atol=1e-6, rtol=0)
    # a plan of another cycle is not taken either
    ctx2, _ = _inserted(top, gap)
    assert await Lift().run(ctx2) == "lifted"  # type: ignore[arg-type]
    ctx2.cycle_id = 2
    assert place.planned_carry(ctx2, ctx2.devices.robot.q, np.asarray(S.place.place_q_rad)) is None  # type: ignore[arg-type]


async def test_a_carry_refused_while_lifting_is_places_fault_and_no_motion_follows(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import states.place as place
    from cellctl.faults import PlacePathBlocked

    async def blocked(ctx: Any, q_lifted: Any, q_place: Any) -> Any:
        raise PlacePathBlocked("the load would enter the stack")

    monkeypatch.setattr(place, "plan_carry", blocked)
    top, gap = LAYERS[0]
    ctx, robot = _inserted(top, gap)
    assert await Lift().run(ctx) == "lifted"  # type: ignore[arg-type]  # the lift itself is done
    n = len(robot.moves)
    with pytest.raises(PlacePathBlocked, match="enter the stack"):
        await Place._carry(ctx, np.asarray(S.place.place_q_rad))  # type: ignore[arg-type]
    assert len(robot.moves) == n
