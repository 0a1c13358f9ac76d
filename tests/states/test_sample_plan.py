"""The sample state's plan keeps the tool off the pallet and spreads over the scan region."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from cellctl.csm.kinematics import dh_for
from cellctl.csm.positioning import joints_for_juncture
from cellctl.csm.sampling import plan_samples
from cellctl.settings import Settings
from states.sample import PALLET_MARGIN_M, lowest_juncture_z


def test_lowest_juncture_keeps_the_lowest_cue_off_the_pallet() -> None:
    settings = Settings()
    ctx = SimpleNamespace(settings=settings)
    z = lowest_juncture_z(ctx)  # type: ignore[arg-type]
    cues = np.asarray(settings.tool.cue_positions_m)
    lowest_cue = z + float(np.min(cues[:, 1] - settings.tool.juncture_m[1]))  # flange y is up at insertion
    assert lowest_cue >= settings.pallet.top_z_m + PALLET_MARGIN_M - 1e-12
    # On the lowest pickable layer the default spread would reach below it; the plan drops those poses.
    dh = dh_for(settings.robot.model)
    a = np.array([1.0, 0.0, 0.0])
    gap = np.array([0.85, -0.05, settings.pallet.top_z_m + 0.12 + 0.015])
    seed = joints_for_juncture(dh, gap - 0.05 * a, a, np.asarray(settings.robot.home_q_rad))
    spread = settings.csm.sample_radius_m
    tilt = math.radians(3.0)
    free = plan_samples(dh, gap, a, seed, n_poses=16, min_poses=3, standoff_m=0.05, spread_m=spread, tilt_rad=tilt)
    kept = plan_samples(
        dh, gap, a, seed, n_poses=16, min_poses=3, standoff_m=0.05, spread_m=spread, tilt_rad=tilt, min_juncture_z_m=z
    )
    assert free.juncture_m[:, 2].min() < z <= kept.juncture_m[:, 2].min() + 1e-12
