"""Positioning: the juncture lands on the target with the requested approach and roll (nominal kinematics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import dh_for, forward
from cellctl.csm.positioning import flange_pose_for_juncture, joints_for_juncture, juncture_position, tool_rotation
from cellctl.faults import NoIkSolution

DH = dh_for("ur10e")
Q_HOME = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])


@settings(max_examples=30, deadline=None)
@given(
    x=st.floats(0.55, 0.75),
    y=st.floats(-0.25, 0.35),
    z=st.floats(-0.6, 0.3),
    yaw=st.floats(-0.1, 0.1),
    roll=st.floats(-0.2, 0.2),
)
def test_juncture_lands_on_the_target(x, y, z, yaw, roll) -> None:
    target = np.array([x, y, z])
    approach = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    q = joints_for_juncture(DH, target, approach, Q_HOME, roll_rad=roll)
    np.testing.assert_allclose(juncture_position(DH, q), target, atol=1e-9)
    T = forward(DH, q)
    np.testing.assert_allclose(T[:3, 2], approach, atol=1e-9)
    # Zero roll keeps flange y up (the press board above the blade); roll turns it about the approach.
    y_axis = T[:3, 1]
    up = np.array([0.0, 0.0, 1.0])
    assert float(y_axis @ up) == pytest.approx(math.cos(roll), abs=1e-9)
    assert float(np.cross(up, y_axis) @ approach) == pytest.approx(math.sin(roll), abs=1e-9)


def test_custom_juncture_and_rotation_frame() -> None:
    R = tool_rotation([1.0, 0.0, 0.0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [1, 0, 0])
    np.testing.assert_allclose(R[:, 1], [0, 0, 1])
    T = flange_pose_for_juncture([0.6, 0.0, 0.0], [1, 0, 0], juncture_flange_m=(0.0, 0.0, 0.1))
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.0, 0.0])


def test_degenerate_or_unreachable() -> None:
    with pytest.raises(ValueError, match="non-zero"):
        tool_rotation([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="parallel"):
        tool_rotation([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        flange_pose_for_juncture([math.nan, 0, 0], [1, 0, 0])
    with pytest.raises(NoIkSolution):
        joints_for_juncture(DH, np.array([3.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), Q_HOME)
