"""lift: raise the clamped group off the stack, slowly, with the blade in the slot; `place` draws it back out.

The draw-back out of the slot (`rising_draw_back`: straight back along the insertion direction, rising to the place
clearance on the way) is the first move of `place`'s carry path, so that the arm turns from it into the carry
without a stop at its end (a blend, checked clear of the stack: `states.blends`).
"""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.faults import LoadLost, NoIkSolution
from cellctl.fsm import State
from states.common import FloatArray, current_q, flange_pose, move_linear, nominal_dh


class Lift(StateHandler):
    """Up by the recipe's lift height at twice the insertion speed; the press must stay closed.

    While the arm rises, `place`'s carry is planned from the lifted pose (`states.place.plan_carry_ahead`: the
    checks of the way against the stack, 0.15-0.26 s of compute on the twin that the arm stood still for at the
    start of `place`); `place` takes that plan only if the arm stands where it was made for."""

    state = State.LIFT
    timeout_s = 30.0

    async def run(self, ctx: CellContext) -> str:
        from cellctl.csm.kinematics import inverse
        from states.place import plan_carry_ahead

        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        q = current_q(ctx)
        T = flange_pose(ctx, q)
        T_up = T.copy()
        T_up[2, 3] += ctx.recipe.lift_height_m
        ahead = None
        # Where the linear move ends (the controller's nominal model): the carry's start. Out of reach, the move
        # below fails on it as before.
        with contextlib.suppress(NoIkSolution):
            ahead = asyncio.ensure_future(plan_carry_ahead(ctx, inverse(nominal_dh(ctx), T_up, q)))
        try:
            await move_linear(ctx, T_up, speed_mps=ctx.settings.robot.insert_speed_mps * 2)
            if not robot.tool_digital_in(io.press_at_end_tool_di):
                raise LoadLost("press feedback dropped while lifting")
            if ahead is not None:
                await ahead  # done by now (the rise takes ~0.9 s): never a fault of its own
        finally:
            if ahead is not None and not ahead.done():
                ahead.cancel()
        return "lifted"


def draw_back_end(ctx: CellContext, T_lifted: FloatArray, q_seed: FloatArray | None = None) -> FloatArray:
    """Where the draw-back out of the slot ends from the lifted flange pose: straight back along the insertion
    direction by the insertion depth and 0.10 m more, raised to the place clearance (`rising_draw_back`).
    `q_seed`: the IK seed of the reach check (default: where the arm is)."""
    direction = np.asarray(ctx.insert_plan["direction"], dtype=float)
    T_out = np.array(T_lifted, dtype=float)
    T_out[:3, 3] -= direction * (ctx.recipe.insert_depth_m + 0.10)
    return rising_draw_back(ctx, T_out, q_seed)


def rising_draw_back(ctx: CellContext, T_out: FloatArray, q_seed: FloatArray | None = None) -> FloatArray:
    """The draw-back's end raised as far as `place` would raise the group before it turns away (the place
    clearance over the remaining stack, `states.transfer`), so that the rise is part of this move instead of a
    move and a stop of its own (0.37 s of the 0.5 m/s linear profile for the default recipe's 5 cm, plus the stop).

    The orientation is the same at both ends, so at every fraction of the way each point of the load is higher
    than on the level draw-back by that fraction of the rise: never nearer the stack than the level way. Without a
    stack estimate, or when the raised end is out of reach (nominal IK), the level end: `place` rises (or refuses)
    on its own then, as before.
    """
    from cellctl.csm.kinematics import inverse
    from states.laser_scan import held_load
    from states.transfer import load_points, remaining_stack, rise_over_stack_m

    stack = remaining_stack(ctx)
    if stack is None:
        return T_out
    rise = rise_over_stack_m(T_out, load_points(held_load(ctx)), stack, ctx.settings.place.clearance_m)
    if rise <= 0.0:
        return T_out
    T = np.array(T_out, dtype=float)
    T[2, 3] += rise
    try:
        inverse(nominal_dh(ctx), T, current_q(ctx) if q_seed is None else q_seed)
    except NoIkSolution:
        return T_out
    return T
