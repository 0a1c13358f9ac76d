"""Property tests of the recorder's small math and data helpers."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.recording import checks
from cellctl.recording.plot import _quat_matrix
from cellctl.recording.recorder import _quat, _rot_from_to, quat_from_matrix, to_json

unit = st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3).filter(
    lambda v: float(np.linalg.norm(v)) > 1e-3
)


@settings(max_examples=80, deadline=None)
@given(unit, unit)
def test_rot_from_to_maps_a_onto_b_and_is_a_rotation(a: list[float], b: list[float]) -> None:
    R = _rot_from_to(a, b)
    ua, ub = np.asarray(a) / np.linalg.norm(a), np.asarray(b) / np.linalg.norm(b)
    np.testing.assert_allclose(R @ ua, ub, atol=1e-7)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-7)
    assert math.isclose(float(np.linalg.det(R)), 1.0, abs_tol=1e-7)


@settings(max_examples=80, deadline=None)
@given(unit, st.floats(-math.pi, math.pi))
def test_quaternion_round_trip(axis: list[float], angle: float) -> None:
    k = np.asarray(axis) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    q = quat_from_matrix(R)
    assert math.isclose(sum(v * v for v in q), 1.0, abs_tol=1e-9)
    np.testing.assert_allclose(_quat_matrix(_quat(R)), R, atol=1e-9)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=80, deadline=None)
@given(json_values)
def test_recorded_json_compares_identical_to_itself(v: object) -> None:
    """What the recorder stores re-reads bit for bit, so a re-run on the same version never 'differs'."""
    back = json.loads(to_json(v))
    assert checks.diff(back, v, rtol=0.0, atol=0.0) == []


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=6), st.integers(0, 5), st.floats(1e-6, 1.0))
def test_diff_finds_a_changed_number(vals: list[float], i: int, delta: float) -> None:
    i %= len(vals)
    changed = list(vals)
    changed[i] = vals[i] + delta * (1 + abs(vals[i]))
    out = checks.diff({"v": vals}, {"v": changed})
    assert len(out) == 1 and out[0].startswith(f"outcome.v[{i}]")
