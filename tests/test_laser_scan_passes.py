"""laser_scan's passes: which shots a rescan takes, and the region the occlusion check guards."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from cellctl.settings import Settings
from states.laser_scan import ROI_RADIUS_M, scan_plan, scan_region


def _ctx() -> SimpleNamespace:
    s = Settings()
    return SimpleNamespace(settings=s, recipe=s.recipes["bag-50kg"])


CORNER = np.array([0.85, -0.30, 0.204])


def test_a_rescan_after_the_corner_was_found_shoots_only_the_slot() -> None:
    ctx = _ctx()
    full = scan_plan(ctx, CORNER, 0.0, 1)  # type: ignore[arg-type]
    slot = scan_plan(ctx, CORNER, 0.0, 1, gap_only=True)  # type: ignore[arg-type]
    assert {sh.purpose for sh in full.shots} == {"corner", "side", "gap"}
    assert {sh.purpose for sh in slot.shots} == {"gap"}
    assert slot.shots == tuple(sh for sh in full.shots if sh.purpose == "gap")  # same positions, same order
    assert slot.attempt == full.attempt == 1
    first = scan_plan(ctx, CORNER, 0.0, 0)  # type: ignore[arg-type]
    # shifted: no position of the first pass repeated
    assert not {(sh.pan_rad, sh.tilt_rad) for sh in first.shots} & {(sh.pan_rad, sh.tilt_rad) for sh in slot.shots}


def test_the_scan_region_holds_every_shots_search_cube() -> None:
    plan = scan_plan(_ctx(), CORNER, 0.1, 0)  # type: ignore[arg-type]
    lo, hi = scan_region(plan)
    for sh in plan.shots:
        aim = np.asarray(sh.aim_m)
        assert np.all(aim - ROI_RADIUS_M >= lo - 1e-12) and np.all(aim + ROI_RADIUS_M <= hi + 1e-12)
