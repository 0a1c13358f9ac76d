"""fit_corner: three perpendicular planes through the located spots, intersected into the stack's corner."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from cellctl import logs
from cellctl.context import CellContext, StateHandler
from cellctl.faults import CornerFitFailed
from cellctl.fsm import State
from cellctl.recording import checks
from states.common import off_loop
from states.laser_scan import slot_only_rescan  # the pass just taken shot the slot only

if TYPE_CHECKING:
    from cellctl.vision.stack import Corner

log = logs.get_logger("cellctl.fit_corner")


def fit(ctx: CellContext, before: Corner | None = None) -> CornerFitFailed | None:
    """Fit the corner to `ctx.scan.points_m` into `ctx.corner`; where the fit fails and `before` is a corner (found
    before a rescan of the slot only), that one stands and the refit's error is returned (`refit_or_keep`).

    Raises:
        CornerFitFailed: the diagnosis fails and there is no corner from before.
    """
    from cellctl.vision.stack import refit_or_keep

    v = ctx.settings.vision
    params = {
        "weights_toward": np.asarray(ctx.survey.corner_m, dtype=float),
        "yaw_rad": float(ctx.survey.yaw_rad),
        "max_perpendicularity_deg": v.max_perpendicularity_deg,
        "max_rms_m": v.max_plane_rms_m,
        "max_depth_m": ctx.recipe.group_size_m[2] - 0.01,  # spots of the group below are not this corner's
    }
    t0 = time.monotonic()
    try:
        ctx.corner, refit_error = refit_or_keep(ctx.scan.points_m, before, **params)
    finally:
        ctx.vision_s += time.monotonic() - t0
    ctx.scratch["corner_params"] = params
    ctx.scratch["corner_group"] = ctx.group_index
    return refit_error


class FitCorner(StateHandler):
    """A failed diagnosis is a RETRY fault: the daemon shifts the pan/tilt positions and rescans."""

    state = State.FIT_CORNER
    timeout_s = 10.0

    async def run(self, ctx: CellContext) -> str:
        # After a rescan of the slot only the corner found before stands where the refit fails (`refit_or_keep`:
        # on the pallet bench the slot's extra spots left the RANSAC no side face, and the group ended in a fault).
        earlier = ctx.corner if slot_only_rescan(ctx) else None
        exc = await off_loop(fit, ctx, earlier)
        if exc is not None:  # the refit failed: `earlier` stands
            log.warning(
                "corner refit failed after a rescan of the slot only: the corner found before stands",
                reason=exc.message,
            )
            ctx.decision(
                "corner_kept",
                {"spots": len(ctx.scan.points_m), "refit_error": checks.error_outcome(exc)},
                checks.corner_outcome(earlier),
                "the refit after a rescan of the slot only failed; the corner found before stands",
            )
            return "corner_found"
        # Recorded with everything `cellctl replay --check` needs to fit it again.
        ctx.decision(
            "fit_corner",
            checks.corner_inputs(ctx.scan.points_m, **ctx.scratch["corner_params"]),
            checks.corner_outcome(ctx.corner),
            "perpendicularity and residual passed",
        )
        if ctx.recorder is not None:
            from cellctl.telemetry import scene_from

            scene_from(ctx.corner, None, ctx.recorder)
        return "corner_found"
