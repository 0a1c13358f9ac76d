"""bench/cycle_breakdown: the activity meter's totals per state, and the still time with real camera rounds."""

from __future__ import annotations

from typing import Any

import pytest

from bench.cycle_breakdown import per_state_activity, real_cell_estimate


def _ev(t: float, dest: str, still: dict[str, float]) -> tuple[float, str, float | None, dict[str, Any]]:
    return (t, dest, 0.0, {"dest": dest, "still_s": still})


def test_each_state_gets_what_the_meter_grew_by_while_in_it() -> None:
    events = [
        _ev(0.0, "laser_scan", {"ptu": 0.0, "camera": 0.0}),
        _ev(5.0, "insert", {"ptu": 3.0, "camera": 1.5}),
        _ev(9.0, "laser_scan", {"ptu": 3.0, "camera": 2.5}),
        _ev(12.0, "fit_corner", {"ptu": 4.0, "camera": 3.0}),
    ]
    per = per_state_activity(events, "still_s")
    assert per["laser_scan"] == pytest.approx({"ptu": 4.0, "camera": 2.0})
    assert per["insert"] == pytest.approx({"ptu": 0.0, "camera": 1.0})
    assert "fit_corner" not in per  # still current: not counted


def test_logs_without_the_meter_give_nothing() -> None:
    assert per_state_activity([(0.0, "home", None, {}), (1.0, "survey", None, {})], "still_s") == {}


def test_twin_camera_rounds_are_put_at_a_real_frame_and_nothing_else_changes() -> None:
    still = {"camera": 4.0, "ptu": 5.0, "compute": 1.0}
    # 40 rounds that took 0.12 s each in the twin: at 0.03 s a round the still camera time is a quarter
    est = real_cell_estimate(still, {"camera": 40}, {"camera": 4.8}, 0.03)
    assert est["camera"] == pytest.approx(1.0)
    assert est["ptu"] == 5.0 and est["compute"] == 1.0


def test_rounds_faster_than_the_real_frame_are_not_made_slower() -> None:
    est = real_cell_estimate({"camera": 1.0}, {"camera": 100}, {"camera": 1.0}, 0.033)
    assert est["camera"] == 1.0
