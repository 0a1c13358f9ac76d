"""insert: approach the located gap, refresh the CSM model with cue samples taken there, then slide the finger in.

The approach point stands off the front face along the insertion direction; the cue samples taken there are the
ones nearest the target, so the final model is the most accurate one the cell ever has for this gap (paper 000:
samples near the target get the most weight). The stored camera-space observations of the gap are located
again with that model before the final motion.
"""

from __future__ import annotations

import numpy as np

from cellctl import faults
from cellctl.context import CellContext, StateHandler
from cellctl.fsm import State
from states.calibrate_csm import MODEL_FAULTS, build_solver
from states.common import (
    Stopwatch,
    current_q,
    flange_pose,
    juncture_q,
    move_linear,
    off_loop,
    sample_cues,
)
from states.fit_corner import fit
from states.laser_scan import locate_scan
from states.locate_gap import locate
from states.sample import branch_seed
from states.transfer import move_clear

APPROACH_STANDOFF_M = 0.10
# The finger closes in on the face at the linear speed up to this distance, then goes in at the insertion speed:
# several times the face's location error, so the slow part still starts in free air.
ENTRY_STANDOFF_M = 0.02
# What a failed model refresh may raise without stopping the insertion (robot and PLC faults still do).
REFRESH_FAULTS = (
    *MODEL_FAULTS,
    faults.CuesNotVisible,
    faults.CameraTimeout,
    faults.FrameInvalid,
    faults.CornerFitFailed,
    faults.GapNotFound,
    faults.GapNotVerified,
)


class Insert(StateHandler):
    """Approach, re-sample, re-locate, then straight in: briskly to just off the face, slowly into the slot."""

    state = State.INSERT
    timeout_s = 60.0

    async def run(self, ctx: CellContext) -> str:
        gap = ctx.gap
        direction = np.asarray(gap.insertion_dir, dtype=float)
        direction[2] = 0.0
        direction /= np.linalg.norm(direction)
        approach = np.asarray(gap.centre, dtype=float) - direction * APPROACH_STANDOFF_M
        sw = Stopwatch("insert")
        q_app = juncture_q(ctx, approach, direction, branch_seed(ctx))  # the cue samples' IK branch
        sw.lap("plan")
        await move_clear(ctx, q_app, "the approach pose")  # from home or the place pose: over the top if need be
        sw.lap("approach")
        # Samples during an ordinary motion: refresh the model right where the finger will go.
        previous_gap, previous_csm = gap, ctx.csm
        try:
            await sample_cues(ctx)
            sw.lap("refresh_cues")
            ctx.csm = await off_loop(build_solver, ctx, gap.centre)
            sw.lap("refresh_model")
            await off_loop(locate_scan, ctx, ctx.scan)
            await off_loop(fit, ctx)
            await off_loop(locate, ctx)
            gap = ctx.gap
            ctx.decision(
                "csm_refresh",
                {"target_m": np.asarray(gap.centre).tolist()},
                {"refreshed": True, "gap": gap.summary()},
                "samples at the approach pose",
            )
        except REFRESH_FAULTS as exc:
            # A failed refresh keeps the model and the gap found with it: both passed their own checks.
            ctx.gap, ctx.csm, gap = previous_gap, previous_csm, previous_gap
            ctx.decision("csm_refresh", {}, {"refreshed": False}, f"kept the previous model: {exc}")
        sw.lap("refresh_locate")
        target = np.asarray(gap.centre, dtype=float) + direction * ctx.recipe.insert_depth_m
        approach = np.asarray(gap.centre, dtype=float) - direction * APPROACH_STANDOFF_M
        q_app2 = juncture_q(ctx, approach, direction, current_q(ctx))
        q_in = juncture_q(ctx, target, direction, q_app2)
        entry = np.asarray(gap.centre, dtype=float) - direction * ENTRY_STANDOFF_M
        ctx.insert_plan = {
            "target_m": target.tolist(),
            "approach_m": approach.tolist(),
            "entry_m": entry.tolist(),
            "direction": direction.tolist(),
            "q_insert": q_in.tolist(),
        }
        ctx.decision(
            "insert_plan",
            {"gap_center_m": np.asarray(gap.centre).tolist()},
            ctx.insert_plan,
            "CSM-located gap, nominal IK",
        )
        q_entry = juncture_q(ctx, entry, direction, q_app2)
        sw.lap("plan")
        # Straight on from the first approach pose to the re-located gap's entry: one linear move in free air (both
        # ends stand off the face, the entry by ENTRY_STANDOFF_M), instead of a joint move to the re-located
        # approach pose (a few mrad away), a stop there, and then the line. The last ENTRY_STANDOFF_M + depth
        # still run along the insertion direction, slowly.
        await move_linear(ctx, flange_pose(ctx, q_entry))
        sw.lap("to_entry")
        await move_linear(ctx, flange_pose(ctx, q_in), speed_mps=ctx.settings.robot.insert_speed_mps)
        sw.lap("into_slot")
        sw.log()
        return "inserted"
