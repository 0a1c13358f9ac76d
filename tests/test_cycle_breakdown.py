"""bench/cycle_breakdown: the activity meter's totals per state, and the still time with real camera rounds."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from bench.cycle_breakdown import group_moves, motion_budget, per_state_activity, real_cell_estimate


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


def _move(state: str, kind: str, q0: list[float], to: list[float], v: float, a: float, wall: float) -> dict[str, Any]:
    return {"event": "move", "state": state, "kind": kind, "q0": q0, "to": to, "speed": v, "accel": a, "wall_s": wall}


def test_the_motion_budget_prices_each_move_by_the_controllers_profile_per_state() -> None:
    from cellctl.csm.kinematics import dh_for, forward, matrix_to_pose

    dh = dh_for("ur10e")
    q0 = [0.0, -1.5, -2.0, -1.0, -1.5, 0.0]
    q1 = [1.0, -1.5, -2.0, -1.0, -1.5, 0.0]  # the base alone, 1 rad
    T = forward(dh, np.asarray(q1))
    T[2, 3] += 0.08  # 8 cm straight up
    moves = [
        _move("place", "joint", q0, q1, 2.0, 4.0, 1.1),
        _move("lift", "linear", q1, matrix_to_pose(T).tolist(), 0.5, 1.5, 0.5),
    ]
    budget = motion_budget(moves, dh, speed=2.0, n=1)
    # 1 rad at 2 rad/s after 0.5 s of ramp at 4 rad/s^2 each way: 0.5 + 0.5 s
    (joint,) = budget["place"]["moves"]
    assert joint["lead_joint"] == 0 and joint["lead_rad"] == 1.0
    assert joint["planned_s"] == pytest.approx(1.0, abs=1e-3)
    # 8 cm at 1.5 m/s^2 never reaches 0.5 m/s: a triangle of 2 sqrt(d / a)
    (line,) = budget["lift"]["moves"]
    assert line["flange_m"] == pytest.approx(0.08, abs=1e-3)
    assert line["planned_s"] == pytest.approx(2 * (0.08 / 1.5) ** 0.5, abs=1e-3)
    assert line["peak_speed_share"] < 1.0
    # the measured call is wall time: cell time is wall time times the sim's speed
    assert budget["place"]["call_s_per_group"] == pytest.approx(2.2)
    assert budget["lift"]["planned_s_per_group"] == pytest.approx(line["planned_s"], abs=1e-3)


def test_the_budget_is_per_group_and_the_moves_split_by_group_at_each_place() -> None:
    from cellctl.csm.kinematics import dh_for

    dh = dh_for("ur10e")
    q0 = [0.0, -1.5, -2.0, -1.0, -1.5, 0.0]
    q1 = [0.5, -1.5, -2.0, -1.0, -1.5, 0.0]
    moves = [
        _move("insert", "joint", q0, q1, 2.0, 4.0, 1.0),
        _move("place", "joint", q1, q0, 2.0, 4.0, 1.0),
        _move("place", "joint", q0, q1, 2.0, 4.0, 1.0),  # after the delivery, to a waiting pose
        _move("insert", "joint", q1, q0, 2.0, 4.0, 1.0),
        _move("place", "joint", q0, q1, 2.0, 4.0, 1.0),
    ]
    budget = motion_budget(moves, dh, speed=1.0, n=2)
    assert budget["insert"]["moves_per_group"] == 1.0 and budget["place"]["moves_per_group"] == 1.5
    assert budget["insert"]["call_s_per_group"] == pytest.approx(1.0)
    groups = group_moves(moves, dh)
    assert [[m["state"] for m in g["moves"]] for g in groups] == [["insert", "place", "place"], ["insert", "place"]]
    one = budget["insert"]["planned_s_per_group"]  # every move here is the same 0.5 rad base turn
    assert [g["planned_s"] for g in groups] == pytest.approx([3 * one, 2 * one], abs=1e-3)


def _line(t: float, **ev: Any) -> str:
    from datetime import UTC, datetime

    stamp = datetime.fromtimestamp(1_800_000_000 + t, tz=UTC).isoformat().replace("+00:00", "Z")
    return "<6>" + json.dumps({**ev, "timestamp": stamp})


def test_a_background_pass_counts_as_overlapped_only_while_a_move_runs(tmp_path: Any) -> None:
    from bench.cycle_breakdown import background_passes

    log = tmp_path / "daemon.log"
    start = "next layer's scan starts along the place move"
    log.write_text(
        "\n".join(
            [
                _line(0.0, event="transition", dest="place"),
                _line(1.0, event=start, clear_from=0.9, at_fraction=0.92),
                _line(1.5, event="move", state="place", wall_s=2.0),  # the carry: from -0.5 s to 1.5 s
                _line(3.0, event="move", state="laser_scan", wall_s=0.25),  # another move inside the pass
                _line(4.0, event="timing", what="scan_pass", total_s=3.0),
                _line(9.0, event="move", state="insert", wall_s=1.0),  # after the pass: not counted
            ]
        )
    )
    (p,) = background_passes(log, speed=2.0)
    assert p["along"] == "the place move" and p["clear_from"] == 0.9 and p["at_fraction"] == 0.92
    assert p["pass_s"] == pytest.approx(6.0)  # cell s at speed 2
    assert p["during_motion_s"] == pytest.approx(2.0 * (0.5 + 0.25))
    assert p["share_during_motion"] == pytest.approx(0.25)
    assert background_passes(log, since=5.0 + 1_800_000_000) == []  # ended before the window
