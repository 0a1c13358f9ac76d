"""calibrate_csm: fit each camera's six view parameters to the cue samples, weighted toward the target."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cellctl import faults
from cellctl.context import CellContext, StateHandler
from cellctl.csm import CsmSolver
from cellctl.csm.outliers import consistent_samples
from cellctl.faults import CellFault
from cellctl.fsm import State
from cellctl.recording import checks
from states.common import off_loop

# What `build_solver` raises when the samples do not give a good enough model.
MODEL_FAULTS = (faults.CsmFitFailed, faults.CsmTooFewSamples, faults.CsmTargetOutsideModel, faults.CsmNotEnoughCameras)


def build_solver(ctx: CellContext, target_hint: Any) -> CsmSolver:
    """A CSM model from the sample store, local origin at `target_hint`.

    Raises:
        CsmTooFewSamples, CsmFitFailed: the model is not good enough (retried by the daemon).
    """
    s = ctx.settings.csm
    t0 = time.monotonic()
    samples, weights = ctx.samples.samples(), ctx.samples.weights(time.monotonic())
    params: dict[str, Any] = {
        "weight_scale_m": s.weight_radius_m,
        "min_samples": s.min_samples_per_camera,
        "max_residual_px": s.max_residual_px,
        "max_target_distance_m": max(s.resample_distance_m, 0.15),
    }
    if s.principal_sigma_px is not None:
        params["principal_sigma_px"] = s.principal_sigma_px
    # What `cellctl replay --check` needs to fit the model again (samples before rejection, weights of now).
    ctx.scratch["csm_inputs"] = checks.csm_fit_inputs(samples, weights, target_hint, outlier_px=s.outlier_px, **params)
    rejected: dict[str, int] = {}
    for cam, (xyz, xy) in samples.items():
        keep = consistent_samples(xyz, xy, threshold_px=s.outlier_px)
        rejected[cam] = int((~keep).sum())
        samples[cam] = (xyz[keep], xy[keep])
        weights[cam] = weights[cam][keep]
    ctx.scratch["csm_rejected"] = rejected
    solver = CsmSolver(samples, target_hint=np.asarray(target_hint, dtype=float), sample_weights=weights, **params)
    ctx.vision_s += time.monotonic() - t0
    return solver


class CalibrateCsm(StateHandler):
    """Fit the model; a residual above the limit raises CsmFitFailed (the daemon re-samples)."""

    state = State.CALIBRATE_CSM
    timeout_s = 10.0

    async def run(self, ctx: CellContext) -> str:
        from states.sample import target_estimate

        target = target_estimate(ctx)
        ctx.scratch.pop("csm_inputs", None)
        try:
            ctx.csm = await off_loop(build_solver, ctx, target)
        except CellFault as e:  # recorded too: the re-run must fail the same way
            inputs = ctx.scratch.get("csm_inputs", {"target_m": target.tolist()})
            await off_loop(ctx.decision, "csm_model", inputs, checks.error_outcome(e), "the fit failed")
            raise
        summary = {**ctx.csm.summary(), "rejected_samples": ctx.scratch.get("csm_rejected", {})}
        # Off the loop: with a full sample store (600 per camera) the decision's JSON is ~250 kB, ~10 ms.
        await off_loop(ctx.decision, "csm_model", ctx.scratch["csm_inputs"], summary, "weighted toward the next target")
        if ctx.recorder is not None:
            ctx.recorder.csm_model(summary)
        return "calibrated"
