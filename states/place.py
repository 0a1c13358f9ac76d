"""place: carry the group to the outfeed, wait for OUTFEED_READY, release, count it (persisted at once)."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.faults import OutfeedTimeout
from cellctl.fsm import State
from states.calibrate_csm import MODEL_FAULTS, build_solver
from states.common import distance_to_samples, move_joints, off_loop


class Place(StateHandler):
    """The group counts as delivered only once the press is open at the outfeed: never counted twice."""

    state = State.PLACE
    timeout_s = 120.0

    async def run(self, ctx: CellContext) -> str:
        robot = ctx.devices.robot
        io = ctx.settings.robot.io
        await move_joints(ctx, ctx.settings.place.place_q_rad)
        try:
            await ctx.devices.plc.wait_for(lambda i: i.outfeed_ready, ctx.settings.place.outfeed_timeout_s)
        except TimeoutError:
            raise OutfeedTimeout(f"OUTFEED_READY not set within {ctx.settings.place.outfeed_timeout_s} s") from None
        await robot.set_digital_out(io.press_extend_do, False)
        deadline = time.monotonic() + ctx.settings.tool.press_timeout_s
        while robot.tool_digital_in(io.press_at_end_tool_di) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        ctx.holding_load = False
        cycle_ms = int((time.monotonic() - ctx.cycle_started_s) * 1000)
        ctx.memory = ctx.memory.delivered(cycle_ms)
        ctx.store.save(ctx.memory)
        if ctx.groups_left is not None:
            ctx.groups_left -= 1
            ctx.pallet_empty = ctx.groups_left <= 0
        self._advance_targets(ctx)
        if not ctx.resample_needed:
            await self._refit_for_next_target(ctx)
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
        ctx.new_cycle()
        return "placed"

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
