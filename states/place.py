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
from cellctl.faults import CellFault, LoadLost, NoIkSolution, OutfeedTimeout, PlacePathBlocked
from cellctl.fsm import State
from states.calibrate_csm import MODEL_FAULTS, build_solver
from states.common import (
    Stopwatch,
    current_q,
    distance_to_samples,
    flange_pose,
    move_joints,
    move_path,
    nominal_dh,
    off_loop,
)

CLEAR_POLL_S = 0.01  # how often the arm's progress along the place move is checked against the clear fraction
# A rise this small before the turn is `lift`'s draw-back having ended at the clearance already (within the arm's
# repeatability and the IK's rounding): not worth a stop of its own; the turn is checked from where the arm is.
RISE_MIN_M = 0.002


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
        moves, radii = await self._carry(ctx, q_place)
        sw.lap("transfer")
        q_from = moves[-2].q  # where the last move, the joint move to the place pose, starts
        move = asyncio.ensure_future(move_path(ctx, moves, radii))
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
        if not robot.tool_digital_in(io.press_at_end_tool_di):
            raise LoadLost("press feedback dropped while carrying the group")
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
        # This group's cycle ends here; what follows (the wait out of the next scan's way, the refit) is the next
        # group's work and is charged to its cycle, motion included (`_start_next_cycle`).
        t_delivered = time.monotonic()
        cycle_ms = int((t_delivered - ctx.cycle_started_s) * 1000)
        motion_s = ctx.motion_s
        ctx.memory = ctx.memory.delivered(cycle_ms)
        ctx.store.save(ctx.memory)
        if ctx.groups_left is not None:
            ctx.groups_left -= 1
            ctx.pallet_empty = ctx.groups_left <= 0
        self._advance_targets(ctx)
        # prepared but not started along the place move: the place pose is in the next pass's sight lines
        blocked = watch is not None and "pass" in refit and "started_at" not in refit
        if nxt is not None and blocked and self._scan_follows(ctx):
            q_wait = refit.get("wait")  # found while the arm carried the group (`_prescan_when_clear`)
            ctx.decision(
                "scan_wait",
                {"q_place": np.round(q_place, 4).tolist()},
                {"q_wait": None if q_wait is None else np.round(q_wait, 4).tolist()},
                "the place pose is in the next pass's sight lines"
                + ("" if q_wait is not None else "; no waiting pose clear of it: laser_scan parks at home"),
            )
            if q_wait is not None:  # the move and the pass as the background work `laser_scan` awaits
                from states import background
                from states.laser_scan import PRESCAN

                group = ctx.group_index + 1
                background.start(ctx, PRESCAN, self._wait_and_scan(ctx, q_place, q_wait, nxt, refit, group))
        await self._model_for_next_target(ctx, refit)
        sw.lap("count_refit")
        ctx.decision(
            "placed",
            {"group": ctx.group_index, "cycle_ms": cycle_ms},
            {
                "groups_delivered": ctx.memory.groups_delivered,
                "groups_left": ctx.groups_left,
                "pallet_empty": ctx.pallet_empty,
                "resample": ctx.resample_needed,
                "motion_s": round(motion_s, 3),
                "vision_s": round(ctx.vision_s, 3),
            },
        )
        sw.log(prescan=refit.get("started_at"))
        self._start_next_cycle(ctx, t_delivered, ctx.motion_s - motion_s)
        return "placed"

    @staticmethod
    def _start_next_cycle(ctx: CellContext, started_s: float, motion_s: float) -> None:
        """The next group's bookkeeping, its cycle started at the delivery with the motion since then."""
        ctx.new_cycle()
        ctx.cycle_started_s = started_s
        ctx.motion_s = motion_s

    @staticmethod
    async def _carry(ctx: CellContext, q_place: np.ndarray) -> tuple[list[Any], list[float]]:
        """The way from the lifted pose to the place pose and its blend radii (`plan_carry`), checked before any
        motion: planned by `lift` while the arm rose (`plan_carry_ahead`) when the arm stands where that plan
        starts, else here. Records the `place_path` decision.

        Raises:
            PlacePathBlocked: the way would take the load into the stack or the pallet (never driven).
        """
        q_lifted = current_q(ctx)
        plan = planned_carry(ctx, q_lifted, q_place)
        if plan is None:
            plan = await plan_carry(ctx, q_lifted, q_place)
        inputs, outcome, reason = plan.decision
        ctx.decision("place_path", inputs, outcome, reason)
        if plan.refused is not None:
            raise plan.refused
        return plan.moves, plan.radii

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

        corner = np.asarray(nxt.survey.corner_m, dtype=float)
        group = ctx.group_index + 1
        prepared = refit.get("pass")  # a second watch (`_wait_clear_of_scan`) reuses the first one's model and plan
        if prepared is None:
            try:
                model = await off_loop(build_solver, ctx, nxt.target_m)
            except MODEL_FAULTS:
                return  # `place` refits (and finds the re-sampling) after the delivery, as without the pipeline
            refit["model"] = model
            previous, ctx.csm = ctx.csm, model  # the scan's regions come from the model fitted for its target
            try:
                plan = scan_plan(ctx, corner, nxt.survey.yaw_rad, 0)
            except Exception:
                ctx.csm = previous
                raise
        else:
            plan = prepared[0]
        # The head turns to the pass's first shot while the arm carries the group away: it needs no sight line
        # (the lasers are off), and the pass then starts where it is.
        aim = asyncio.ensure_future(Place._aim_quietly(ctx, aim_head(ctx, plan)))
        try:
            if prepared is None:
                try:
                    starts, ends = await off_loop(scan_sight_lines, ctx, plan)
                except Exception:
                    ctx.csm = previous
                    raise
                refit["pass"] = (plan, starts, ends)
            else:
                _, starts, ends = prepared
            s_clear = await off_loop(clear_from, nominal_dh(ctx), q_from, q_to, starts, ends, held_load(ctx))
            log = logs.get_logger("cellctl.place")
            sensors = np.unique(np.round(ends, 3), axis=0).tolist()
            if s_clear is None:
                # the place pose itself is in the way: `laser_scan` scans once the arm is clear
                log.warning("next layer's scan not overlapped: the place pose is in its sight lines", sensors_m=sensors)
                refit["wait"] = await Place._wait_pose(ctx, q_to, nxt, refit)  # for after the delivery
                await aim
                return
            while not on_leg_past(q_from, q_to, current_q(ctx), s_clear):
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
    def _scan_follows(ctx: CellContext) -> bool:
        """`laser_scan` comes after this delivery (no cycle stop meanwhile, groups left, no re-sampling)."""
        return not (ctx.cycle_stop_requested or ctx.pallet_empty or ctx.resample_needed or ctx.survey is None)

    @staticmethod
    async def _wait_pose(
        ctx: CellContext, q_place: np.ndarray, nxt: NextLayer, refit: dict[str, Any]
    ) -> np.ndarray | None:
        """Where the arm waits out the next pass when the place pose stands in its sight lines (the default pallet's
        lower layers: the lines from the stack's face to the pan/tilt head and the cameras pass where the arm is at
        the outfeed); None: nowhere, `laser_scan` parks the arm at home as before. Worked out while the arm carries
        the group to the place pose; nothing moves here.

        Otherwise `laser_scan` parks the arm at home before it scans, and the insertion then turns the elbow over
        from home and comes down over the top of the stack: place -> home 2.34 s, home -> approach 2.5 s over the
        top and 0.5-1 s down (controller profiles, default pallet). From the waiting poses (`wait_poses`: home's
        upright posture in the working branch) it is 1.25 s there and about 2 s to the approach, and the pass
        starts during the first move (`_wait_and_scan`). A waiting pose must be clear of every sight line of the
        pass and reached from the place pose by one checked joint move (`moves_clear_of_stack`, the empty tool
        against the stack).
        """
        from states.occlusion import TOOL_BOX, pose_clear
        from states.transfer import TOOL_MARGIN_M, StackBox, empty_tool_points, moves_clear_of_stack

        r = ctx.recipe  # the stack after this delivery: the next layer's survey
        stack = StackBox(tuple(nxt.survey.corner_m), nxt.survey.yaw_rad, (r.group_size_m[0], r.group_size_m[1]))
        _, starts, ends = refit["pass"]
        dh = nominal_dh(ctx)
        pts = empty_tool_points(ctx.settings.tool.juncture_m[2])
        for q_wait in wait_poses(ctx, nxt):
            if not await off_loop(pose_clear, dh, q_wait, starts, ends, TOOL_BOX):
                continue
            way = await off_loop(
                moves_clear_of_stack, dh, q_place, q_wait, pts, stack, TOOL_MARGIN_M, ctx.settings.place.clearance_m
            )
            if way is not None and len(way) == 1:
                return q_wait
        return None

    @staticmethod
    async def _wait_and_scan(
        ctx: CellContext, q_place: np.ndarray, q_wait: np.ndarray, nxt: NextLayer, refit: dict[str, Any], group: int
    ) -> Any:
        """The background work (`states.background`, PRESCAN) that `laser_scan` awaits: the joint move to the
        waiting pose, and the next pass started along it once the rest of the move keeps the arm out of every
        sight line (`states.occlusion.clear_from`). Run beside the state handlers, so `place` ends at the delivery
        as before (a CYCLE STOP pressed after it finishes the next group, as before); the daemon cancels it (and a
        cancelled move stops the arm) on a fault, a halt, or when the cell goes anywhere but `laser_scan`.

        Returns:
            The pass (`states.laser_scan.ScanPass`).
        """
        from states.laser_scan import acquire, scan_centre
        from states.occlusion import TOOL_BOX, clear_from, path_fraction

        plan, starts, ends = refit["pass"]
        move = asyncio.ensure_future(move_joints(ctx, q_wait))
        scan = None
        try:
            s_clear = await off_loop(clear_from, nominal_dh(ctx), q_place, q_wait, starts, ends, TOOL_BOX)
            # (never None: the waiting pose was checked clear; else the arm would have to get there first)
            start_at = 1.0 if s_clear is None else s_clear
            while not move.done() and path_fraction(q_place, q_wait, current_q(ctx)) < start_at:
                await asyncio.sleep(CLEAR_POLL_S)
            if move.done():
                await move  # a failed move raises here as itself, before anything is captured
            corner = np.asarray(nxt.survey.corner_m, dtype=float)
            centre = scan_centre(ctx, corner, nxt.survey.yaw_rad)
            logs.get_logger("cellctl.place").info(
                "next layer's scan starts along the move to the waiting pose",
                clear_from=None if s_clear is None else round(s_clear, 3),
                at_fraction=round(path_fraction(q_place, q_wait, current_q(ctx)), 3),
            )
            scan = asyncio.ensure_future(acquire(ctx, plan, corner, centre, group, 0))
            await move
            return await scan
        finally:
            for t in (move, scan):
                if t is not None and not t.done():
                    t.cancel()

    @staticmethod
    async def _aim_quietly(ctx: CellContext, aim: Any) -> None:
        """The head's turn toward the next pass, whose failure is not the delivery's: logged, and the pass's own
        first move raises it in `laser_scan` if the unit is still at fault."""
        try:
            await aim
        except CellFault as exc:
            logs.get_logger("cellctl.place").warning("pan/tilt head not turned toward the next pass", fault=exc.code)

    @staticmethod
    async def _model_for_next_target(ctx: CellContext, refit: dict[str, Any]) -> None:
        """The CSM model for the next target when the samples still cover it: the one fitted while the arm moved
        (`_prescan_when_clear`), else fitted now when `laser_scan` follows. When the cell goes home instead (the
        pallet's last group, a cycle stop) no model is fitted: the next start surveys, samples and fits its own
        (`calibrate_csm`), and the fit was 0.3 s with the arm standing at the outfeed."""
        if ctx.resample_needed:
            return
        if "model" in refit:  # fitted for this target already, while the arm moved
            ctx.csm = refit["model"]
        elif Place._scan_follows(ctx):
            await Place._refit_for_next_target(ctx)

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


CARRY_KEY = "carry_plan"  # ctx.scratch: the carry `lift` planned while the arm rose (`plan_carry_ahead`)
# How near the lifted pose the carry was planned from the arm must stand for `place` to take that plan (rad, every
# joint): six joints off by 2e-4 rad move no point of the arm or the load (at most 1.4 m from any axis) by more than
# 6 x 2e-4 x 1.4 m = 1.7 mm, against the stack's margin of `place.margin_m` (3 cm). The controller ends a linear
# move at its nominal IK of the target, which is where the plan starts (the twin's emulator: within 1.5e-5 rad,
# the log's 5 decimals).
CARRY_PLAN_TOL_RAD = 2e-4


@dataclass(frozen=True)
class CarryPlan:
    """The carry out of the slot to the place pose, checked against the stack (`plan_carry`): the moves
    (`states.transfer.Move`, the draw-back first) and their blend radii, with the `place_path` decision (inputs,
    outcome, reason) to record when it is driven. `refused`: the way would take the load into the stack or the
    pallet (no moves). (Where it starts and ends is kept beside it, `plan_carry_ahead`.)"""

    moves: list[Any]
    radii: list[float]
    decision: tuple[dict[str, Any], dict[str, Any], str]
    refused: PlacePathBlocked | None = None


async def plan_carry(ctx: CellContext, q_lifted: np.ndarray, q_place: np.ndarray) -> CarryPlan:
    """The way from the lifted pose to the place pose, and the blend radius at each of its corners: the
    draw-back out of the slot (`states.lift.draw_back_end`, rising to the clearance), then clear of the stack
    (`states.transfer`): straight up to the clearance if the draw-back could not rise so far, the base joint
    alone, and the joint move to the place pose (or that move at once when it keeps the load clear). Every move,
    and every blend's cut at a corner (`states.blends`), is checked against the remaining stack and the pallet's
    top; a way that would take the load into either is refused (`CarryPlan.refused`), never driven. A corner
    whose cut is not clear at any radius is stopped at, as before. Nothing moves here, nothing on ctx changes.

    Raises:
        PlacePathBlocked: no stack estimate, or the draw-back or the rise is out of reach.
    """
    from cellctl.csm.kinematics import inverse
    from states.blends import blend_radii
    from states.laser_scan import held_load
    from states.lift import draw_back_end
    from states.transfer import Move, base_turn, load_points, path_entry_m, remaining_stack, rise_needed_m

    stack = remaining_stack(ctx)
    if stack is None:
        raise PlacePathBlocked("no stack estimate to check the place move against")
    st = ctx.settings.place
    dh = nominal_dh(ctx)
    pts = load_points(held_load(ctx))
    q_lifted = np.asarray(q_lifted, dtype=float)
    q_place = np.asarray(q_place, dtype=float)
    try:
        q0 = inverse(dh, draw_back_end(ctx, flange_pose(ctx, q_lifted), q_lifted), q_lifted)
    except NoIkSolution as exc:
        raise PlacePathBlocked(f"cannot draw the group back out of the slot: {exc.message}") from None
    moves = [Move("linear", q0)]
    names = ["draw_back"]
    ground = ctx.settings.pallet.top_z_m  # the pallet and the floor below it reach past the stack's footprint
    direct = await off_loop(path_entry_m, dh, q0, q_place, pts, stack, st.margin_m, ground)
    inputs = {
        "remaining_top_z_m": round(stack.corner_m[2], 4),
        "ground_z_m": round(ground, 4),
        "direct_entry_m": round(direct, 3),
    }
    if direct > 0.0:
        rise = rise_needed_m(dh, q0, pts, stack, st.clearance_m)
        T_up = flange_pose(ctx, q0)
        T_up[2, 3] += rise
        q_up = q0
        if rise > RISE_MIN_M:
            try:
                q_up = inverse(dh, T_up, q0)
            except NoIkSolution as exc:
                raise PlacePathBlocked(f"cannot rise {rise:.3f} m above the stack: {exc.message}") from None
            moves.append(Move("linear", q_up))
            names.append("rise")
        q_turn = base_turn(q_up, q_place)
        turn = await off_loop(path_entry_m, dh, q_up, q_turn, pts, stack, st.margin_m, ground)
        rest = await off_loop(path_entry_m, dh, q_turn, q_place, pts, stack, st.margin_m, ground)
        inputs.update({"rise_m": round(rise, 3), "turn_entry_m": round(turn, 3), "final_entry_m": round(rest, 3)})
        if turn > 0.0 or rest > 0.0:
            refused = PlacePathBlocked(
                f"the place move would take the load {max(turn, rest):.3f} m into the stack or below the pallet's "
                f"top (straight: {direct:.3f} m)",
                **inputs,
            )
            no_moves: dict[str, Any] = {"moves": []}
            decision = (inputs, no_moves, "refused: the load would enter the stack or the pallet")
            return CarryPlan([], [], decision, refused)
        moves.append(Move("joint", q_turn))
        names.append("turn")
    moves.append(Move("joint", q_place))
    names.append("place")
    radii = await off_loop(blend_radii, dh, q_lifted, moves, pts, stack, st.margin_m, ground)
    reason = "the straight move keeps the load clear" if direct <= 0.0 else "the straight move would enter the stack"
    return CarryPlan(moves, radii, (inputs, {"moves": names, "blend_m": radii}, reason))


async def plan_carry_ahead(ctx: CellContext, q_lifted: np.ndarray) -> None:
    """`lift`'s part: the carry planned from the pose the rise ends at, while the arm rises, kept in
    `ctx.scratch[CARRY_KEY]` for `place` (`planned_carry`) with whatever the planning raised (it is `place`'s
    fault, raised there, never `lift`'s)."""
    q_place = np.asarray(ctx.settings.place.place_q_rad, dtype=float)
    ctx.scratch.pop(CARRY_KEY, None)
    try:
        result: CarryPlan | Exception = await plan_carry(ctx, q_lifted, q_place)
    except Exception as exc:
        result = exc
    ctx.scratch[CARRY_KEY] = (getattr(ctx, "cycle_id", None), np.asarray(q_lifted, dtype=float), q_place, result)


def planned_carry(ctx: CellContext, q_lifted: np.ndarray, q_place: np.ndarray) -> CarryPlan | None:
    """The carry `lift` planned (`plan_carry_ahead`), if it was planned for this cycle from where the arm stands
    (within `CARRY_PLAN_TOL_RAD`) to `q_place`; None: `place` plans it itself. Taken once (a retried `place`
    plans anew).

    Raises:
        What the planning raised (PlacePathBlocked), as itself.
    """
    ahead = ctx.scratch.pop(CARRY_KEY, None)
    if ahead is None:
        return None
    cycle, q_from, q_to, result = ahead
    if cycle != getattr(ctx, "cycle_id", None) or not np.array_equal(q_to, np.asarray(q_place, dtype=float)):
        return None
    if float(np.max(np.abs(q_from - np.asarray(q_lifted, dtype=float)))) > CARRY_PLAN_TOL_RAD:
        return None
    if isinstance(result, Exception):
        raise result
    return result  # type: ignore[no-any-return]


ON_LEG_RAD = 1e-3
"""How near the straight joint path of a move the arm must be to count as on it (rad, any joint): inside a blend
into that move it is off it by the rest of the move before (`on_leg_past`)."""


def on_leg_past(q0: np.ndarray, q1: np.ndarray, q: np.ndarray, s: float) -> bool:
    """The arm at q is on the straight joint path q0 -> q1 and at least the fraction s along it. Before that move,
    and inside the blend that turns into it from the move before, it is not on it: what a check of that move's
    straight path (the next pass's sight lines, `states.occlusion.clear_from`) does not cover."""
    from states.occlusion import path_fraction

    q0, q1, q = (np.asarray(v, dtype=float) for v in (q0, q1, q))
    u = path_fraction(q0, q1, q)
    return u >= s and float(np.max(np.abs(q - (q0 + u * (q1 - q0))))) <= ON_LEG_RAD


def wait_poses(ctx: CellContext, nxt: NextLayer) -> list[np.ndarray]:
    """Where the empty arm may wait out the next layer's scan, nearest its insertion first: home's upright
    posture in the working branch (`states.sample.work_seed`, elbow up) turned to the base angle of the next
    approach (from the rough target: `insert` re-plans it from the located gap), then not turned."""
    from cellctl.poses import face_axes
    from states.common import juncture_q
    from states.insert import APPROACH_STANDOFF_M
    from states.sample import branch_seed, work_seed

    upright = work_seed(ctx.settings.robot.home_q_rad)
    _, into = face_axes(nxt.survey.yaw_rad)
    try:
        q_app = juncture_q(ctx, nxt.target_m - into * APPROACH_STANDOFF_M, into, branch_seed(ctx))
    except NoIkSolution:
        return [upright]
    turned = upright.copy()
    turned[0] = float(q_app[0])
    return [turned, upright]
