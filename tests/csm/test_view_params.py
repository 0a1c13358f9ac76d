"""View parameters (paper 000 eqs 1-10): recovery from synthetic samples, invariances, flattening."""

from __future__ import annotations

import math

import numpy as np
import pytest
from csm_synth import look_at_rows
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import rotvec_to_matrix
from cellctl.csm.view_params import (
    ViewParams,
    estimate_view_params,
    estimate_view_params_flattened,
    estimate_view_params_z0,
    flatten,
    jacobian_ortho,
    locate_linear,
    project_ortho,
    rotation_of,
    view_matrix,
    view_params_from_rotation,
)

rotvecs = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)


def _true_params(rv: np.ndarray, scale: float, c5: float, c6: float) -> np.ndarray:
    return view_params_from_rotation(rotvec_to_matrix(rv), scale, c5, c6)


@settings(max_examples=40, deadline=None)
@given(
    rv=rotvecs,
    scale=st.floats(100.0, 2000.0),
    c56=st.tuples(st.floats(0, 1280), st.floats(0, 1024)),
    origin=vec3,
    seed=st.integers(0, 2**31 - 1),
)
def test_recovers_known_view_parameters(rv, scale, c56, origin, seed) -> None:
    c_true = _true_params(rv, scale, *c56)
    rng = np.random.default_rng(seed)
    xyz = origin + rng.uniform(-0.2, 0.2, (30, 3))
    xy = project_ortho(c_true, xyz - origin)
    view = estimate_view_params(xyz, xy, None, origin)
    # C1..C4 are a quaternion up to sign; the model (A, C5, C6) is unique.
    np.testing.assert_allclose(view_matrix(np.array(view.c)), view_matrix(c_true), atol=1e-6 * scale)
    assert view.rms_px < 1e-6
    assert view.scale_px_per_m == pytest.approx(scale, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(rv=rotvecs, seed=st.integers(0, 2**31 - 1))
def test_rows_are_a_scaled_rotation(rv, seed) -> None:
    c = np.random.default_rng(seed).normal(size=6)
    c[:4] *= 10
    R = rotation_of(c)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(view_matrix(c)[:, :3], np.sum(c[:4] ** 2) * R[:2], atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(rv=rotvecs, scale=st.floats(100.0, 2000.0), Rw=rotvecs, tw=vec3, seed=st.integers(0, 2**31 - 1))
def test_fit_is_invariant_under_rigid_transforms(rv, scale, Rw, tw, seed) -> None:
    # Moving the world rigidly (samples and origin) changes the view's rotation by the same rotation and leaves
    # C5, C6, the residual and every prediction unchanged.
    rng = np.random.default_rng(seed)
    c_true = _true_params(rv, scale, 600.0, 500.0)
    xyz = rng.uniform(-0.2, 0.2, (25, 3))
    xy = project_ortho(c_true, xyz) + rng.normal(0, 0.3, (25, 2))
    w = rng.uniform(0.1, 1.0, 25)
    v1 = estimate_view_params(xyz, xy, w, np.zeros(3))
    R = rotvec_to_matrix(Rw)
    xyz2 = xyz @ R.T + tw
    v2 = estimate_view_params(xyz2, xy, w, tw)
    np.testing.assert_allclose(v2.rotation, v1.rotation @ R.T, atol=1e-6)
    assert v2.c[4:] == pytest.approx(v1.c[4:], abs=1e-5)
    assert v2.rms_px == pytest.approx(v1.rms_px, abs=1e-7)
    np.testing.assert_allclose(v2.project(xyz2), v1.project(xyz), atol=1e-5)


def test_zero_weights_ignore_outliers() -> None:
    c_true = _true_params(np.array([0.3, -1.0, 0.5]), 600.0, 640.0, 512.0)
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-0.2, 0.2, (40, 3))
    xy = project_ortho(c_true, xyz)
    xy[:5] += 80.0
    w = np.ones(40)
    w[:5] = 0.0
    view = estimate_view_params(xyz, xy, w, np.zeros(3))
    assert view.n_samples == 35
    np.testing.assert_allclose(view_matrix(np.array(view.c)), view_matrix(c_true), atol=1e-6)


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(2)
    c = rng.normal(size=6) * 5
    d = rng.normal(size=(7, 3))
    J = jacobian_ortho(c, d)
    eps = 1e-6
    Jn = np.stack(
        [(project_ortho(c + eps * e, d) - project_ortho(c - eps * e, d)) / (2 * eps) for e in np.eye(6)], axis=-1
    )
    np.testing.assert_allclose(J, Jn, atol=1e-6)


def _pinhole(f: float, pp: np.ndarray, centre: np.ndarray, R: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    pc = (xyz - centre) @ R.T
    return pp + f * pc[:, :2] / pc[:, 2:3]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dist=st.floats(1.5, 3.0), f=st.floats(800.0, 2000.0))
def test_flattening_makes_a_pinhole_exactly_orthographic(seed, dist, f) -> None:
    # With the true Z0 and principal point, flattened pinhole samples fit eqs 1-2 exactly (module derivation).
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-0.3, 0.3, 3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = origin - dist * direction
    R = look_at_rows(centre, origin + rng.normal(0, 0.1, 3))
    pp = np.array([640.0, 512.0]) + rng.normal(0, 10, 2)
    xyz = origin + rng.uniform(-0.15, 0.15, (40, 3))
    xy = _pinhole(f, pp, centre, R, xyz)
    z0 = float((origin - centre) @ R[2])
    flat = flatten(xyz, xy, origin, R[2], z0, pp)
    view = estimate_view_params(xyz, flat, None, origin)
    assert view.rms_px < 1e-6
    np.testing.assert_allclose(view.optical_axis, R[2], atol=1e-6)
    assert view.scale_px_per_m == pytest.approx(f / z0, rel=1e-6)
    # The alternating fit (axis from the fit itself) converges to the same model, and predicts raw pixels.
    v2 = estimate_view_params_flattened(xyz, xy, None, origin, z0, pp)
    # (Its fixed point stops within a fraction of a millipixel: 1.9e-4 px on a random draw at the strongest
    # perspective, seed 375, 1.5 m, f 800, the same on the session-7 code.)
    assert v2.rms_px < 1e-3
    np.testing.assert_allclose(v2.project(xyz), xy, atol=1e-3)
    # Z0 estimated from a wrong prior converges to the true depth.
    v3 = estimate_view_params_z0(xyz, xy, None, origin, 1.3 * z0, pp, z0_sigma_rel=10.0)
    assert v3.z0_m == pytest.approx(z0, rel=1e-3)
    assert v3.rms_px < 1e-3


def test_locate_linear_inverts_the_model(cameras) -> None:
    origin = np.array([0.55, -0.1, -0.1])
    rng = np.random.default_rng(3)
    views = []
    xyz = origin + rng.uniform(-0.15, 0.15, (50, 3))
    for cam in cameras.values():
        z0 = float((origin - cam.centre) @ cam.R[2])
        views.append(estimate_view_params_flattened(xyz, cam.project(xyz), None, origin, z0, cam.pp))
    targets = origin + rng.uniform(-0.1, 0.1, (5, 3))
    obs = np.stack([v.project(targets) for v in views])
    obs[0, 1] = np.nan  # one camera misses the second target; two others remain
    obs[1:, 4] = np.nan  # the fifth target is seen by one camera only
    out, seen = locate_linear(views, obs)
    np.testing.assert_allclose(out[:4], targets[:4], atol=1e-7)
    assert np.all(np.isnan(out[4]))
    assert seen.tolist() == [3, 2, 3, 3, 1]


def test_bad_inputs_are_rejected() -> None:
    xyz = np.random.default_rng(4).uniform(-1, 1, (10, 3))
    with pytest.raises(ValueError, match="span three dimensions"):
        flat = xyz.copy()
        flat[:, 2] = 0.0
        estimate_view_params(flat, np.zeros((10, 2)), None, np.zeros(3))
    with pytest.raises(ValueError, match="xy must be"):
        estimate_view_params(xyz, np.zeros((9, 2)), None, np.zeros(3))
    with pytest.raises(ValueError, match="non-negative"):
        estimate_view_params(xyz, np.zeros((10, 2)), -np.ones(10), np.zeros(3))
    with pytest.raises(ValueError, match="at least 4"):
        estimate_view_params(xyz[:3], np.zeros((3, 2)), None, np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        bad = xyz.copy()
        bad[0, 0] = math.nan
        estimate_view_params(bad, np.zeros((10, 2)), None, np.zeros(3))
    with pytest.raises(ValueError, match="positive"):
        estimate_view_params_flattened(xyz, np.zeros((10, 2)), None, np.zeros(3), 0.0, (0.0, 0.0))


def test_summary_is_plain_data() -> None:
    v = ViewParams(c=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0), rms_px=0.1234567)
    s = v.summary()
    assert s["scale_px_per_m"] == 30.0
    assert s["rms_px"] == 0.1235


def test_perspective_jacobian_matches_finite_differences() -> None:
    from cellctl.csm.view_params import jacobian_perspective, project_perspective

    rng = np.random.default_rng(5)
    c = rng.normal(size=6) * 5
    d = rng.normal(size=(6, 3)) * 0.1
    p = np.array([600.0, 500.0])
    x = np.r_[c, 0.4]
    eps = 1e-6

    def f(v: np.ndarray) -> np.ndarray:
        return project_perspective(v[:6], v[6], d, p)

    Jn = np.stack([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(7)], axis=-1)
    np.testing.assert_allclose(jacobian_perspective(c, 0.4, d, p), Jn, atol=1e-6)


def test_principal_point_can_be_estimated() -> None:
    rng = np.random.default_rng(6)
    origin = np.array([0.5, -0.1, 0.0])
    centre = origin + np.array([-1.5, -1.2, 1.3])
    R = look_at_rows(centre, origin)
    pp = np.array([652.0, 498.0])
    xyz = origin + rng.uniform(-0.25, 0.25, (80, 3))
    xy = _pinhole(1200.0, pp, centre, R, xyz)
    z0 = float((origin - centre) @ R[2])
    v = estimate_view_params_z0(
        xyz, xy, None, origin, 1.1 * z0, (639.5, 511.5), z0_sigma_rel=10.0, principal_sigma_px=100.0
    )
    assert v.rms_px < 0.05
    np.testing.assert_allclose(v.principal_px, pp, atol=1.0)
