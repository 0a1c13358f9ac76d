"""Motion math of the UR emulator: trapezoids, synchronised joint moves, Jacobian, IK (pure functions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm import kinematics
from cellctl.twin import ur_emulator_motion as motion

DH = kinematics.dh_for("ur10e")
joint_vectors = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6).map(np.array)


@settings(deadline=None)  # no wall-time limit: the machine may be loaded (one example took 287 ms at load 39)
@given(st.floats(0.0, 10.0), st.floats(0.01, 5.0), st.floats(0.01, 50.0))
def test_trapezoid_endpoints_and_limits(distance: float, v: float, a: float) -> None:
    p = motion.trapezoid(distance, v, a)
    assert p.position(0.0) == 0.0 or p.duration_s == 0.0  # a zero-length profile is at its end
    assert p.position(p.duration_s) == pytest.approx(distance, abs=1e-9)
    assert p.v_max <= v * (1 + 1e-12)
    ts = np.linspace(0.0, p.duration_s, 101)
    pos = np.array([p.position(t) for t in ts])
    vel = np.array([p.velocity(t) for t in ts])
    assert np.all(np.diff(pos) >= -1e-12)  # monotonic
    assert np.all(vel <= v * (1 + 1e-9))
    if p.duration_s > 0:  # position is the integral of velocity (trapezoid rule on a fine grid)
        fine = np.linspace(0.0, p.duration_s, 20001)
        integral = np.trapezoid([p.velocity(t) for t in fine], fine)
        assert integral == pytest.approx(distance, rel=1e-3, abs=1e-6)


def test_trapezoid_known_values_and_bad_input() -> None:
    p = motion.trapezoid(1.0, 1.05, 1.4)  # reaches cruise: 1/v + v/a
    assert p.duration_s == pytest.approx(1 / 1.05 + 1.05 / 1.4)
    tri = motion.trapezoid(0.1, 10.0, 1.0)  # never reaches v: 2 sqrt(d/a)
    assert tri.duration_s == pytest.approx(2 * math.sqrt(0.1))
    with pytest.raises(ValueError):
        motion.trapezoid(1.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        motion.trapezoid(-1.0, 1.0, 1.0)


@given(joint_vectors, joint_vectors, st.floats(0.1, 3.0), st.floats(0.1, 20.0))
@settings(max_examples=50, deadline=None)
def test_joint_move_respects_every_joint_limit(q0: np.ndarray, q1: np.ndarray, v: float, a: float) -> None:
    prof = motion.joint_move_profile(q0, q1, v, a, DH)
    dq = np.abs(q1 - q0)
    vmax = np.minimum(v, DH.max_speed_rps)
    amax = np.minimum(a, DH.max_accel_rps2)
    assert np.all(dq * prof.v_max <= vmax * (1 + 1e-9))
    assert np.all(dq * prof.accel <= amax * (1 + 1e-9))
    m = motion.JointMove(q0, q1, v, a, DH)
    q, qd = q0.copy(), np.zeros(6)
    for _ in range(int(m.duration_s / 0.01) + 2):
        q, qd = m.step(q, qd, 0.01)
    assert m.done
    np.testing.assert_array_equal(q, q1)  # exact at the end


@given(joint_vectors)
@settings(max_examples=40, deadline=None)
def test_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    T_tcp = kinematics.pose_to_matrix([0.0, 0.02, 0.25, 0.0, 0.0, 0.0])
    J = motion.jacobian(DH, q, T_tcp)
    h = 1e-6
    T0 = kinematics.forward(DH, q, T_tcp)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        e = motion.pose_error(T0, kinematics.forward(DH, q + dq, T_tcp)) / h
        np.testing.assert_allclose(J[:, i], e, atol=1e-5)


@given(joint_vectors, st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6).map(np.array))
@settings(max_examples=40, deadline=None)
def test_ik_round_trip_from_a_nearby_seed(q: np.ndarray, dq: np.ndarray) -> None:
    T_tcp = kinematics.pose_to_matrix([0.0, 0.0, 0.25, 0.0, 0.0, 0.0])
    J = motion.jacobian(DH, q, T_tcp)
    if np.linalg.svd(J, compute_uv=False)[-1] < 1e-2:
        return  # too close to a singularity for a unique nearby solution
    target = kinematics.forward(DH, q, T_tcp)
    sol = motion.inverse_kinematics(DH, target, q + dq, T_tcp)
    assert sol is not None
    np.testing.assert_allclose(kinematics.forward(DH, sol, T_tcp), target, atol=1e-9)


@given(joint_vectors)
@settings(max_examples=40, deadline=None)
def test_ik_never_returns_the_elbow_past_pi(q: np.ndarray) -> None:
    """Seeded with the same arm written with its elbow 2 pi further (past pi), the controller's IK still answers
    within the joint limits: that seed's own winding is no solution."""
    T_tcp = kinematics.pose_to_matrix([0.0, 0.0, 0.25, 0.0, 0.0, 0.0])
    if np.linalg.svd(motion.jacobian(DH, q, T_tcp), compute_uv=False)[-1] < 1e-2:
        return
    target = kinematics.forward(DH, q, T_tcp)
    wound = q.copy()
    wound[kinematics.ELBOW] += 2 * math.pi * (1.0 if q[kinematics.ELBOW] >= 0 else -1.0)
    sol = motion.inverse_kinematics(DH, target, wound, T_tcp)
    assert sol is not None
    assert kinematics.within_limits(DH, sol)
    np.testing.assert_allclose(kinematics.forward(DH, sol, T_tcp), target, atol=1e-9)


def test_ik_unreachable_is_none() -> None:
    far = kinematics.pose_to_matrix([5.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert motion.ik_dls(DH, far, np.zeros(6), max_iter=50) is None


def test_linear_move_stays_on_the_line() -> None:
    q0 = np.array([0.2, -1.3, 1.4, -1.6, -1.5, 0.3])
    T0 = kinematics.forward(DH, q0)
    p1 = kinematics.matrix_to_pose(T0)
    p1[:3] += [0.1, -0.05, -0.1]
    m = motion.LinearMove(q0, p1, 0.25, 1.2, DH, np.eye(4))
    q, qd = q0, np.zeros(6)
    d = (p1[:3] - T0[:3, 3]) / np.linalg.norm(p1[:3] - T0[:3, 3])
    while not m.done:
        q, qd = m.step(q, qd, 0.004)
        off = kinematics.forward(DH, q)[:3, 3] - T0[:3, 3]
        assert np.linalg.norm(off - d * (off @ d)) < 1e-6
    assert not m.failed
    np.testing.assert_allclose(kinematics.forward(DH, q), kinematics.pose_to_matrix(p1), atol=1e-9)


# --- blended paths ----------------------------------------------------------------------------------------------


def _run(path: motion.BlendedPath, q0: np.ndarray, dt: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """(q per cycle, TCP position per cycle) of a path stepped to its end."""
    q, qd = np.asarray(q0, float), np.zeros(6)
    qs = [q]
    for _ in range(int(path.duration_s / dt) + 5):
        if path.done:
            break
        q, qd = path.step(q, qd, dt)
        qs.append(q)
    assert path.done and not path.failed
    Q = np.array(qs)
    return Q, np.array([kinematics.forward(DH, qq)[:3, 3] for qq in Q])


def _dist_to_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    s = np.clip(((x - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(x - (a + s[:, None] * ab), axis=1)


@settings(max_examples=25, deadline=None)
@given(
    st.floats(0.05, 0.3),  # first leg, m
    st.floats(0.05, 0.3),  # second leg, m
    st.floats(0.3, 2.8),  # angle between the legs' directions, rad (0: straight on)
    st.floats(0.0, 0.15),  # blend radius, m
)
def test_blended_lines_stay_within_r_of_the_waypoint_and_end_exactly(
    l1: float, l2: float, turn: float, r: float
) -> None:
    q0 = np.array([0.2, -1.3, 1.4, -1.6, -1.5, 0.3])
    T0 = kinematics.forward(DH, q0)
    x0 = T0[:3, 3]
    d1 = np.array([1.0, 0.0, 0.0])
    d2 = np.array([math.cos(turn), 0.0, -math.sin(turn)])  # in the x-z plane: reachable for this start
    p1 = kinematics.matrix_to_pose(T0)
    p1[:3] = x0 + d1 * l1  # toward the base
    p2 = p1.copy()
    p2[:3] = p1[:3] + d2 * l2
    segs = [motion.PathSegment("movel", p1, True, 0.5, 1.5, r), motion.PathSegment("movel", p2, True, 0.5, 1.5, 0.0)]
    path = motion.BlendedPath(q0, segs, DH, np.eye(4))
    plain = motion.BlendedPath(q0, [segs[0].__class__(**{**segs[0].__dict__, "blend_m": 0.0}), segs[1]], DH, np.eye(4))
    _, xs = _run(path, q0)
    # everywhere within r of the polyline (on it outside the blend), and within r of the waypoint when off it
    off = np.minimum(_dist_to_segment(xs, x0, p1[:3]), _dist_to_segment(xs, p1[:3], p2[:3]))
    assert off.max() <= r + 1e-6
    blending = off > 1e-6
    if blending.any():
        assert np.linalg.norm(xs[blending] - p1[:3], axis=1).max() <= r + 1e-6
    np.testing.assert_allclose(xs[-1], p2[:3], atol=1e-9)  # the last waypoint exactly
    assert path.duration_s <= plain.duration_s + 1e-12
    if r > 0.01:
        assert path.overlaps_s[0] > 0.0 and path.duration_s < plain.duration_s


def test_blended_joint_moves_do_not_stop_at_the_waypoint_and_keep_speed_limits() -> None:
    q0 = np.array([0.0, -1.571, 1.571, -1.571, -1.571, 0.0])
    q1 = q0 + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # the base alone (the place move's turn)
    q2 = q1 + np.array([0.2, 0.6, -0.5, 0.3, 0.0, 0.0])
    segs = [motion.PathSegment("movej", q1, False, 2.0, 4.0, 0.2), motion.PathSegment("movej", q2, False, 2.0, 4.0)]
    path = motion.BlendedPath(q0, segs, DH, np.eye(4))
    dt = 0.004
    Q, xs = _run(path, q0, dt)
    qd = np.diff(Q, axis=0) / dt
    speed = np.abs(qd).max(axis=1)
    near_wp = np.linalg.norm(xs[1:] - kinematics.forward(DH, q1)[:3, 3], axis=1) < 0.2
    assert near_wp.any() and speed[near_wp].min() > 0.3  # never at rest about the waypoint: it turns through
    assert np.all(np.abs(qd) <= np.asarray(DH.max_speed_rps) + 1e-9)
    assert np.all(np.abs(qd).max(axis=1) <= 2.0 * (1 + 1e-6))  # no joint faster than the moves' leading speed
    np.testing.assert_allclose(Q[-1], q2, atol=1e-12)
    unblended = motion.joint_move_duration_s(q0, q1, 2.0, 4.0, DH) + motion.joint_move_duration_s(q1, q2, 2.0, 4.0, DH)
    assert path.duration_s < unblended - 0.1


def test_mixed_path_joint_targets_for_lines_and_poses_for_joint_moves() -> None:
    """movel to joint angles goes to their forward kinematics; movej to a pose to its IK nearest the segment's start
    (the four kinds of line ur_rtde's `movePath` writes)."""
    q0 = np.array([0.2, -1.3, 1.4, -1.6, -1.5, 0.3])
    q_line = q0 + np.array([0.05, -0.05, 0.05, 0.0, 0.0, 0.0])
    q_far = q0 + np.array([0.4, 0.1, -0.1, 0.0, 0.0, 0.0])
    pose_far = kinematics.matrix_to_pose(kinematics.forward(DH, q_far))
    segs = [
        motion.PathSegment("movel", q_line, False, 0.5, 1.5, 0.02),
        motion.PathSegment("movej", pose_far, True, 2.0, 4.0, 0.0),
    ]
    path = motion.BlendedPath(q0, segs, DH, np.eye(4))
    np.testing.assert_allclose(path.legs[0].q1, q_line, atol=1e-7)
    Q, _ = _run(path, q0)
    np.testing.assert_allclose(Q[-1], q_far, atol=1e-7)


def test_path_without_ik_along_a_line_is_refused_before_moving() -> None:
    q0 = np.array([0.2, -1.3, 1.4, -1.6, -1.5, 0.3])
    far = kinematics.matrix_to_pose(kinematics.forward(DH, q0))
    far[:3] = [3.0, 0.0, 0.5]  # out of reach
    with pytest.raises(ValueError):
        motion.BlendedPath(q0, [motion.PathSegment("movel", far, True, 0.5, 1.5)], DH, np.eye(4))
