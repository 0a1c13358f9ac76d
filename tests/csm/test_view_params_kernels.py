"""The CSM fits' compiled residuals and Jacobians against the numpy model functions they stand for, and the fits
made with them against the same fits through the numpy forms (`cellctl.csm.view_params`, end of module)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_view_params_lm import _pinhole_samples

from cellctl.csm import view_params as vp


def _case(seed: int, n: int) -> tuple[np.ndarray, ...]:
    """View parameters of a camera ~1000 px/m (a scaled unit quaternion, C5, C6 near the image centre), samples
    within 0.3 m of the origin, their pixels off the model by a few px, uneven weights, a principal point."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    c = np.concatenate([q / np.linalg.norm(q) * np.sqrt(rng.uniform(500, 2000)), rng.uniform(300, 900, 2)])
    d = rng.uniform(-0.3, 0.3, (n, 3))
    pix = vp.project_ortho(c, d) + rng.normal(0, 3.0, (n, 2))
    sw = np.sqrt(rng.uniform(0.05, 1.0, n))
    return c, d, pix, sw, rng.uniform(600, 680, 2), np.array([rng.uniform(0.2, 0.8)])


def _close(got: np.ndarray, want: np.ndarray) -> None:
    # The numpy forms reach their sums through BLAS, which may fuse multiply and add: the last bits differ.
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-9 * max(1.0, float(np.abs(want).max())))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300))
def test_orthographic_residuals_and_jacobian_are_the_models(seed: int, n: int) -> None:
    c, d, pix, sw, _, _ = _case(seed, n)
    _close(vp._k_ortho_residual(c, d, pix, sw), ((vp.project_ortho(c, d) - pix) * sw[:, None]).ravel())
    _close(vp._k_ortho_jacobian(c, d, sw), (vp.jacobian_ortho(c, d) * sw[:, None, None]).reshape(-1, 6))


def _perspective_residual(x, d, pu, sw, p, prior_scale, inv_prior):  # type: ignore[no-untyped-def]
    """`estimate_view_params_z0`'s residuals written with the numpy model functions."""
    r = ((vp.project_perspective(x[:6], x[6], d, p) - pu) * sw[:, None]).ravel()
    return np.append(r, prior_scale * (x[6] - inv_prior))


def _perspective_jacobian(x, d, sw, p, prior_scale):  # type: ignore[no-untyped-def]
    J = np.zeros((2 * len(d) + 1, 7))
    J[:-1] = (vp.jacobian_perspective(x[:6], x[6], d, p) * sw[:, None, None]).reshape(-1, 7)
    J[-1, 6] = prior_scale
    return J


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), prior_scale=st.floats(0.01, 100.0))
def test_perspective_residuals_and_jacobian_are_the_models(seed: int, n: int, prior_scale: float) -> None:
    c, d, pix, sw, p, inv_z0 = _case(seed, n)
    x = np.concatenate([c, inv_z0])
    _close(
        vp._k_perspective_residual(x, d, pix, sw, p, prior_scale, 0.5),
        _perspective_residual(x, d, pix, sw, p, prior_scale, 0.5),
    )
    _close(vp._k_perspective_jacobian(x, d, sw, p, prior_scale), _perspective_jacobian(x, d, sw, p, prior_scale))


def _perspective_pp_residual(x, d, pu, sw, p, prior_scale, inv_prior, pp_scale):  # type: ignore[no-untyped-def]
    """The same with the principal point x[7:9] estimated (its prior about p): the numpy form the fit had before
    it was compiled."""
    r = ((vp.project_perspective(x[:6], x[6], d, x[7:9]) - pu) * sw[:, None]).ravel()
    return np.concatenate([r, [prior_scale * (x[6] - inv_prior)], (x[7:9] - p) * pp_scale])


def _perspective_pp_jacobian(x, d, sw, prior_scale, pp_scale):  # type: ignore[no-untyped-def]
    J = np.zeros((2 * len(d) + 3, 9))
    J[: 2 * len(d), :7] = (vp.jacobian_perspective(x[:6], x[6], d, x[7:9]) * sw[:, None, None]).reshape(-1, 7)
    # d x / d p = 1 - 1 / D for each image axis, D = 1 + r3.d / Z0 with the axis of `rotation_of`.
    g = (1.0 - 1.0 / (1.0 + x[6] * (d @ vp.rotation_of(x[:6])[2]))) * sw
    J[0 : 2 * len(d) : 2, 7] = g
    J[1 : 2 * len(d) : 2, 8] = g
    J[-3, 6] = prior_scale
    J[-2, 7] = J[-1, 8] = pp_scale
    return J


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 300),
    prior_scale=st.floats(0.01, 100.0),
    pp_scale=st.floats(1e-4, 1.0),
)
def test_principal_point_residuals_and_jacobian_are_the_models(
    seed: int, n: int, prior_scale: float, pp_scale: float
) -> None:
    c, d, pix, sw, p, inv_z0 = _case(seed, n)
    # The estimated principal point off its prior by up to 60 px.
    x = np.concatenate([c, inv_z0, p + np.random.default_rng(seed + 1).uniform(-60, 60, 2)])
    _close(
        vp._k_perspective_pp_residual(x, d, pix, sw, p, prior_scale, 0.5, pp_scale),
        _perspective_pp_residual(x, d, pix, sw, p, prior_scale, 0.5, pp_scale),
    )
    _close(
        vp._k_perspective_pp_jacobian(x, d, sw, prior_scale, pp_scale),
        _perspective_pp_jacobian(x, d, sw, prior_scale, pp_scale),
    )


def _numpy_ortho_residual(c, d, pix, sw):  # type: ignore[no-untyped-def]
    return ((vp.project_ortho(c, d) - pix) * sw[:, None]).ravel()


def _numpy_ortho_jacobian(c, d, sw):  # type: ignore[no-untyped-def]
    return (vp.jacobian_ortho(c, d) * sw[:, None, None]).reshape(-1, 6)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(12, 300),
    z0=st.floats(1.2, 3.5),
    principal_sigma=st.sampled_from([None, 5.0, 50.0]),
)
def test_the_fits_are_those_of_the_numpy_forms(seed: int, n: int, z0: float, principal_sigma: float | None) -> None:
    # The whole CSM fit (orthographic start, flattening rounds, Z0 joint fit, with or without the principal point:
    # the daemon's csm.principal_sigma_px is 50) through the compiled functions and through the numpy forms: the
    # same model to far below a pixel (MINPACK stops at 1e-12 relative).
    xyz, xy, w, origin, pp = _pinhole_samples(seed, n)
    # The prior 20 px off the true principal point, as the image centre is off a real camera's.
    prior = pp + np.random.default_rng(seed).uniform(-20, 20, 2)
    got = vp.estimate_view_params_z0(xyz, xy, w, origin, z0, prior, principal_sigma_px=principal_sigma)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(vp, "_k_ortho_residual", _numpy_ortho_residual)
        m.setattr(vp, "_k_ortho_jacobian", _numpy_ortho_jacobian)
        m.setattr(vp, "_k_perspective_residual", _perspective_residual)
        m.setattr(vp, "_k_perspective_jacobian", _perspective_jacobian)
        m.setattr(vp, "_k_perspective_pp_residual", _perspective_pp_residual)
        m.setattr(vp, "_k_perspective_pp_jacobian", _perspective_pp_jacobian)
        want = vp.estimate_view_params_z0(xyz, xy, w, origin, z0, prior, principal_sigma_px=principal_sigma)
    if principal_sigma is not None:
        assert got.principal_px != tuple(prior)  # the principal point was estimated
        # Few samples leave the principal point itself weakly determined (12 samples: 8e-6 px apart); the
        # projections below, what the fit is for, still agree to 1e-6 px.
        np.testing.assert_allclose(got.principal_px, want.principal_px, rtol=0, atol=1e-4)
    probe = origin + np.random.default_rng(seed).uniform(-0.2, 0.2, (50, 3))
    np.testing.assert_allclose(got.project(probe), want.project(probe), rtol=0, atol=1e-6)
    assert got.rms_px == pytest.approx(want.rms_px, rel=1e-6, abs=1e-9)
    assert np.isfinite(got.rms_px) and got.rms_px < 2.0  # a real fit, not two equal failures


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    shift=st.lists(st.floats(-0.25, 0.25), min_size=3, max_size=3),
    principal_sigma=st.sampled_from([None, 50.0]),
)
def test_the_warm_start_is_the_previous_camera_about_the_new_origin(
    seed: int, shift: list[float], principal_sigma: float | None
) -> None:
    # The previous fit re-expressed about another origin (depth, scale and C5, C6 moved) is the same pinhole:
    # it predicts the same raw pixels everywhere.
    xyz, xy, w, origin, pp = _pinhole_samples(seed, 120)
    prev = vp.estimate_view_params_z0(xyz, xy, w, origin, 2.0, pp, principal_sigma_px=principal_sigma)
    o = origin + np.array(shift)
    x0 = vp._warm_start(prev, o, pp, principal_sigma is not None, (0.3, 30.0))
    assert x0 is not None
    moved = vp.ViewParams(
        c=tuple(float(v) for v in x0[:6]),  # type: ignore[arg-type]
        origin_m=tuple(o),  # type: ignore[arg-type]
        z0_m=1.0 / x0[6],
        principal_px=tuple(x0[7:9]) if principal_sigma is not None else tuple(pp),  # type: ignore[arg-type]
    )
    probe = origin + np.random.default_rng(seed).uniform(-0.3, 0.3, (50, 3))
    np.testing.assert_allclose(moved.project(probe), prev.project(probe), rtol=0, atol=1e-8)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(30, 300),
    shift=st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
    principal_sigma=st.sampled_from([None, 5.0, 50.0]),
)
def test_a_fit_started_from_the_previous_one_is_the_fit_from_the_flattened_start(
    seed: int, n: int, shift: list[float], principal_sigma: float | None
) -> None:
    # As the solver fits: about one origin, then about another with weights toward it, from the previous fit
    # (warm) or without one (the flattened start): the same model, to far below a pixel.
    from cellctl.csm.solver import distance_weights

    xyz, xy, w, origin, pp = _pinhole_samples(seed, n)
    prior = pp + np.random.default_rng(seed).uniform(-20, 20, 2)
    kw = {"principal_sigma_px": principal_sigma}
    prev = vp.estimate_view_params_z0(xyz, xy, w * distance_weights(xyz, origin, 0.1), origin, 2.0, prior, **kw)
    o = origin + np.array(shift)
    w2 = w * distance_weights(xyz, o, 0.1)
    warm = vp.estimate_view_params_z0(xyz, xy, w2, o, 2.0, prior, prev, **kw)
    cold = vp.estimate_view_params_z0(xyz, xy, w2, o, 2.0, prior, **kw)
    probe = o + np.random.default_rng(seed).uniform(-0.2, 0.2, (50, 3))
    np.testing.assert_allclose(warm.project(probe), cold.project(probe), rtol=0, atol=1e-5)
    assert warm.rms_px == pytest.approx(cold.rms_px, rel=1e-6, abs=1e-9)
