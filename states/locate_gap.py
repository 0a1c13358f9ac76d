"""locate_gap: the slot's centre, height, width and insertion direction from the front face and the spots that
fell into the gap, each verified two ways; a doubtful gap is never inserted into."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.faults import CellFault, GapNotVerified
from cellctl.fsm import State
from cellctl.recording import checks
from states.common import off_loop

# The edge-radius fits of the recipe's last groups, the latest attempt's of each (the bags of one recipe are alike):
# their median is the radius of the ceiling's and the slot ends' edges, and keeps a fit collapsed by spots pushed off
# the arc from raising the slot's top (`cellctl.vision.stack.locate_gap`'s `edge_radius_fits_m`). A group's own
# attempts are not among them: they fit the same edge from the same spots and collapse together.
EDGE_GROUPS_KEPT = 16
# Gap rescans of a round (`ctx.retries`) after which the finger may move toward the better-bounded edge.
FINGER_MOVE_AFTER_RESCANS = 2


def finger_may_move(rescans: int, max_rescans: int) -> bool:
    """Whether an attempt after `rescans` gap rescans of its round may move the finger toward the better-bounded
    edge (`locate_gap`'s `offset_finger`): from the `FINGER_MOVE_AFTER_RESCANS`-th on, or on the round's last
    attempt when the budget (`max_rescans`) is smaller."""
    return rescans >= min(FINGER_MOVE_AFTER_RESCANS, max_rescans)


def _edge_fits(ctx: CellContext) -> dict[tuple[str, int], float]:
    fits: dict[str, dict[tuple[str, int], float]] = ctx.scratch.setdefault("edge_radius_fits", {})
    return fits.setdefault(ctx.recipe_name, {})


def keep_edge_fit(ctx: CellContext, gap_checks: Any) -> None:
    """Keep an attempt's own edge-radius fit (found or refused) as its group's, for the other groups' attempts."""
    fit = gap_checks.get("edge_radius_fit_m") if isinstance(gap_checks, dict) else None
    if fit is not None:
        fits = _edge_fits(ctx)
        key = (ctx.memory.pallet_id, ctx.group_index)
        fits.pop(key, None)
        fits[key] = float(fit)  # the newest last
        for old in list(fits)[:-EDGE_GROUPS_KEPT]:
            del fits[old]


def other_groups_fits(ctx: CellContext) -> list[float]:
    """The kept fits of the recipe's groups but this one, oldest first."""
    me = (ctx.memory.pallet_id, ctx.group_index)
    return [v for k, v in _edge_fits(ctx).items() if k != me]


def gap_params(ctx: CellContext) -> dict[str, Any]:
    """The keywords `locate_gap` is called with (what the decision records besides the spots and the corner)."""
    from cellctl.vision.stack import frame_uncertainty, rough_gap

    # How far the located spots near the gap may be off together: the CSM's location sigma there, calibrated.
    sigma = ctx.csm.location_sigma_m(rough_gap(ctx.corner, ctx.recipe).centre)
    return {
        "beam_origins": ctx.scan.origins_m,
        "finger_thickness_m": ctx.settings.tool.finger_thickness_m,
        "finger_width_m": ctx.settings.tool.finger_width_m,
        "min_clearance_m": ctx.settings.vision.min_clearance_m,
        "frame_uncertainty_m": frame_uncertainty(float(sigma[2])),
        "location_sigma_m": float(sigma[2]),
        # The finger moves toward the better-bounded edge once rescans have not made the middle enough: a fresh
        # pass's slot the middle does not fit is rescanned twice first (more spots, a better measured slot: on the
        # default pallet the last layer's second rescan found it in the middle, claimed 4.2 mm, insertion error
        # 1.7 mm, where the move after one rescan claimed 3.0 and erred by 3.9), but more rescans rarely help after
        # that. With the move on the round's last attempt only, the pallet bench's scenario 21 lost its bottom group
        # (bench/gap_rerun.py --offset-finger yes: 2 of 16 attempts claimed 3.0 mm with the move, neither a last).
        # (A budget of fewer rescans moves it on the round's last attempt, as before.)
        "offset_finger": finger_may_move(ctx.retries.get(State.LOCATE_GAP.label, 0), ctx.settings.vision.max_rescans),
        "edge_radius_fits_m": other_groups_fits(ctx),
    }


def locate(ctx: CellContext, params: dict[str, Any] | None = None) -> None:
    """Locate the gap from `ctx.scan` and `ctx.corner` into `ctx.gap` (raises the gap faults)."""
    from cellctl.vision.stack import locate_gap

    params = gap_params(ctx) if params is None else params
    t0 = time.monotonic()
    try:
        gap = locate_gap(ctx.scan.points_m, ctx.corner, ctx.recipe, **params)
    finally:
        ctx.vision_s += time.monotonic() - t0
    if not gap.verified:
        raise GapNotVerified("gap found one way only", **gap.summary())
    ctx.gap = gap


class LocateGap(StateHandler):
    """Found and verified, or a RETRY fault (rescan); GapTooSmall stops the cell."""

    state = State.LOCATE_GAP
    timeout_s = 10.0

    async def run(self, ctx: CellContext) -> str:
        params = await off_loop(gap_params, ctx)  # a CSM fit about the gap: not on the loop that polls the PLC
        # Recorded with everything `cellctl replay --check` needs to locate it again, refused or found: a refusal
        # is a decision too (the post-mortem of a pallet that stopped on GapTooSmall starts from its spots).
        try:
            await off_loop(locate, ctx, params)
        except CellFault as exc:
            keep_edge_fit(ctx, exc.context.get("gap", exc.context).get("checks"))
            inputs = checks.gap_inputs(ctx.scan.points_m, ctx.corner, ctx.recipe, **params)
            await off_loop(ctx.decision, "locate_gap", inputs, checks.error_outcome(exc), "refused")
            raise
        keep_edge_fit(ctx, ctx.gap.checks)
        ctx.decision(
            "locate_gap",
            checks.gap_inputs(ctx.scan.points_m, ctx.corner, ctx.recipe, **params),
            checks.plain(ctx.gap),
            "verified two ways",
        )
        if ctx.recorder is not None:
            from cellctl.telemetry import scene_from

            scene_from(ctx.corner, ctx.gap, ctx.recorder)
        # The next layer's gap is one group lower: the best guess for the next sampling and scan.
        nxt = np.asarray(ctx.gap.centre, dtype=float).copy()
        nxt[2] -= ctx.recipe.group_size_m[2]
        ctx.scratch["target_estimate"] = nxt
        return "gap_found"
