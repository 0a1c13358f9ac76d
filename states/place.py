"""place: carry the group to the outfeed, wait for OUTFEED_READY, release, count it (persisted at once).

While the arm carries the group away, the next layer's first laser pass starts in the background (the pan/tilt
unit, the lasers and the cameras are idle meanwhile) as soon as the arm, the tool and the group stand clear of
every sight line of that pass for the rest of the move (`states.occlusion`); `laser_scan` consumes it. It is
started only when `laser_scan` comes next (no cycle stop, groups left, the CSM samples still cover the next
target) and with the model refitted for that target, as the scan would have used.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellctl import logs
from cellctl.activity import doing
from cellctl.context import CellContext, StateHandler
from cellctl.faults import CellFault, NoIkSolution, OutfeedTimeout, PlacePathBlocked
from cellctl.fsm import State
from states.calibrate_csm import MODEL_FAULTS, build_solver
from states.common import (
    Stopwatch,
    current_q,
    distance_to_samples,
    flange_pose,
    move_joints,
    move_linear,
    nominal_dh,
    off_loop,
)

CLEAR_POLL_S = 0.01  # how often the arm's progress along the place move is checked against the clear fraction


@dataclass(frozen=True)
class NextLayer:
    """What the next layer's scan needs, worked out before the group is delivered (nothing on ctx changes)."""

    survey: Any
    target_m: np.ndarray
    resample: bool


class Place(StateHandler):
    """The group counts as delivered only once the press is open at the outfeed: never counted twice."""

    state = State.PLACE
    timeout_s = 120.0

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        sw = Stopwatch("place")
        nxt = self._next_layer(ctx)
        q_place = np.asarray(ctx.settings.place.place_q_rad, dtype=float)
        refit: dict[str, Any] = {}
        await self._transfer(ctx, q_place)
        sw.lap("transfer")
        q_from = current_q(ctx)
        move = asyncio.ensure_future(move_joints(ctx, q_place))
        watch = None
        if nxt is not None and not nxt.resample:
            watch = asyncio.ensure_future(self._prescan_when_clear(ctx, q_from, q_place, nxt, refit))
        try:
            await move  # a failed or cancelled move raises here as itself
            if watch is not None:
                await watch  # the arm is at the place pose: the pass starts now if it had not yet
        finally:
            for t in (move, watch):
                if t is not None and not t.done():
                    t.cancel()
        sw.lap("move")
        try:
            with doing("plc"):
                await ctx.devices.plc.wait_for(lambda i: i.outfeed_ready, ctx.settings.place.outfeed_timeout_s)
        except TimeoutError:
            raise OutfeedTimeout(f"OUTFEED_READY not set within {ctx.settings.place.outfeed_timeout_s} s") from None
        sw.lap("outfeed")
        with doing("io"):
            await robot.set_digital_out(io.press_extend_do, False)
        deadline = time.monotonic() + ctx.settings.tool.press_timeout_s
        with doing("press"):
            while robot.tool_digital_in(io.press_at_end_tool_di) and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        sw.lap("release")
        ctx.holding_load = False
        cycle_ms = int((time.monotonic() - ctx.cycle_started_s) * 1000)
        ctx.memory = ctx.memory.delivered(cycle_ms)
        ctx.store.save(ctx.memory)
        if ctx.groups_left is not None:
            ctx.groups_left -= 1
            ctx.pallet_empty = ctx.groups_left <= 0
        self._advance_targets(ctx)
        if not ctx.resample_needed:
            if "model" in refit:  # fitted for this target already, while the arm moved
                ctx.csm = refit["model"]
            else:
                await self._refit_for_next_target(ctx)
        sw.lap("count_refit")
        ctx.decision(
            "placed",
            {"group": ctx.group_index, "cycle_ms": cycle_ms},
            {
                "groups_delivered": ctx.memory.groups_delivered,
                "groups_left": ctx.groups_left,
                "pallet_empty": ctx.pallet_empty,
                "resample": ctx.resample_needed,
                "motion_s": round(ctx.motion_s, 3),
                "vision_s": round(ctx.vision_s, 3),
            },
        )
        sw.log(prescan=refit.get("started_at"))
        ctx.new_cycle()
        return "placed"

    @staticmethod
    async def _transfer(ctx: CellContext, q_place: np.ndarray) -> None:
        """Carry the group clear of the stack before the move to the place pose (`states.transfer`): straight up
        to the clearance, then the base joint alone; both that way and the rest are checked before any motion,
        and refused (`PlacePathBlocked`) if they would take the load into the stack or below the pallet's top."""
        from cellctl.csm.kinematics import inverse
        from states.laser_scan import held_load
        from states.transfer import StackBox, base_turn, load_points, path_entry_m, rise_needed_m

        if ctx.survey is None:
            raise PlacePathBlocked("no stack estimate to check the place move against")
        st = ctx.settings.place
        r = ctx.recipe
        x, y, z = ctx.survey.corner_m
        stack = StackBox((x, y, z - r.group_size_m[2]), ctx.survey.yaw_rad, (r.group_size_m[0], r.group_size_m[1]))
        dh = nominal_dh(ctx)
        pts = load_points(held_load(ctx))
        q0 = current_q(ctx)
        ground = ctx.settings.pallet.top_z_m  # the pallet and the floor below it reach past the stack's footprint
        direct = await off_loop(path_entry_m, dh, q0, q_place, pts, stack, st.margin_m, ground)
        inputs = {
            "remaining_top_z_m": round(stack.corner_m[2], 4),
            "ground_z_m": round(ground, 4),
            "direct_entry_m": round(direct, 3),
        }
        if direct <= 0.0:
            ctx.decision("place_path", inputs, {"moves": ["place"]}, "the straight move keeps the load clear")
            return
        rise = rise_needed_m(dh, q0, pts, stack, st.clearance_m)
        T_up = flange_pose(ctx, q0)
        T_up[2, 3] += rise
        try:
            q_up = inverse(dh, T_up, q0)
        except NoIkSolution as exc:
            raise PlacePathBlocked(f"cannot rise {rise:.3f} m above the stack: {exc.message}") from None
        q_turn = base_turn(q_up, q_place)
        turn = await off_loop(path_entry_m, dh, q_up, q_turn, pts, stack, st.margin_m, ground)
        rest = await off_loop(path_entry_m, dh, q_turn, q_place, pts, stack, st.margin_m, ground)
        inputs.update({"rise_m": round(rise, 3), "turn_entry_m": round(turn, 3), "final_entry_m": round(rest, 3)})
        if turn > 0.0 or rest > 0.0:
            ctx.decision("place_path", inputs, {"moves": []}, "refused: the load would enter the stack or the pallet")
            raise PlacePathBlocked(
                f"the place move would take the load {max(turn, rest):.3f} m into the stack or below the pallet's top "
                f"(straight: {direct:.3f} m)",
                **inputs,
            )
        ctx.decision(
            "place_path", inputs, {"moves": ["rise", "turn", "place"]}, "the straight move would enter the stack"
        )
        if rise > 0.0:
            await move_linear(ctx, T_up)
        await move_joints(ctx, q_turn)

    @staticmethod
    def _next_layer(ctx: CellContext) -> NextLayer | None:
        """The next layer when `laser_scan` follows this delivery (None: the cell goes home after it)."""
        if ctx.survey is None or ctx.cycle_stop_requested:
            return None
        if ctx.groups_left is not None and ctx.groups_left - 1 <= 0:
            return None
        survey = ctx.survey.lowered(ctx.recipe.group_size_m[2])
        target = np.asarray(survey.rough_gap_center(ctx.recipe))
        resample = distance_to_samples(ctx, target) > ctx.settings.csm.resample_distance_m
        return NextLayer(survey, target, resample)

    @staticmethod
    async def _prescan_when_clear(
        ctx: CellContext, q_from: np.ndarray, q_to: np.ndarray, nxt: NextLayer, refit: dict[str, Any]
    ) -> None:
        """Refit the model for the next target, then start the next layer's first pass in the background once
        the rest of the place move keeps the arm and the group out of its sight lines."""
        from states import background
        from states.laser_scan import PRESCAN, acquire, aim_head, held_load, scan_centre, scan_plan, scan_sight_lines
        from states.occlusion import clear_from, path_fraction

        try:
            model = await off_loop(build_solver, ctx, nxt.target_m)
        except MODEL_FAULTS:
            return  # `place` refits (and finds the re-sampling) after the delivery, as without the pipeline
        refit["model"] = model
        corner = np.asarray(nxt.survey.corner_m, dtype=float)
        group = ctx.group_index + 1
        previous, ctx.csm = ctx.csm, model  # the scan's regions come from the model fitted for its target
        try:
            plan = scan_plan(ctx, corner, nxt.survey.yaw_rad, 0)
        except Exception:
            ctx.csm = previous
            raise
        # The head turns to the pass's first shot while the arm carries the group away: it needs no sight line
        # (the lasers are off), and the pass then starts where it is.
        aim = asyncio.ensure_future(Place._aim_quietly(ctx, aim_head(ctx, plan)))
        try:
            try:
                starts, ends = await off_loop(scan_sight_lines, ctx, plan)
            except Exception:
                ctx.csm = previous
                raise
            s_clear = await off_loop(clear_from, nominal_dh(ctx), q_from, q_to, starts, ends, held_load(ctx))
            log = logs.get_logger("cellctl.place")
            sensors = np.unique(np.round(ends, 3), axis=0).tolist()
            if s_clear is None:
                # the place pose itself is in the way: `laser_scan` scans once the arm is clear
                log.warning("next layer's scan not overlapped: the place pose is in its sight lines", sensors_m=sensors)
                await aim
                return
            while path_fraction(q_from, q_to, current_q(ctx)) < s_clear:
                await asyncio.sleep(CLEAR_POLL_S)
            await aim  # the pass's own first move finds the head there
        finally:
            aim.cancel()  # done by now, unless the place move failed
        refit["started_at"] = round(path_fraction(q_from, q_to, current_q(ctx)), 3)
        log.info(
            "next layer's scan starts along the place move",
            clear_from=round(s_clear, 3),
            at_fraction=refit["started_at"],
            sensors_m=sensors,
        )
        centre = scan_centre(ctx, corner, nxt.survey.yaw_rad)
        background.start(ctx, PRESCAN, acquire(ctx, plan, corner, centre, group, 0))

    @staticmethod
    async def _aim_quietly(ctx: CellContext, aim: Any) -> None:
        """The head's turn toward the next pass, whose failure is not the delivery's: logged, and the pass's own
        first move raises it in `laser_scan` if the unit is still at fault."""
        try:
            await aim
        except CellFault as exc:
            logs.get_logger("cellctl.place").warning("pan/tilt head not turned toward the next pass", fault=exc.code)

    @staticmethod
    async def _refit_for_next_target(ctx: CellContext) -> None:
        """The samples still cover the next target: weight the model toward it instead of re-sampling.

        A model that cannot be fitted there sends the cell through `sample` after all (never a fault here: the
        group is delivered).
        """
        try:
            ctx.csm = await off_loop(build_solver, ctx, ctx.scratch["target_estimate"])
        except MODEL_FAULTS as exc:
            ctx.resample_needed = True
            ctx.decision("csm_model", {}, {"refitted": False}, f"re-sampling: {exc}")

    @staticmethod
    def _advance_targets(ctx: CellContext) -> None:
        """The next gap is one group lower: move the expected corner down and see if CSM still covers it."""
        if ctx.survey is None:
            return
        h = ctx.recipe.group_size_m[2]
        ctx.survey = ctx.survey.lowered(h)
        target = ctx.survey.rough_gap_center(ctx.recipe)
        ctx.resample_needed = distance_to_samples(ctx, target) > ctx.settings.csm.resample_distance_m
        ctx.scratch["target_estimate"] = np.asarray(target)
