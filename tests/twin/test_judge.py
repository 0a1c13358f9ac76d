"""Insertion judge: clearance against analytic slot geometry, contacts, picking, JSON truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import inverse_numeric
from cellctl.twin.judge import ContactEvent, InsertionJudge, Judge
from cellctl.twin.scenario import parse_scenario
from cellctl.twin.world import World

# Insertion posture: flange z into the stack (+x), flange y up, flange x = y x z (+y world).
R_INSERT = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
SEED_Q = np.array([2.11, -1.97, 2.76, -0.79, 0.54, 0.0])


def _world(**stack: object) -> World:
    return World(
        parse_scenario({"stack": {"lean_m": 0.0, "roughness_m": 0.0, "edge_round_m": 0.0, **stack}, "scenario": {}})
    )


def _T_tip(w: World, tip: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_INSERT
    T[:3, 3] = tip - R_INSERT @ w.tool_juncture_flange
    return T


def _q_tip(w: World, tip: np.ndarray, seed: np.ndarray = SEED_Q) -> np.ndarray:
    return inverse_numeric(w.true_dh, _T_tip(w, tip), seed)


@settings(max_examples=60, deadline=None)
@given(
    depth=st.floats(0.0, 0.09),
    lat=st.floats(-0.045, 0.045),
    vert=st.floats(-0.007, 0.007),
    group=st.sampled_from([8, 5, 1]),
)
def test_clearance_inside_the_slot_is_the_distance_to_the_nearest_wall(
    depth: float, lat: float, vert: float, group: int
) -> None:
    w, j = _WORLD, _JUDGE
    t = w.group_truth(group)
    tip = np.array(t.gap_centre_m) + np.array([depth, lat, vert])
    c, tip_out = j.clearance_at(_T_tip(w, tip))
    half_t, half_w = 0.006, 0.10
    walls = [
        t.gap_height_m / 2 - vert - half_t,  # ceiling
        t.gap_height_m / 2 + vert - half_t,  # floor
        t.gap_width_m / 2 - lat - half_w,
        t.gap_width_m / 2 + lat - half_w,
        t.gap_depth_m - depth,  # back wall
    ]
    assert tip_out == pytest.approx(tip)
    assert c == pytest.approx(min(walls), abs=1e-9)


_WORLD = _world()
_JUDGE = InsertionJudge(_WORLD)


def test_clearance_is_negative_on_contact_and_positive_outside() -> None:
    w, j = _WORLD, _JUDGE
    mouth = np.array(w.group_truth(8).gap_centre_m)
    # Blade below the slot, inserted into the bags: contact.
    c, _ = j.clearance_at(_T_tip(w, mouth + np.array([0.05, 0.0, -0.04])))
    assert c < -0.01
    # Blade in front of the stack: free.
    c, _ = j.clearance_at(_T_tip(w, mouth + np.array([-0.03, 0.0, 0.0])))
    assert c == pytest.approx(0.03 - 1e-12, abs=1e-6) or c > 0.013
    # A stack edge poking into the blade face between blade samples is caught: blade tip just past the front
    # face, 1 mm too high, so the slot ceiling's front edge cuts into the blade's upper face.
    gh = w.group_truth(8).gap_height_m
    c, _ = j.clearance_at(_T_tip(w, mouth + np.array([0.004, 0.0, gh / 2 - 0.006 + 0.001])))
    assert c == pytest.approx(-0.001, abs=1e-6)


def test_crunched_gap_has_less_clearance() -> None:
    w = _world(crunch=0.5)
    j = InsertionJudge(w)
    cs = [
        j.clearance_at(_T_tip(w, np.array(w.group_truth(g).gap_centre_m) + np.array([0.05, 0, 0])))[0] for g in (8, 1)
    ]
    assert cs[0] == pytest.approx((0.04 - 0.012) / 2)
    assert cs[1] == pytest.approx((0.04 * 0.5 - 0.012) / 2)


def test_contact_is_reported_once_per_onset_through_the_callback() -> None:
    w = _world()
    events: list[ContactEvent] = []
    j = InsertionJudge(w, on_contact=events.append)
    mouth = np.array(w.group_truth(8).gap_centre_m)
    q = None
    path = [mouth + np.array([d, 0, 0]) for d in np.linspace(0.0, 0.06, 7)] + [
        mouth + np.array([0.06, 0, v]) for v in (0.01, 0.02)
    ]
    clear = []
    for p in path:
        q = _q_tip(w, p, SEED_Q if q is None else q)
        clear.append(j.check(q))
    assert min(clear[:8]) > 0 and clear[-1] < 0
    assert len(events) == 1 and events[0].group == 8 and events[0].clearance_m < 0
    j.check(q)  # still in contact: no second event
    assert len(events) == 1 and j.in_contact
    rec = j.records()[0]
    assert rec.index == 8 and rec.contact and rec.contacts == 1 and rec.min_clearance_m < 0
    assert rec.max_depth_m == pytest.approx(0.06, abs=1e-6)
    assert rec.insert_error_m == pytest.approx(0.0, abs=1e-6)


def test_pressing_and_lifting_picks_the_group_without_contact() -> None:
    w = _world()
    events: list[ContactEvent] = []
    j = InsertionJudge(w, on_contact=events.append)
    mouth = np.array(w.group_truth(8).gap_centre_m) + np.array([0.0, 0.004, -0.002])
    q = None
    for d in np.linspace(0.0, 0.07, 8):
        q = _q_tip(w, mouth + np.array([d, 0, 0]), SEED_Q if q is None else q)
        j.check(q)
    w.set_press_position(1.0)
    j.check(q)
    for dz in np.linspace(0.0, 0.05, 11):
        q = _q_tip(w, mouth + np.array([0.07, 0, dz]), q)
        j.check(q)
    assert w.picked == 1 and w.top_group == 7 and not events
    rec = next(r for r in j.records() if r.index == 8)
    assert rec.picked and not rec.contact
    assert rec.tip_error_m == pytest.approx((0.07, 0.004, -0.002), abs=1e-6)
    assert rec.insert_error_m == pytest.approx(np.hypot(0.004, 0.002), abs=1e-6)
    # Pulling the blade (and its load) back out does not touch the group below.
    for d in np.linspace(0.07, -0.02, 6):
        q = _q_tip(w, mouth + np.array([d, 0, 0.05]), q)
        assert j.check(q) > 0


def test_judge_adapter_and_truth_are_json() -> None:
    w = _world()
    j = Judge(w)
    mouth = np.array(w.group_truth(8).gap_centre_m)
    w.set_joints(_q_tip(w, mouth + np.array([0.05, 0, 0])))
    assert j.step(w.snapshot(), 1.0) is None
    w.set_joints(_q_tip(w, mouth + np.array([0.05, 0, 0.03]), w.joints()))
    hit = j.step(w.snapshot(), 1.1)
    assert hit is not None and hit["group"] == 8
    d = json.loads(json.dumps(j.truth_dict()))
    assert d["judge"]["groups"][0]["contact"] is True
    assert json.loads(json.dumps(j.report()))["in_contact"] is True


def test_check_is_cheap_enough_for_500_hz() -> None:
    """Not a timing assertion: the work per check is bounded (samples and boxes)."""
    j = _JUDGE
    assert len(j.blade_samples) < 400
    assert len(j._lo) <= 4 * 8 + 1
