"""Camera shake: the image shift of a frame against a reference, the mean pose, spots moved into it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from cellctl.vision.laser import dark_shots
from cellctl.vision.shake import (
    _coarse_shift,
    _lattice_step,
    detect_spots_registered,
    frame_shift,
    mean_pose_shift,
    pass_mean_pose,
    register,
    to_mean_pose,
)

H, W = 240, 320


def _scene(seed: int = 0) -> np.ndarray:
    """A printed-bag-like texture (float32, 0..255): smoothed noise with some sharp edges."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 2.5)
    img = (img - img.min()) / (img.max() - img.min()) * 160 + 40
    img[60:120, 100:180] *= 0.6  # a printed block (its edges a little soft, as a lens leaves them)
    return cv2.GaussianBlur(img, (0, 0), 0.8).astype(np.float32)


def _shaken(scene: np.ndarray, shake: tuple[float, float], noise: float, seed: int, gain: float = 1.0) -> np.ndarray:
    """The scene seen through a camera shaken by `shake` px: a scene point at x appears at x + shake."""
    # An exact (band-limited) shift: resampling with an interpolation kernel would itself smooth by an amount
    # that depends on the sub-pixel phase, and the test would measure that instead of the registration.
    img = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(scene), (shake[1], shake[0]))).real
    rng = np.random.default_rng(seed)
    img = gain * img + rng.normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@settings(max_examples=12, deadline=None)
@given(
    jx=st.floats(-3.0, 3.0),
    jy=st.floats(-3.0, 3.0),
    kx=st.floats(-1.0, 1.0),
    ky=st.floats(-1.0, 1.0),
    gain=st.floats(0.8, 1.2),
)
def test_shift_between_two_shaken_frames(jx: float, jy: float, kx: float, ky: float, gain: float) -> None:
    scene = _scene()
    ref = _shaken(scene, (kx, ky), 2.0, 1)
    frame = _shaken(scene, (jx, jy), 2.0, 2, gain=gain)
    u = frame_shift(frame, ref, roi=(20, 20, W - 20, H - 20))
    # frame(x) ~ ref(x + u): u = shake_ref - shake_frame. (The shake being corrected is 0.4-1.1 px per axis.)
    assert abs(u[0] - (kx - jx)) < 0.04
    assert abs(u[1] - (ky - jy)) < 0.04


def test_laser_spots_and_highlights_do_not_pull_the_shift() -> None:
    scene = _scene(3)
    ref = _shaken(scene, (0.0, 0.0), 2.0, 4)
    frame = _shaken(scene, (1.3, -0.7), 2.0, 5).astype(np.float32)
    rng = np.random.default_rng(6)
    yy, xx = np.mgrid[0:H, 0:W]
    for cx, cy in rng.uniform([30, 30], [W - 30, H - 30], (40, 2)):  # a grid laser's spots, saturated cores
        frame += 255 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 1.5**2))
    frame[100:110, 200:215] = 255  # a highlight
    u = frame_shift(np.clip(frame, 0, 255).astype(np.uint8), ref)
    assert u == pytest.approx((-1.3, 0.7), abs=0.06)


def test_mean_pose_of_dark_frames_and_spots_moved_into_it() -> None:
    scene = _scene(7)
    shakes = np.array([[0.6, -0.4], [-0.2, 0.3], [0.1, 0.5], [-0.5, -0.1], [0.3, 0.2], [-0.3, -0.5]])
    darks = [_shaken(scene, tuple(j), 1.5, 10 + k) for k, j in enumerate(shakes)]
    to_mean = mean_pose_shift(darks)
    want = shakes[0] - shakes.mean(axis=0)  # the first frame's shake about the mean
    np.testing.assert_allclose(to_mean, want, atol=0.04)
    # A spot at scene point p appears at p + shake_on in a laser-on frame; moved into the mean pose it is at
    # p + mean shake.
    on_shake = np.array([1.1, -0.9])
    on = _shaken(scene, tuple(on_shake), 1.5, 99)
    p = np.array([[150.0, 120.0], [40.5, 200.25]])
    xy = to_mean_pose(p + on_shake, frame_shift(on, darks[0]), to_mean)
    np.testing.assert_allclose(xy, p + shakes.mean(axis=0), atol=0.06)


def test_a_pass_mean_over_dark_and_laser_on_frames_is_nearer_the_long_run_pose() -> None:
    # The CSM models describe the cameras' long-run pose (hundreds of cue captures); a pass has 6 dark frames
    # and 24 laser-on frames, each with its own shake. The spots moved into the mean of all 30 sit nearer the
    # long-run pose than those moved into the mean of the 6 dark frames.
    scene = _scene(11)
    rng = np.random.default_rng(12)
    errs_dark, errs_pass = [], []
    for trial in range(4):
        shakes = rng.normal(0.0, 0.45, (30, 2))  # the twin's default jitter, px per frame (long-run mean 0)
        darks = [_shaken(scene, tuple(j), 1.5, 100 * trial + k) for k, j in enumerate(shakes[:6])]
        ons = [_shaken(scene, tuple(j), 1.5, 100 * trial + 50 + k) for k, j in enumerate(shakes[6:])]
        to_mean = mean_pose_shift(darks)
        us = [frame_shift(f, darks[0]) for f in ons]
        p = np.array([[150.0, 120.0]])
        for to in (to_mean, pass_mean_pose(to_mean, len(darks), us)):
            xy = to_mean_pose(p + shakes[6], us[0], to)  # a spot of the first laser-on frame
            (errs_dark if to is to_mean else errs_pass).append(float(np.linalg.norm(xy - p)))
        # against the pass's own mean pose (what it estimates), it is as good as the registration
        np.testing.assert_allclose(
            to_mean_pose(p + shakes[6], us[0], pass_mean_pose(to_mean, len(darks), us)),
            p + shakes.mean(axis=0),
            atol=0.06,
        )
    assert np.mean(errs_pass) < np.mean(errs_dark)


@given(
    darks=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=8),
    ons=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), max_size=30),
)
def test_pass_mean_pose_is_the_mean_of_every_frames_shift(
    darks: list[tuple[float, float]], ons: list[tuple[float, float]]
) -> None:
    # the first dark frame is the reference (its own shift 0); mean_pose_shift gives the darks' mean shift
    us = [(0.0, 0.0), *darks[1:]]
    to_mean = tuple(np.mean(us, axis=0))
    got = pass_mean_pose(to_mean, len(us), ons)  # type: ignore[arg-type]
    np.testing.assert_allclose(got, np.mean([*us, *ons], axis=0), atol=1e-12)
    assert pass_mean_pose(to_mean, len(us), []) == pytest.approx(to_mean, abs=1e-12)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_dark"):
        pass_mean_pose(to_mean, 0, ons)  # type: ignore[arg-type]


def test_bad_input_is_named() -> None:
    scene = _shaken(_scene(), (0, 0), 0.0, 0)
    with pytest.raises(ValueError, match="same shape"):
        frame_shift(scene, scene[:-1])
    with pytest.raises(ValueError, match="too small"):
        frame_shift(scene, scene, roi=(0, 0, 12, 12))
    flat = np.full((H, W), 90, np.uint8)
    with pytest.raises(ValueError, match=r"texture|usable"):
        frame_shift(flat, flat)
    with pytest.raises(ValueError, match="at least one"):
        mean_pose_shift([])


def _printed(seed: int) -> np.ndarray:
    """Sharper print than `_scene` (the hard scenario's bags): residual edges if the frames are misregistered."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 1.2)
    img = (img - img.min()) / (img.max() - img.min()) * 170 + 30
    for _ in range(12):  # printed blocks and lines with hard edges
        x, y = rng.integers(0, W - 40), rng.integers(0, H - 30)
        img[y : y + rng.integers(3, 30), x : x + rng.integers(3, 40)] *= rng.uniform(0.4, 0.8)
    return cv2.GaussianBlur(img, (0, 0), 0.6).astype(np.float32)


@settings(max_examples=10, deadline=None)
@given(jx=st.floats(-3.5, 3.5), jy=st.floats(-3.5, 3.5), gain=st.floats(0.75, 1.25), seed=st.integers(0, 50))
def test_a_dark_laser_gives_no_spots_and_a_lit_one_its_spots(jx: float, jy: float, gain: float, seed: int) -> None:
    # Two laser-off frames a shake of up to 3.5 px apart with flicker (the hard scenario's 0.05 deg): the frames
    # are registered and differenced with the same shift, so the print cancels and nothing is a spot.
    scene = _printed(seed)
    off = _shaken(scene, (0.0, 0.0), 3.0, seed + 1)
    dark = _shaken(scene, (jx, jy), 3.0, seed + 2, gain=gain)
    roi = (24, 24, W - 24, H - 24)
    xy, reg = detect_spots_registered(dark, off, roi=roi)
    assert reg is not None and reg.shift_px == pytest.approx((-jx, -jy), abs=0.08)
    assert len(xy) == 0, xy
    # The same frame with spots: found where they are, moved into the reference's pose by the shift.
    lit = dark.astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    spots = np.array([[80.3, 70.6], [160.5, 120.2], [230.8, 170.4]])
    for cx, cy in spots:
        lit += 120 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 1.3**2))
    xy, reg = detect_spots_registered(np.clip(lit, 0, 255).astype(np.uint8), off, roi=roi, to_mean=(0.25, -0.5))
    assert reg is not None and len(xy) == 3
    want = spots + np.array(reg.shift_px) - np.array([0.25, -0.5])
    got = xy[np.argsort(xy[:, 0])]
    np.testing.assert_allclose(got, want, atol=0.2)  # centroids on print under noise: 0.1 px is their own error


@settings(max_examples=12, deadline=None)
@given(jx=st.floats(-6.5, 6.5), jy=st.floats(-6.5, 6.5), gain=st.floats(0.8, 1.2), seed=st.integers(0, 50))
@example(jx=-6.0, jy=4.0, gain=1.0, seed=21)  # the coarse start stays at 0 here; the fallback finds it
def test_shakes_of_several_pixels_are_found_from_the_coarse_start(jx: float, jy: float, gain: float, seed: int) -> None:
    # Sharp print and shakes up to 6.5 px per axis (the limit is 8): the registration ends on the true shift. Within
    # 6 px the quarter-resolution start itself lands within reach of the full-resolution iteration; beyond it, on
    # some prints, it stays near 0 (all 51 prints on a 0.5 px grid: first at 6.5 px, seed 21; seed 10 from 7.1 px)
    # and the phase-correlation fallback takes over. The twin's per-frame shake is about 1 px (jitter 0.02 deg).
    scene = _printed(seed)
    ref = _shaken(scene, (0.0, 0.0), 3.0, seed + 1)
    frame = _shaken(scene, (jx, jy), 3.0, seed + 2, gain=gain)
    roi = (24, 24, W - 24, H - 24)
    if np.hypot(jx, jy) <= 6.0:
        start = _coarse_shift(frame, ref, roi, 8.0, True)
        assert start is not None and np.hypot(start[0] + jx, start[1] + jy) < 0.5
    assert register(frame, ref, roi=roi).shift_px == pytest.approx((-jx, -jy), abs=0.05)


def test_a_region_too_small_for_the_coarse_level_starts_from_phase_correlation() -> None:
    scene = _printed(4)
    ref = _shaken(scene, (0.0, 0.0), 2.0, 5)
    frame = _shaken(scene, (1.6, -0.9), 2.0, 6)
    roi = (100, 80, 130, 110)  # 30 x 30 px: 7 x 7 at a quarter of the resolution
    assert _coarse_shift(frame, ref, roi, 8.0, True) is None
    assert frame_shift(frame, ref, roi=roi) == pytest.approx((-1.6, 0.9), abs=0.08)


@given(w=st.integers(1, 600), h=st.integers(1, 600), n=st.integers(1, 5000))
def test_the_coarse_lattice_step_is_the_smallest_within_the_budget(w: int, h: int, n: int) -> None:
    def size(s: int) -> int:
        return ((w + s - 1) // s) * ((h + s - 1) // s)

    s = _lattice_step(w, h, n)
    assert size(s) <= n
    assert s == 1 or size(s - 1) > n


def test_dark_shots_are_the_shots_without_spots() -> None:
    lit = {"cam0": np.zeros((30, 2)), "cam1": np.zeros((25, 2)), "cam2": np.zeros((0, 2))}
    stray = {"cam0": np.zeros((1, 2)), "cam1": np.zeros((0, 2)), "cam2": np.zeros((1, 2))}
    none = {"cam0": np.zeros((0, 2)), "cam1": np.zeros((0, 2)), "cam2": np.zeros((0, 2))}
    assert dark_shots([lit, lit, lit]) == []
    assert dark_shots([none, stray, lit, none]) == [0, 1, 3]  # a laser back for the last shots but one
    assert dark_shots([]) == []
