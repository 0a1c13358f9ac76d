"""The place move's check against the stack (`states.transfer`): geometry, and the default cell's way out."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import dh_for, forward, inverse
from cellctl.settings import PalletSettings, PlaceSettings
from states.occlusion import load_box
from states.transfer import (
    StackBox,
    base_turn,
    ground_entry_m,
    load_points,
    path_entry_m,
    rise_needed_m,
    world_points,
)

DH = dh_for("ur10e")
# The group on the blade with the tool (default recipe: 0.9 x 0.6 x 0.12 m group, 0.08 m insertion).
LOAD = load_points(load_box([0.9, 0.6, 0.12], 0.10, 0.30, 0.08, 0.25))
# Joint angles at the start of `place` recorded in pallet-bench runs of the daemon (top layers, default cell).
LIFTED_Q = [
    [0.46, 1.20, 2.11, -3.31, -1.05, 0.0],
    [0.39, 1.20, 1.89, -3.09, -1.17, 0.0],
    [0.24, 1.21, 2.10, -3.31, -1.36, 0.0],
    [0.38, -3.08, 4.18 - 2 * math.pi, -1.10, -1.17, 0.0],  # recorded with the elbow at 4.18, past pi: same arm
]
OLD_PLACE_Q = [1.2, -1.3, 1.4, -1.7, -1.571, 0.0]


def _remaining_stack(q_lifted: list[float]) -> StackBox:
    """The stack left after the lift: its top at the blade's height before the lift (the group's bottom)."""
    blade_z = world_points(DH, np.asarray(q_lifted), np.array([[0.0, 0.0, 0.25]]))[0, 2]
    return StackBox((0.85, -0.30, float(blade_z) - 0.08), 0.0, (0.9, 0.6))


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-math.pi, math.pi),
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-0.5, 0.5),
    st.floats(0.0, 0.1),
    st.lists(st.tuples(st.floats(-1, 2), st.floats(-1, 2), st.floats(-1, 1)), min_size=1, max_size=20),
)
def test_entry_is_the_depth_inside_the_grown_box_whatever_the_yaw(yaw, cx, cy, cz, margin, local) -> None:
    stack = StackBox((cx, cy, cz), yaw, (0.9, 0.6))
    along = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    into = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    uvz = np.asarray(local)
    pts = np.asarray(stack.corner_m) + uvz[:, :1] * along + uvz[:, 1:2] * into + uvz[:, 2:] * np.array([0, 0, 1.0])
    u, v, z = uvz.T
    depth = np.minimum.reduce([u + margin, 0.9 + margin - u, v + margin, 0.6 + margin - v, margin - z])
    assert math.isclose(stack.entry_m(pts, margin), max(depth.max(), 0.0), abs_tol=1e-9)


def test_height_needed_counts_only_points_over_the_footprint() -> None:
    stack = StackBox((0.85, -0.30, 0.2), 0.0, (0.9, 0.6))
    over = np.array([[1.0, 0.0, 0.25]])  # 5 cm above the top, inside the footprint
    beside = np.array([[0.5, 0.0, -0.5]])  # far below the top, but in front of the face
    assert math.isclose(stack.height_needed_m(over, 0.10), 0.05)
    assert stack.height_needed_m(beside, 0.10) == 0.0
    assert stack.height_needed_m(np.vstack([over, beside]), 0.10) == stack.height_needed_m(over, 0.10)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(LIFTED_Q), st.floats(-2.5, 2.5))
def test_a_base_turn_keeps_every_load_point_at_its_height(q, base) -> None:
    q0 = np.asarray(q)
    z0 = world_points(DH, q0, LOAD)[:, 2]
    q1 = base_turn(q0, np.array([base, 0, 0, 0, 0, 0]))
    for s in (0.3, 0.7, 1.0):
        assert np.allclose(world_points(DH, q0 + s * (q1 - q0), LOAD)[:, 2], z0, atol=1e-9)


def test_the_old_place_pose_swept_the_group_through_the_stack_and_the_checked_way_does_not() -> None:
    place = np.asarray(PlaceSettings().place_q_rad)
    margin, clearance = PlaceSettings().margin_m, PlaceSettings().clearance_m
    old = [path_entry_m(DH, np.asarray(q), np.asarray(OLD_PLACE_Q), LOAD, _remaining_stack(q), 0.0) for q in LIFTED_Q]
    assert min(old[:3]) > 0.2  # 0.2-0.3 m into the stack on the way (the twin drops a lifted group: never seen)
    for q in LIFTED_Q:
        q0 = np.asarray(q)
        stack = _remaining_stack(q)
        rise = rise_needed_m(DH, q0, LOAD, stack, clearance)
        T_up = forward(DH, q0)
        T_up[2, 3] += rise
        q_up = inverse(DH, T_up, q0)
        assert stack.height_needed_m(world_points(DH, q_up, LOAD), clearance) < 1e-9
        q_turn = base_turn(q_up, place)
        assert path_entry_m(DH, q_up, q_turn, LOAD, stack, margin) == 0.0
        assert path_entry_m(DH, q_turn, place, LOAD, stack, margin) == 0.0


def test_the_default_place_pose_holds_the_group_level() -> None:
    R = forward(DH, np.asarray(PlaceSettings().place_q_rad))[:3, :3]
    assert abs(R[2, 2]) < 0.05  # the blade (flange z) horizontal
    assert R[2, 1] > 0.99  # flange y (the group's up) up


def test_a_place_pose_in_the_other_elbow_branch_takes_the_load_below_the_pallet_and_is_refused() -> None:
    # The configured place pose's flange pose written elbow-down (the built-in default until 20573ec): from the
    # elbow-up lifted pose the joint move turns the elbow through 0 and the group sweeps 0.9 m below the pallet's
    # top, outside the stack's box; the same move to the elbow-up pose stays 0.28 m above it.
    elbow_down = np.array([-1.2, 1.2, 2.1, -3.31, -1.17, 0.0])
    place = np.asarray(PlaceSettings().place_q_rad)
    margin, clearance = PlaceSettings().margin_m, PlaceSettings().clearance_m
    ground = PalletSettings().top_z_m
    q0 = np.asarray(LIFTED_Q[3])  # elbow-up, as the cell works now
    stack = _remaining_stack(LIFTED_Q[3])
    T_up = forward(DH, q0)
    T_up[2, 3] += rise_needed_m(DH, q0, LOAD, stack, clearance)
    q_turn = base_turn(inverse(DH, T_up, q0), elbow_down)
    assert path_entry_m(DH, q_turn, elbow_down, LOAD, stack, margin) == 0.0  # the stack's box alone sees nothing
    assert path_entry_m(DH, q_turn, elbow_down, LOAD, stack, margin, ground) > 0.8
    q_turn = base_turn(inverse(DH, T_up, q0), place)
    assert path_entry_m(DH, q_turn, place, LOAD, stack, margin, ground) == 0.0


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.0, 0.0), st.floats(0.0, 0.1), st.lists(st.floats(-1.5, 0.5), min_size=1, max_size=12))
def test_ground_entry_is_how_far_the_lowest_point_is_below_the_grown_ground(ground, margin, zs) -> None:
    pts = np.column_stack([np.zeros(len(zs)), np.zeros(len(zs)), zs])
    assert ground_entry_m(pts, ground, margin) == max(ground + margin - min(zs), 0.0)
