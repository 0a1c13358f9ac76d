"""bench/gap_rerun.py: recorded `locate_gap` decisions re-run with changed keywords, read from a real MCAP file."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import gap_rerun
from saved_spots import load_saved

from cellctl.recording.checks import gap_inputs, plain
from cellctl.recording.recorder import Recorder
from cellctl.vision.stack import frame_uncertainty, locate_gap


def _record_fixture_decision(run: Path) -> float:
    """One `locate_gap` decision on the saved spots, recorded as the daemon does; returns its claimed clearance."""
    saved = load_saved("edge_fit_collapsed_by_arc_spots")
    z = saved.z
    corner = saved.corner()
    sigma = float(z["frame_sigma_m"])
    params = {
        "beam_origins": saved.origins,
        "finger_thickness_m": float(z["finger"]),
        "finger_width_m": float(z["finger_width"]),
        "min_clearance_m": 0.003,
        "frame_uncertainty_m": frame_uncertainty(sigma),
        "location_sigma_m": sigma,
        "offset_finger": False,
        "edge_radius_fits_m": [float(v) for v in z["edge_fits_before_m"]],
    }
    gap = locate_gap(saved.points, corner, saved.recipe, **params)
    rec = Recorder(run / "mcap", metadata={"scenario": "gap_rerun test"}, backend="thread")
    rec.set_context(group_index=3, cycle_id="c3")
    rec.decision("locate_gap", gap_inputs(saved.points, corner, saved.recipe, **params), plain(gap), "verified")
    stats = rec.close()
    assert stats["dropped"] == 0, stats
    return float(gap.clearance_m)


def test_rerun_reproduces_the_decision_and_applies_the_overrides(tmp_path: Path) -> None:
    claimed = _record_fixture_decision(tmp_path)
    (same,) = gap_rerun.rerun(tmp_path, {})
    assert same["group"] == 3
    assert same["as_run"] == same["changed"]
    assert same["as_run"]["found"] and same["as_run"]["clearance_mm"] == pytest.approx(claimed * 1e3, abs=0.01)
    # A minimum clearance above the claimed one refuses the same gap (GapTooSmall, same clearance) ...
    (strict,) = gap_rerun.rerun(tmp_path, {"min_clearance_m": claimed + 0.001})
    assert strict["changed"]["fault"] == "GapTooSmall"
    assert strict["changed"]["clearance_mm"] == pytest.approx(claimed * 1e3, abs=0.01)
    # ... and without the pallet's edge-radius fits the collapsed fit claims mm more (the top without its rise).
    (alone,) = gap_rerun.rerun(tmp_path, {"edge_radius_fits_m": []})
    assert alone["changed"]["clearance_mm"] > alone["as_run"]["clearance_mm"] + 2.0
    s = gap_rerun.summary([same, strict])
    assert s["3"]["attempts"] == 2 and s["3"]["found_as_run"] == 2 and s["3"]["found_changed"] == 1


def test_rerun_with_another_frame_floor_recomputes_the_frame_term(tmp_path: Path) -> None:
    from cellctl.vision.stack import MIN_FRAME_SIGMA_M

    _record_fixture_decision(tmp_path)
    sigma = float(load_saved("edge_fit_collapsed_by_arc_spots").z["frame_sigma_m"])
    # The daemon's own floor gives the decision back as it was made ...
    (same,) = gap_rerun.rerun(tmp_path, {}, min_frame_sigma_m=MIN_FRAME_SIGMA_M)
    assert same["changed"] == same["as_run"]
    # ... a floor above the decision's sigma widens the bounds: the claim falls.
    (wider,) = gap_rerun.rerun(tmp_path, {}, min_frame_sigma_m=max(sigma, MIN_FRAME_SIGMA_M) + 0.5e-3)
    assert wider["changed"]["clearance_mm"] < wider["as_run"]["clearance_mm"]
