"""Calibrate-once baseline: pinhole + k1 fit and triangulation."""

from __future__ import annotations

import numpy as np
import pytest
from csm_synth import make_cameras, synth_samples

from cellctl.csm import BaselineSolver, fit_pinhole
from cellctl.faults import CsmNotEnoughCameras, CsmTooFewSamples

CENTRE = np.array([0.5, -0.15, -0.1])


def test_fit_recovers_the_camera() -> None:
    cams = make_cameras(k1=-0.05)
    samples = synth_samples(cams, CENTRE, 120, 0.3, 0.0, seed=0)
    for c, (xyz, xy) in samples.items():
        cam = fit_pinhole(xyz, xy)
        assert cam.rms_px < 1e-3
        assert cam.k1 == pytest.approx(-0.05, abs=1e-3)
        assert cam.fx == pytest.approx(1200.0, rel=1e-3)
        np.testing.assert_allclose(cam.centre_m, cams[c].centre, atol=1e-3)


def test_triangulation_round_trip() -> None:
    cams = make_cameras(k1=-0.05)
    base = BaselineSolver(synth_samples(cams, CENTRE, 120, 0.3, 0.1, seed=1))
    assert all(v < 0.2 for v in base.residuals_px.values())
    target = CENTRE + np.array([0.1, -0.05, 0.08])
    obs = {c: cam.project(target[None, :])[0] for c, cam in cams.items()}
    assert np.linalg.norm(base.locate(obs) - target) < 0.5e-3
    px = base.project(target)
    for c in cams:
        np.testing.assert_allclose(px[c], obs[c], atol=0.2)


def test_baseline_errors() -> None:
    cams = make_cameras()
    with pytest.raises(CsmTooFewSamples):
        BaselineSolver(synth_samples(cams, CENTRE, 5, 0.3, 0.0, seed=2))
    base = BaselineSolver(synth_samples(cams, CENTRE, 40, 0.3, 0.0, seed=3))
    with pytest.raises(CsmNotEnoughCameras):
        base.locate({"cam0": np.array([600.0, 500.0])})
    with pytest.raises(ValueError):
        base.locate({"camX": np.array([600.0, 500.0]), "cam0": np.array([600.0, 500.0])})
