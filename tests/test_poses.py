"""Cell-level pose arithmetic: property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import rpy_to_matrix
from cellctl.faults import WorkspaceNotFound
from cellctl.poses import (
    StackEstimate,
    camera_pose_vector,
    face_axes,
    look_at,
    rough_gap_center,
    stack_from_top_vertices,
)

coord = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(coord, coord, coord, coord, coord, coord)
def test_look_at_is_a_rotation_looking_at_the_target(
    ex: float, ey: float, ez: float, tx: float, ty: float, tz: float
) -> None:
    eye, target = np.array([ex, ey, ez]), np.array([tx, ty, tz])
    if np.linalg.norm(target - eye) < 1e-3:
        return
    T = look_at(eye, target)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(T[:3, 3], eye)
    view = (target - eye) / np.linalg.norm(target - eye)
    assert np.allclose(R[:, 2], view, atol=1e-9)
    # and camera_pose_vector's roll-pitch-yaw rebuilds the same rotation
    _x, _y, _z, roll, pitch, yaw = camera_pose_vector(T)
    assert np.allclose(rpy_to_matrix(roll, pitch, yaw), R, atol=1e-9)


@given(st.floats(-math.pi, math.pi))
def test_face_axes_are_horizontal_and_orthonormal(yaw: float) -> None:
    along, into = face_axes(yaw)
    assert along @ into == pytest.approx(0.0, abs=1e-12)
    assert np.linalg.norm(along) == pytest.approx(1.0) and np.linalg.norm(into) == pytest.approx(1.0)
    assert along[2] == into[2] == 0.0
    assert np.cross(into, along)[2] == pytest.approx(1.0)  # along is to the left of into, seen from above


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.25, 0.25), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.integers(1, 10), st.integers(0, 3))
def test_stack_estimate_from_a_rectangle(yaw: float, dx: float, dy: float, groups: int, start: int) -> None:
    pallet_top, h, base = -0.756, 0.12, 1
    corner = np.array([0.85 + dx, -0.30 + dy])
    along, into = face_axes(yaw)
    top = pallet_top + (groups + base) * h
    rect = [corner, corner + along[:2] * 0.9, corner + along[:2] * 0.9 + into[:2] * 0.6, corner + into[:2] * 0.6]
    v = np.array([[p[0], p[1], top] for p in rect])
    v = np.roll(v, start, axis=0)  # the detector may start anywhere
    est = stack_from_top_vertices(v, (0.85, -0.30), 0.0, pallet_top, h, base)
    assert np.allclose(est.corner_m[:2], corner, atol=1e-9)
    assert est.yaw_rad == pytest.approx(yaw, abs=1e-9)
    assert est.groups_left == groups
    lowered = est.lowered(h)
    assert lowered.groups_left == groups - 1 and lowered.corner_m[2] == pytest.approx(top - h)


def test_rough_gap_is_at_the_top_groups_bottom_along_the_face() -> None:
    est = StackEstimate((0.85, -0.30, 0.324), 0.0, 8)
    g = rough_gap_center(np.array(est.corner_m), 0.0, 0.12, 0.10, 0.30, 0.04)
    assert np.allclose(g, [0.85, -0.30 + 0.25, 0.324 - 0.12 + 0.02])
    assert np.allclose(est.insertion_direction(), [1.0, 0.0, 0.0])


def test_bad_vertices_are_refused() -> None:
    with pytest.raises(ValueError, match="4 finite top vertices"):
        stack_from_top_vertices(np.zeros((3, 3)), (0.85, -0.3), 0.0, -0.756, 0.12, 1)


def _top_box(corner: np.ndarray, yaw: float, front_m: float, side_m: float, top: float) -> np.ndarray:
    along, into = face_axes(yaw)
    rect = [corner, corner + along[:2] * front_m, corner + along[:2] * front_m + into[:2] * side_m]
    rect.append(corner + into[:2] * side_m)
    return np.array([[p[0], p[1], top] for p in rect])


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-0.15, 0.15),
    st.floats(-0.045, 0.045),
    st.floats(-0.045, 0.045),
    st.floats(-0.04, 0.04),
    st.floats(-0.04, 0.04),
    st.integers(0, 3),
)
def test_a_box_near_the_recipe_footprint_is_the_stack(
    yaw: float, dx: float, dy: float, d_front: float, d_side: float, start: int
) -> None:
    corner = np.array([0.85 + dx, -0.30 + dy])
    v = np.roll(_top_box(corner, yaw, 0.9 + d_front, 0.6 + d_side, 0.084), start, axis=0)
    est = stack_from_top_vertices(
        v, (0.85, -0.30), 0.0, -0.756, 0.12, 1, footprint_m=(0.9, 0.6), corner_tolerance_m=0.08
    )
    assert np.allclose(est.corner_m[:2], corner, atol=1e-9)
    assert est.yaw_rad == pytest.approx(yaw, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.15, 0.15), st.sampled_from([(1, 0), (0, 1), (1, 1)]), st.floats(0.052, 0.3), st.integers(0, 3))
def test_a_box_larger_than_the_recipe_footprint_is_refused_a_cut_one_is_not(
    yaw: float, which: tuple[int, int], err: float, start: int
) -> None:
    front, side = 0.9 + which[0] * err, 0.6 + which[1] * err
    v = np.roll(_top_box(np.array([0.85, -0.30]), yaw, front, side, 0.084), start, axis=0)
    with pytest.raises(WorkspaceNotFound, match="is larger than the recipe's 900 x 600 mm"):
        stack_from_top_vertices(v, (0.85, -0.30), 0.0, -0.756, 0.12, 1, footprint_m=(0.9, 0.6))
    # The same amount short (the ToF's view cuts the top of a tall stack): the corner and yaw are still right.
    front, side = 0.9 - which[0] * min(err, 0.4), 0.6 - which[1] * min(err, 0.3)
    v = np.roll(_top_box(np.array([0.85, -0.30]), yaw, front, side, 0.084), start, axis=0)
    est = stack_from_top_vertices(v, (0.85, -0.30), 0.0, -0.756, 0.12, 1, footprint_m=(0.9, 0.6))
    assert np.allclose(est.corner_m[:2], [0.85, -0.30], atol=1e-9)


def test_the_box_that_drove_bench_8_into_the_stack_is_refused() -> None:
    # The survey box of the pallet bench's scenario 8 (seed 2026) after a reset: part of the top was lost, the
    # min-area box came out 1.04 x 0.48 m with its nearest vertex 30 cm from the corner; the sample poses planned
    # from it put the tool into the stack (protective stop, contact).
    v = np.array([[0.5716, 0.4697, -0.4998], [1.1359, -0.4043, -0.4998], [1.5387, -0.1443, -0.4998]])
    v = np.vstack([v, [0.9744, 0.7297, -0.4998]])
    with pytest.raises(WorkspaceNotFound, match="304 mm from the nominal corner"):
        stack_from_top_vertices(v, (0.85, -0.30), 0.0, -0.756, 0.12, 1, corner_tolerance_m=0.08)
    with pytest.raises(WorkspaceNotFound, match="is larger than"):
        stack_from_top_vertices(v, (0.85, -0.30), 0.0, -0.756, 0.12, 1, footprint_m=(0.9, 0.6))
