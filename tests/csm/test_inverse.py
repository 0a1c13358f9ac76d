"""Property tests of the UR inverse kinematics: FK(IK(T)) == T, nearest-seed choice, unreachable poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import (
    DH_TABLES,
    dh_for,
    forward,
    inverse,
    inverse_all,
    inverse_numeric,
    perturbed,
    transform,
)
from cellctl.faults import NoIkSolution

angles = st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=6, max_size=6).map(np.array)
models = st.sampled_from(sorted(DH_TABLES))


def _not_singular(q: np.ndarray, margin: float = 1e-2, model: str = "ur10e") -> bool:
    # Wrist (sin q5 = 0), elbow (sin q3 = 0) and shoulder (wrist centre on the cylinder of radius d4 about
    # joint 1) singularities make the solutions ill-conditioned and bring branches together.
    dh = dh_for(model)
    T = forward(dh, q)
    p05 = T[:3, 3] - dh.d_m[5] * T[:3, 2]
    shoulder = math.hypot(p05[0], p05[1]) - dh.d_m[3]
    return abs(math.sin(q[4])) > margin and abs(math.sin(q[2])) > margin and shoulder > margin


def _close(T1: np.ndarray, T2: np.ndarray, tol: float = 1e-8) -> bool:
    return bool(np.abs(T1 - T2).max() < tol)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(model=models, q=angles)
def test_every_solution_reaches_the_pose(model: str, q: np.ndarray) -> None:
    assume(_not_singular(q, model=model))
    dh = dh_for(model)
    T = forward(dh, q)
    sols = inverse_all(dh, T)
    assert 1 <= len(sols) <= 8
    for s in sols:
        assert _close(forward(dh, s), T)
    # The generating configuration is among the solutions (joint-wise, modulo 2 pi).
    assert min(np.abs((s - q + math.pi) % (2 * math.pi) - math.pi).max() for s in sols) < 1e-6


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(model=models, q=angles, dq=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6).map(np.array))
def test_inverse_picks_the_solution_nearest_the_seed(model: str, q: np.ndarray, dq: np.ndarray) -> None:
    assume(_not_singular(q, 0.15, model))
    dh = dh_for(model)
    T = forward(dh, q)
    seed = q + dq
    q_ik = inverse(dh, T, seed)
    assert _close(forward(dh, q_ik), T)
    np.testing.assert_allclose(q_ik, q, atol=1e-6)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(model=models, q=angles, flip=st.lists(st.booleans(), min_size=6, max_size=6).map(np.array))
def test_inverse_keeps_the_seeds_winding(model: str, q: np.ndarray, flip: np.ndarray) -> None:
    # A seed beyond +-pi gets the 2 pi-equivalent next to it, not a wrapped one a full turn away.
    assume(_not_singular(q, model=model))
    assume(np.all(np.abs(q[flip]) > 1e-6))  # a flipped joint exactly at 0 would sit on the limit
    dh = dh_for(model)
    seed = q - 2 * math.pi * np.sign(q) * flip
    q_ik = inverse(dh, forward(dh, q), seed)
    assert np.all(np.abs(q_ik - seed) <= math.pi + 1e-9)
    assert np.all(np.abs(q_ik) <= dh.q_limit_rad)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(model=models, q=angles, seed=st.integers(0, 2**31 - 1))
def test_inverse_numeric_on_perturbed_tables(model: str, q: np.ndarray, seed: int) -> None:
    assume(_not_singular(q, 0.05, model))
    rng = np.random.default_rng(seed)
    dh_true = perturbed(dh_for(model), rng, 0.001, math.radians(0.05))
    T = forward(dh_true, q)
    q_ik = inverse_numeric(dh_true, T, q + 0.01)
    assert _close(forward(dh_true, q_ik), T, 1e-7)
    np.testing.assert_allclose(q_ik, q, atol=1e-5)


@pytest.mark.parametrize("model", sorted(DH_TABLES))
def test_unreachable_pose_raises(model: str) -> None:
    dh = dh_for(model)
    T = transform([dh.reach_m * 2.0, 0.0, 0.3])
    with pytest.raises(NoIkSolution):
        inverse(dh, T, np.zeros(6))
    with pytest.raises(NoIkSolution):
        inverse_numeric(dh, T, np.zeros(6))


def test_bad_input_is_rejected() -> None:
    dh = dh_for("ur10e")
    with pytest.raises(ValueError):
        inverse(dh, np.eye(3), np.zeros(6))
    with pytest.raises(ValueError):
        inverse(dh, np.eye(4), np.zeros(5))
    with pytest.raises(ValueError):
        inverse(dh, np.eye(4), np.full(6, np.nan))
