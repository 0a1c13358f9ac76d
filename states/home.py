"""home: get the robot to its home pose with an empty tool; recover a protective stop or a powered-off arm only
on the operator's RESET."""

from __future__ import annotations

import numpy as np

from cellctl.activity import doing
from cellctl.context import CellContext, StateHandler
from cellctl.faults import RobotNotReady, SafetyLost, ToolNotEmpty
from cellctl.fsm import State
from cellctl.poses import face_axes
from drivers.robot.interface import ROBOT_MODE_RUNNING
from states.common import current_q, flange_pose, move_linear, nominal_dh
from states.insert import APPROACH_STANDOFF_M
from states.transfer import TOOL_MARGIN_M, empty_tool_points, move_clear, stack_box, world_points

OPERATOR_RESET = "operator_reset"
"""`ctx.scratch` key the daemon sets when it accepts the PLC's RESET (popped here: one reset, one recovery)."""


class Home(StateHandler):
    """Lasers and cue LEDs off, press retracted, robot ready, then the home pose; `parked` ends a run."""

    state = State.HOME
    timeout_s = 90.0  # a power-on (joints boot, brakes release) takes tens of seconds on a real arm

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        reset = bool(ctx.scratch.pop(OPERATOR_RESET, False))
        await robot.connect()  # a no-op when connected; after a link loss this is the bounded reconnect
        st = robot.state()
        # With an emergency stop active there is nothing to recover: the motion below reports EmergencyStop.
        stopped = st.protective_stopped or st.robot_mode != ROBOT_MODE_RUNNING or not st.program_running
        needs_recovery = stopped and not st.emergency_stopped
        if needs_recovery:
            # Recovery is the operator's explicit request (RESET), never something the cell does by itself
            # (a START after a restart does not unlock or power anything), and never past the safety system.
            if not reset:
                what = (
                    "in a protective stop"
                    if st.protective_stopped
                    else f"not running (robot mode {st.robot_mode}, program running {st.program_running})"
                )
                raise RobotNotReady(f"the arm is {what}: RESET on the PLC recovers it", robot_mode=st.robot_mode)
            inputs = ctx.devices.plc.inputs()
            if not inputs.safety_ok or inputs.halt:
                raise SafetyLost("recovery refused: SAFETY_OK is false or HALT is set", halt=bool(inputs.halt))
        if needs_recovery and st.robot_mode == ROBOT_MODE_RUNNING:
            # Unlock a protective stop and/or restart the control program (stopped by a watchdog, the pendant, ...).
            ctx.decision(
                "recover_protective_stop",
                {"safety_mode": st.safety_mode, "program_running": st.program_running},
                {"unlock": st.protective_stopped, "restart_program": True},
                "PLC reset",
            )
            await robot.recover_protective_stop()
            st = robot.state()
        if needs_recovery and st.robot_mode != ROBOT_MODE_RUNNING:
            # After a power loss or an emergency stop a UR arm stays powered off with its brakes locked.
            ctx.decision(
                "power_on",
                {"robot_mode": st.robot_mode, "safety_mode": st.safety_mode},
                {"power_on": True, "brake_release": True},
                "PLC reset",
            )
            await robot.power_on()  # refuses (EmergencyStop / ProtectiveStop) if the safety system holds a stop
        with doing("io"):
            await ctx.devices.laser.off()
            for do in io.cue_led_do:
                await robot.set_digital_out(do, False)
            if ctx.holding_load:
                raise ToolNotEmpty("the tool still holds a group: remove it before homing")
            await robot.set_digital_out(io.press_extend_do, False)
        await self._draw_back_out_of_slot(ctx)
        # From the stack's front (a fault, a cycle stop) a straight joint move home would swing the tool through
        # the stack (the elbow turns through 0): over the top instead, checked before the arm moves.
        await move_clear(ctx, ctx.settings.robot.home_q_rad, "home")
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

    @staticmethod
    async def _draw_back_out_of_slot(ctx: CellContext) -> None:
        """With the finger still at the stack (a fault between the entry and the lift), slide it straight back out
        along the insertion direction, the way it went in, before any other move."""
        stack = stack_box(ctx)
        plan = ctx.insert_plan
        if stack is None or not plan or "direction" not in plan:
            return
        q = current_q(ctx)
        pts = empty_tool_points(ctx.settings.tool.juncture_m[2])
        if stack.entry_m(world_points(nominal_dh(ctx), q, pts), TOOL_MARGIN_M) <= 0.0:
            return
        direction = np.asarray(plan["direction"], dtype=float)
        T = flange_pose(ctx, q)
        juncture = T[:3, :3] @ np.asarray(ctx.settings.tool.juncture_m, dtype=float) + T[:3, 3]
        _, into = face_axes(stack.yaw_rad)
        depth = float((juncture - np.asarray(stack.corner_m)) @ into)  # behind the front face (< 0: in front)
        T[:3, 3] -= direction * (max(depth, 0.0) + APPROACH_STANDOFF_M)  # to the approach pose's standoff
        ctx.decision("clear_path", {"to": "home"}, {"moves": ["draw_back"]}, "the finger is at the stack")
        await move_linear(ctx, T, speed_mps=ctx.settings.robot.insert_speed_mps)
