"""lift: raise the clamped group off the stack, then draw it straight back out of the slot."""

from __future__ import annotations

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.faults import LoadLost
from cellctl.fsm import State
from states.common import current_q, flange_pose, move_linear


class Lift(StateHandler):
    """Up by the recipe's lift height, back out along the insertion direction; the press must stay closed."""

    state = State.LIFT
    timeout_s = 30.0

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        T = flange_pose(ctx, current_q(ctx))
        T_up = T.copy()
        T_up[2, 3] += ctx.recipe.lift_height_m
        await move_linear(ctx, T_up, speed_mps=ctx.settings.robot.insert_speed_mps * 2)
        if not robot.tool_digital_in(io.press_at_end_tool_di):
            raise LoadLost("press feedback dropped while lifting")
        direction = np.asarray(ctx.insert_plan["direction"], dtype=float)
        T_out = T_up.copy()
        T_out[:3, 3] -= direction * (ctx.recipe.insert_depth_m + 0.10)
        await move_linear(ctx, T_out)
        if not robot.tool_digital_in(io.press_at_end_tool_di):
            raise LoadLost("press feedback dropped while drawing the group out")
        return "lifted"
