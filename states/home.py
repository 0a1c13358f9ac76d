"""home: get the robot to its home pose with an empty tool; recover a protective stop or a powered-off arm only
on the operator's RESET."""

from __future__ import annotations

from cellctl.context import CellContext, StateHandler
from cellctl.faults import RobotNotReady, SafetyLost, ToolNotEmpty
from cellctl.fsm import State
from drivers.robot.interface import ROBOT_MODE_RUNNING
from states.common import move_joints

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
