"""sample: observe the tool's cues at planned poses near the next target (CSM samples)."""

from __future__ import annotations

import asyncio
import math

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.csm.sampling import SampleStore, plan_samples
from cellctl.fsm import State
from states.common import add_cue_samples, capture_cues, move_joints, nominal_dh


def target_estimate(ctx: CellContext) -> np.ndarray:
    """The best guess of the next gap centre: the last located gap lowered, or the survey's rough gap."""
    if "target_estimate" in ctx.scratch:
        return np.asarray(ctx.scratch["target_estimate"], dtype=float)
    return ctx.survey.rough_gap_center(ctx.recipe)


# Kept between the lowest part of the tool and the pallet's top while sampling, m.
PALLET_MARGIN_M = 0.02
# ctx.scratch key: joint angles of the last sampling plan's centre pose, the IK branch every CSM-positioned pose
# (sampling, approach, insertion) is solved in.
BRANCH_KEY = "csm_branch_q"


def branch_seed(ctx: CellContext) -> np.ndarray:
    """The IK seed of every pose the CSM positions: the branch the cue samples were taken in.

    The cell's approach poses lie where two IK branches (elbow signs) are about equally near the home pose:
    seeded from wherever the arm happened to be (home, a sampling pose, the place pose), the nominal IK picked
    one or the other from layer to layer and even between the sampling plan and the insertion of one layer. The
    arm's kinematic error differs between branches, so an insertion in the other branch than the samples does
    not get the error the CSM model absorbed: on the pallet bench the vertical insertion error was 1.3-6.7 mm
    (mean 2.8) with the branches mismatched, 0.05-1.4 mm with them matched. Home until the first plan.
    """
    return np.asarray(ctx.scratch.get(BRANCH_KEY, ctx.settings.robot.home_q_rad), dtype=float)


def lowest_juncture_z(ctx: CellContext) -> float:
    """How low the juncture may go while sampling: the lowest cue (the lowest part of the tool below the
    juncture in the insertion posture, flange y up) and the blade stay `PALLET_MARGIN_M` above the pallet."""
    s = ctx.settings
    cues = np.asarray(s.tool.cue_positions_m, dtype=float).reshape(-1, 3)
    below = max(0.5 * s.tool.finger_thickness_m, float(np.max(s.tool.juncture_m[1] - cues[:, 1])))
    return float(s.pallet.top_z_m + below + PALLET_MARGIN_M)


class Sample(StateHandler):
    """Visit the sampling plan's poses, lighting each cue LED in turn, and store the samples."""

    state = State.SAMPLE
    timeout_s = 180.0

    async def run(self, ctx: CellContext) -> str:
        s = ctx.settings
        if ctx.samples is None:
            ctx.samples = SampleStore(max_age_s=s.csm.max_sample_age_s)
        target = target_estimate(ctx)
        fresh = not ctx.samples.cameras
        n_poses = s.csm.samples_per_target if fresh else s.csm.resample_poses
        direction = ctx.survey.insertion_direction()
        seed = self._seed(ctx, target, direction)
        plan = plan_samples(
            nominal_dh(ctx),
            target,
            direction,
            seed,
            n_poses=n_poses,
            min_poses=max(3, n_poses // 2),
            standoff_m=s.csm.sample_standoff_m,
            spread_m=s.csm.sample_radius_m,
            tilt_rad=math.radians(s.csm.sample_tilt_deg),
            juncture_flange_m=np.asarray(s.tool.juncture_m),
            min_juncture_z_m=lowest_juncture_z(ctx),
            seed=ctx.memory.cycles_total,
        )
        ctx.scratch[BRANCH_KEY] = seed  # the centre pose: later plans and the insertion stay in its branch
        # Each pose's frames are decoded off the loop while the arm goes on to the next pose and captures there.
        decoding: list[asyncio.Future[int]] = []
        try:
            for q in plan.poses:
                await move_joints(ctx, q)
                cap = await capture_cues(ctx)
                decoding.append(asyncio.ensure_future(add_cue_samples(ctx, cap)))
            added = sum(await asyncio.gather(*decoding))  # the first CuesNotVisible is this state's fault
        finally:
            for d in decoding:
                d.cancel()
        ctx.store.save_samples(ctx.samples.samples())
        ctx.decision(
            "sampled",
            {"target_m": target.tolist(), "poses": len(plan)},
            {"samples_added": added, "per_camera": {c: ctx.samples.count(c) for c in ctx.samples.cameras}},
        )
        return "sampled"

    @staticmethod
    def _seed(ctx: CellContext, target: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The plan's centre pose: in the branch of the earlier samples (`branch_seed`), from home the first time."""
        from states.common import juncture_q

        standoff = ctx.settings.csm.sample_standoff_m
        return juncture_q(ctx, target - standoff * direction, direction, branch_seed(ctx))
