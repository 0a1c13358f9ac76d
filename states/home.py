"""home: get the robot to its home pose with an empty tool, recovering a protective stop only after a reset."""

from __future__ import annotations

from cellctl.context import CellContext, StateHandler
from cellctl.faults import ToolNotEmpty
from cellctl.fsm import State
from states.common import move_joints


class Home(StateHandler):
    """Lasers and cue LEDs off, press retracted, robot ready, then the home pose; `parked` ends a run."""

    state = State.HOME
    timeout_s = 60.0

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        await robot.connect()  # a no-op when connected; after a link loss this is the bounded reconnect
        st = robot.state()
        if st.protective_stopped:
            # We get here only through `reset` (an operator's RESET on the PLC), so unlocking is requested.
            ctx.decision("recover_protective_stop", {"safety_mode": st.safety_mode}, {"unlock": True}, "PLC reset")
            await robot.recover_protective_stop()
        await ctx.devices.laser.off()
        for do in io.cue_led_do:
            await robot.set_digital_out(do, False)
        if ctx.holding_load:
            raise ToolNotEmpty("the tool still holds a group: remove it before homing")
        await robot.set_digital_out(io.press_extend_do, False)
        await move_joints(ctx, ctx.settings.robot.home_q_rad)
        if ctx.cycle_stop_requested or ctx.pallet_empty:
            ctx.decision(
                "park",
                {"cycle_stop": ctx.cycle_stop_requested, "pallet_empty": ctx.pallet_empty},
                {"parked": True},
                "cycle stop or empty pallet",
            )
            return "parked"
        ctx.new_cycle()
        return "homed"
