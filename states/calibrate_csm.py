"""calibrate_csm: fit each camera's six view parameters to the cue samples, weighted toward the target."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cellctl.context import CellContext, StateHandler
from cellctl.csm import CsmSolver
from cellctl.csm.outliers import consistent_samples
from cellctl.fsm import State
from states.common import off_loop


def build_solver(ctx: CellContext, target_hint: Any) -> CsmSolver:
    """A CSM model from the sample store, local origin at `target_hint`.

    Raises:
        CsmTooFewSamples, CsmFitFailed: the model is not good enough (retried by the daemon).
    """
    s = ctx.settings.csm
    t0 = time.monotonic()
    samples, weights = ctx.samples.samples(), ctx.samples.weights(time.monotonic())
    rejected: dict[str, int] = {}
    for cam, (xyz, xy) in samples.items():
        keep = consistent_samples(xyz, xy, threshold_px=s.outlier_px)
        rejected[cam] = int((~keep).sum())
        samples[cam] = (xyz[keep], xy[keep])
        weights[cam] = weights[cam][keep]
    ctx.scratch["csm_rejected"] = rejected
    solver = CsmSolver(
        samples,
        target_hint=np.asarray(target_hint, dtype=float),
        sample_weights=weights,
        weight_scale_m=s.weight_radius_m,
        min_samples=s.min_samples_per_camera,
        max_residual_px=s.max_residual_px,
        max_target_distance_m=max(s.resample_distance_m, 0.15),
    )
    ctx.vision_s += time.monotonic() - t0
    return solver


class CalibrateCsm(StateHandler):
    """Fit the model; a residual above the limit raises CsmFitFailed (the daemon re-samples)."""

    state = State.CALIBRATE_CSM
    timeout_s = 10.0

    async def run(self, ctx: CellContext) -> str:
        from states.sample import target_estimate

        target = target_estimate(ctx)
        ctx.csm = await off_loop(build_solver, ctx, target)
        summary = {**ctx.csm.summary(), "rejected_samples": ctx.scratch.get("csm_rejected", {})}
        ctx.decision("csm_model", {"target_m": target.tolist()}, summary, "weighted toward the next target")
        if ctx.recorder is not None:
            ctx.recorder.csm_model(summary)
        return "calibrated"
