"""CsmSolver: locate / project round trips on perspective cameras, invariance, model-quality faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from csm_synth import SynthCamera, make_cameras, synth_samples
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.csm import CsmSolver
from cellctl.csm.kinematics import rotvec_to_matrix
from cellctl.faults import CsmFitFailed, CsmNotEnoughCameras, CsmTargetOutsideModel, CsmTooFewSamples

CENTRE = np.array([0.5, -0.15, -0.1])
CAMS = make_cameras()
SAMPLES = synth_samples(CAMS, CENTRE, 60, 0.12, 0.0, seed=0)
SOLVER = CsmSolver(SAMPLES, target_hint=CENTRE)
offsets = st.lists(st.floats(-0.08, 0.08), min_size=3, max_size=3).map(np.array)


def _obs(cams: dict[str, SynthCamera], xyz: np.ndarray) -> dict[str, np.ndarray]:
    return {c: cam.project(xyz[None, :])[0] for c, cam in cams.items()}


@settings(max_examples=15, deadline=None)
@given(d=offsets)
def test_locate_finds_points_seen_by_perspective_cameras(d) -> None:
    target = CENTRE + d
    xyz = SOLVER.locate(_obs(CAMS, target))
    assert np.linalg.norm(xyz - target) < 2e-5


@settings(max_examples=15, deadline=None)
@given(d=offsets)
def test_project_then_locate_round_trip(d) -> None:
    target = CENTRE + d
    px = SOLVER.project(target)
    assert set(px) == set(CAMS)
    # The model's projection is the camera's (exact pinhole; Z0 is estimated against a prior, hence 0.01 px) ...
    for c, cam in CAMS.items():
        np.testing.assert_allclose(px[c], cam.project(target[None, :])[0], atol=1e-2)
    # ... and locating those pixels gives the point back.
    np.testing.assert_allclose(SOLVER.locate(px), target, atol=1e-6)


def test_two_cameras_suffice_and_more_agree() -> None:
    target = CENTRE + np.array([0.03, -0.02, 0.04])
    obs = _obs(CAMS, target)
    for pair in (("cam0", "cam1"), ("cam1", "cam2"), ("cam0", "cam2")):
        xyz = SOLVER.locate({c: obs[c] for c in pair})
        assert np.linalg.norm(xyz - target) < 5e-5


@settings(max_examples=6, deadline=None)
@given(
    rv=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3).map(np.array),
    t=st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3).map(np.array),
)
def test_locate_is_equivariant_under_rigid_transforms_of_the_nominal_frame(rv, t) -> None:
    # Expressing the samples in a rigidly moved frame moves the located target the same way: CSM depends on
    # no frame but the one the samples define.
    R = rotvec_to_matrix(rv)
    moved = {c: (xyz @ R.T + t, xy) for c, (xyz, xy) in SAMPLES.items()}
    noisy = synth_samples(CAMS, CENTRE, 60, 0.12, 0.3, seed=5)
    moved_noisy = {c: (xyz @ R.T + t, xy) for c, (xyz, xy) in noisy.items()}
    target = CENTRE + np.array([0.02, 0.01, -0.03])
    obs = _obs(CAMS, target)
    a = CsmSolver(moved, target_hint=R @ CENTRE + t).locate(obs)
    np.testing.assert_allclose(a, R @ target + t, atol=1e-5)
    b1 = CsmSolver(noisy, target_hint=CENTRE).locate(obs)
    b2 = CsmSolver(moved_noisy, target_hint=R @ CENTRE + t).locate(obs)
    np.testing.assert_allclose(b2, R @ b1 + t, atol=2e-5)


def test_noisy_distorted_cameras_locate_to_a_fraction_of_a_millimetre() -> None:
    cams = make_cameras(k1=-0.05)
    errs = []
    for seed in range(5):
        samples = synth_samples(cams, CENTRE, 80, 0.1, 0.2, seed=seed)
        solver = CsmSolver(samples, target_hint=CENTRE)
        rng = np.random.default_rng(100 + seed)
        target = CENTRE + rng.uniform(-0.05, 0.05, 3)
        obs = {c: cam.project(target[None, :])[0] + rng.normal(0, 0.2, 2) for c, cam in cams.items()}
        errs.append(np.linalg.norm(solver.locate(obs) - target))
        assert max(solver.residuals_px.values()) < 0.5
    assert float(np.median(errs)) < 1.0e-3


def test_flattening_matters_on_perspective_cameras() -> None:
    target = CENTRE + np.array([0.1, 0.05, 0.05])
    obs = _obs(CAMS, target)
    flat = CsmSolver(SAMPLES, target_hint=CENTRE).locate(obs)
    ortho = CsmSolver(SAMPLES, target_hint=CENTRE, flatten=False, max_residual_px=50.0).locate(obs)
    assert np.linalg.norm(flat - target) < 0.1 * np.linalg.norm(ortho - target)


def test_locate_many_matches_locate_and_marks_unseen() -> None:
    rng = np.random.default_rng(7)
    pts = CENTRE + rng.uniform(-0.08, 0.08, (12, 3))
    obs = {c: cam.project(pts) for c, cam in CAMS.items()}
    obs["cam0"][3] = np.nan
    obs["cam1"][3] = np.nan  # seen by cam2 only
    out = SOLVER.locate_many(obs)
    good = np.ones(12, dtype=bool)
    good[3] = False
    np.testing.assert_allclose(out[good], pts[good], atol=1e-4)
    assert np.all(np.isnan(out[3]))
    far = SOLVER.locate_many(
        {c: cam.project(np.array([[2.0, 1.0, 1.0]])) for c, cam in CAMS.items()}, max_distance_m=0.2
    )
    assert np.all(np.isnan(far))


def test_project_many_agrees_with_the_cameras() -> None:
    pts = CENTRE + np.random.default_rng(8).uniform(-0.05, 0.05, (6, 3))
    px = SOLVER.project_many(pts)
    for c, cam in CAMS.items():
        np.testing.assert_allclose(px[c], cam.project(pts), atol=1e-2)


def test_residuals_and_summary() -> None:
    assert set(SOLVER.residuals_px) == set(CAMS)
    assert all(0.0 <= v < 1e-2 for v in SOLVER.residuals_px.values())
    summary = SOLVER.summary()
    assert set(summary["cameras"]) == set(CAMS)  # type: ignore[arg-type]


def test_too_few_samples() -> None:
    few = synth_samples(CAMS, CENTRE, 5, 0.1, 0.0, seed=1)
    with pytest.raises(CsmTooFewSamples) as err:
        CsmSolver(few)
    assert err.value.context["camera"] == "cam0"
    # Zero weights do not count as samples.
    w = {c: np.r_[np.ones(5), np.zeros(55)] for c in CAMS}
    with pytest.raises(CsmTooFewSamples):
        CsmSolver(SAMPLES, sample_weights=w)


def test_not_enough_cameras() -> None:
    obs = _obs(CAMS, CENTRE)
    with pytest.raises(CsmNotEnoughCameras):
        SOLVER.locate({"cam1": obs["cam1"]})
    with pytest.raises(CsmNotEnoughCameras):
        SOLVER.locate({"cam1": obs["cam1"], "cam2": np.array([math.nan, math.nan])})
    with pytest.raises(CsmNotEnoughCameras):
        SOLVER.locate_many({"cam0": obs["cam0"][None, :]})


def test_target_outside_the_sampled_region() -> None:
    target = CENTRE + np.array([0.0, 0.5, 0.3])
    with pytest.raises(CsmTargetOutsideModel) as err:
        SOLVER.locate(_obs(CAMS, target))
    assert err.value.context["nearest_sample_m"] > 0.15


def test_residual_too_high() -> None:
    noisy = synth_samples(CAMS, CENTRE, 60, 0.12, 5.0, seed=2)
    with pytest.raises(CsmFitFailed) as err:
        CsmSolver(noisy, max_residual_px=1.0)
    assert err.value.context["rms_px"] > 1.0


def test_inconsistent_observations() -> None:
    obs = _obs(CAMS, CENTRE)
    obs["cam2"] = obs["cam2"] + np.array([40.0, -30.0])  # a mismatched spot
    with pytest.raises(CsmFitFailed, match="disagree"):
        SOLVER.locate(obs)


def test_degenerate_samples_fail_clearly() -> None:
    rng = np.random.default_rng(3)
    xyz = CENTRE + np.c_[rng.uniform(-0.1, 0.1, (30, 2)), np.zeros(30)]  # all in one plane
    samples = {c: (xyz, cam.project(xyz)) for c, cam in CAMS.items()}
    with pytest.raises(CsmFitFailed, match="three dimensions"):
        CsmSolver(samples)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="empty"):
        CsmSolver({})
    with pytest.raises(ValueError, match="xyz must be"):
        CsmSolver({"cam0": (np.zeros((10, 2)), np.zeros((10, 2)))})
    with pytest.raises(ValueError, match="non-finite"):
        xyz, xy = SAMPLES["cam0"]
        bad = xy.copy()
        bad[0] = math.inf
        CsmSolver({"cam0": (xyz, bad)})
    with pytest.raises(ValueError, match="no samples for camera"):
        SOLVER.locate({"cam9": np.zeros(2), "cam0": np.zeros(2)})
    with pytest.raises(ValueError, match="target_hint"):
        CsmSolver(SAMPLES, target_hint=np.zeros(2))
    with pytest.raises(ValueError, match="3 finite"):
        SOLVER.project(np.array([0.0, math.nan, 0.0]))


def test_location_sigma_is_the_spread_of_located_points_under_the_fit_noise() -> None:
    # Samples with 0.4 px pixel noise per axis: `location_sigma_m` must predict the spread of targets located
    # from observations with the fit's residual as their noise (within 30 %), per axis.
    cams = make_cameras()
    samples = synth_samples(cams, CENTRE, 80, 0.1, 0.4, seed=3)
    solver = CsmSolver(samples, target_hint=CENTRE)
    sig = solver.location_sigma_m(CENTRE)
    rng = np.random.default_rng(5)
    clean = _obs(cams, CENTRE)
    res = max(solver.residuals_px.values())
    located = np.array([solver.locate({c: v + rng.normal(0, res, 2) for c, v in clean.items()}) for _ in range(40)])
    spread = located.std(axis=0)
    assert np.all(spread < 1.3 * sig) and np.all(spread > 0.7 * sig / 1.3)
    # Noisier samples, larger sigma.
    noisy = CsmSolver(synth_samples(cams, CENTRE, 80, 0.1, 0.9, seed=3), target_hint=CENTRE)
    assert np.all(noisy.location_sigma_m(CENTRE) > 1.8 * sig)
