"""press: extend the press board onto the group and wait for the actuator's end-position feedback."""

from __future__ import annotations

import asyncio
import time

from cellctl.activity import doing
from cellctl.context import CellContext, StateHandler
from cellctl.faults import PressFeedbackMissing
from cellctl.fsm import State


class Press(StateHandler):
    """DO press-extend on; tool DI end-position must come within the tool's press timeout."""

    state = State.PRESS
    timeout_s = 15.0

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        with doing("io"):
            await robot.set_digital_out(io.press_extend_do, True)
        deadline = time.monotonic() + ctx.settings.tool.press_timeout_s
        t0 = time.monotonic()
        with doing("press"):  # the board's stroke
            while not robot.tool_digital_in(io.press_at_end_tool_di):
                if time.monotonic() > deadline:
                    await robot.set_digital_out(io.press_extend_do, False)
                    raise PressFeedbackMissing(f"no end-position feedback within {ctx.settings.tool.press_timeout_s} s")
                await asyncio.sleep(0.01)
        ctx.holding_load = True
        ctx.decision("pressed", {}, {"feedback": True, "stroke_s": round(time.monotonic() - t0, 3)})
        return "pressed"
