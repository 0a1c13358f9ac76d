"""The CSM fit's fast paths compute the same floats as the library calls they replace: `_lm` is scipy's
`least_squares(method="lm")`, `_cross` is `np.cross` (linearise pays a CSM fit per aim point; see
`cellctl.csm.view_params._lm`)."""

from __future__ import annotations

import numpy as np
import pytest
from csm_synth import look_at_rows
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from cellctl.csm import view_params as vp

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.lists(finite, min_size=3, max_size=3).map(np.array)


@given(a=vec3, b=vec3)
def test_cross_is_numpys_cross_bit_for_bit(a: np.ndarray, b: np.ndarray) -> None:
    got, want = vp._cross(a, b), np.cross(a, b)
    assert got.tobytes() == want.tobytes()


def _least_squares_lm(fun, jac, x0, max_nfev):  # type: ignore[no-untyped-def]
    """What view_params called before `_lm`."""
    return least_squares(fun, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=max_nfev).x


def _pinhole_samples(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cue-like samples of a pinhole camera 1.5-3 m away (0.3 px noise), uneven weights, an origin among them."""
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-0.3, 0.3, 3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = origin - rng.uniform(1.5, 3.0) * direction
    R = look_at_rows(centre, origin + rng.normal(0, 0.1, 3))
    pp = np.array([640.0, 512.0]) + rng.normal(0, 10, 2)
    xyz = origin + rng.uniform(-0.2, 0.2, (n, 3))
    c = (xyz - centre) @ R.T
    xy = 1500.0 * c[:, :2] / c[:, 2:3] + pp + rng.normal(0, 0.3, (n, 2))
    w = rng.uniform(0.05, 1.0, n)
    return xyz, xy, w, origin + rng.normal(0, 0.05, 3), pp


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(12, 300), z0=st.floats(1.2, 3.5), fit_pp=st.booleans())
def test_the_fits_are_the_same_as_with_least_squares(seed: int, n: int, z0: float, fit_pp: bool) -> None:
    xyz, xy, w, origin, pp = _pinhole_samples(seed, n)
    kw = {"principal_sigma_px": 5.0} if fit_pp else {}
    got = vp.estimate_view_params_z0(xyz, xy, w, origin, z0, pp, **kw)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(vp, "_lm", _least_squares_lm)
        want = vp.estimate_view_params_z0(xyz, xy, w, origin, z0, pp, **kw)
    assert got == want  # every field, exactly (a frozen dataclass of floats)
    assert np.isfinite(got.rms_px) and got.rms_px < 2.0  # a real fit, not two equal failures
