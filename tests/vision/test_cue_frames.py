"""Cue pixels of a sampling pose in the mean camera pose of its captures (camera shake measured, not averaged)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from cellctl.vision.cue_frames import cue_roi, decode_pose, mean_image, pattern_blobs
from cellctl.vision.cues import frames_needed, lit_in_frame

H, W = 320, 400
CUES = np.array([[150.0, 120.0], [250.5, 118.25], [152.75, 200.5], [248.0, 203.0], [200.25, 160.75], [300.5, 160.0]])


def _scene(seed: int) -> np.ndarray:
    """The tool and the bags behind it: smoothed noise with a few sharp edges (float32, 0..255)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 2.5)
    img = (img - img.min()) / (img.max() - img.min()) * 150 + 30
    img[90:230, 130:320] *= 0.7  # the tool's plate
    return cv2.GaussianBlur(img, (0, 0), 0.8).astype(np.float32)


def _capture(scene: np.ndarray, lit: list[int], shake: np.ndarray, seed: int) -> np.ndarray:
    """One capture through a camera shaken by `shake` px (a scene point at x appears at x + shake), the lit
    cues' LEDs as small saturated blobs, sensor noise."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = scene.copy()
    for k in lit:
        cx, cy = CUES[k]
        img = img + 230 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 1.6**2))
    # An exact (band-limited) shift of the whole image, LEDs included.
    img = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(img), (shake[1], shake[0]))).real
    img = img + np.random.default_rng(seed).normal(0, 1.5, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _pose(shakes: np.ndarray, frames: int, seed: int) -> tuple[list[np.ndarray], list[list[np.ndarray]]]:
    scene = _scene(seed)
    n = len(CUES)
    it = iter(range(len(shakes)))
    dark = [_capture(scene, [], shakes[next(it)], seed * 100 + k) for k in range(frames)]
    coded = [
        [_capture(scene, lit_in_frame(n, b), shakes[i := next(it)], seed * 100 + 50 + i) for _ in range(frames)]
        for b in range(frames_needed(n))
    ]
    return dark, coded


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 1000), sigma=st.floats(0.3, 1.0))
@example(seed=691, sigma=1.0)
def test_registered_cues_sit_in_the_mean_pose_of_all_the_captures(seed: int, sigma: float) -> None:
    frames = 4
    n_caps = frames * (1 + frames_needed(len(CUES)))
    shakes = np.random.default_rng(seed).normal(0, sigma, (n_caps, 2))
    dark, coded = _pose(shakes, frames, seed)
    want = CUES + shakes.mean(axis=0)  # the mean pose of the pose's 16 captures
    reg, info = decode_pose(dark, coded, len(CUES))
    plain, _ = decode_pose(dark, coded, len(CUES), register=False)
    assert info["registered"], info
    seen = np.isfinite(plain).all(axis=1)
    # The registration never loses a cue the plain means identify, and identifies all but one at the most (at a
    # pixel of shake and more a blurred blob can be missed; identities are `decode_cues`' business). The plain
    # means may lose more: seed 691 at sigma 1.0 (1.56 px rms) identifies 3 of 6 plain, all 6 registered.
    assert np.isfinite(reg[seen]).all() and np.isfinite(reg).all(axis=1).sum() >= len(CUES) - 1
    assert seen.any()
    err_reg = np.linalg.norm(reg[seen] - want[seen], axis=1)
    err_plain = np.linalg.norm(plain[seen] - want[seen], axis=1)
    # What is left: the registration's noise, and the blob centre of a mean image whose captures spread by
    # sigma (the centre of a blurred blob is not quite the mean of the blobs' centres): it grows with the shake,
    # faster than linearly (300 draws: worst 0.44 px at sigma 1.0, 0.22 at 0.8; 0.08 + 0.2 sigma failed seed 150).
    assert err_reg.max() < 0.08 + 0.45 * sigma**2, err_reg
    # Each plain cue carries the shake of only the captures its code is lit in: off the mean pose by about
    # sigma / 2 (4 of 16 captures) -- the registration takes most of that away.
    assert err_reg.mean() < 0.5 * err_plain.mean(), (err_reg, err_plain)


def test_the_shake_measured_is_the_shake_between_the_captures() -> None:
    shakes = np.zeros((16, 2))
    shakes[5:] = [0.8, -0.6]  # the camera moved after the fifth capture
    dark, coded = _pose(shakes, 4, 3)
    reg, info = decode_pose(dark, coded, len(CUES))
    np.testing.assert_allclose(reg, CUES + shakes.mean(axis=0), atol=0.1)
    assert info["shake_rms_px"] == pytest.approx(np.sqrt(((shakes - shakes.mean(0)) ** 2).sum(1).mean()), abs=0.05)


def test_a_featureless_scene_falls_back_to_the_plain_means() -> None:
    flat = np.full((H, W), 90.0, np.float32)
    yy, xx = np.mgrid[0:H, 0:W]

    def cap(lit: list[int]) -> np.ndarray:
        img = flat.copy()
        for k in lit:
            img = img + 230 * np.exp(-((xx - CUES[k, 0]) ** 2 + (yy - CUES[k, 1]) ** 2) / (2 * 1.6**2))
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    n = len(CUES)
    dark = [cap([]) for _ in range(2)]
    coded = [[cap(lit_in_frame(n, b)) for _ in range(2)] for b in range(frames_needed(n))]
    reg, info = decode_pose(dark, coded, n)
    plain, _ = decode_pose(dark, coded, n, register=False)
    assert not info["registered"] and "texture" in str(info["reason"])
    np.testing.assert_array_equal(reg, plain)
    np.testing.assert_allclose(plain, CUES, atol=0.1)


def test_no_cue_seen_is_not_registered_and_bad_input_is_named() -> None:
    scene = _scene(1)
    dark = [_capture(scene, [], np.zeros(2), k) for k in range(2)]
    coded = [[_capture(scene, [], np.zeros(2), 10 + k) for k in range(2)] for _ in range(3)]
    px, info = decode_pose(dark, coded, len(CUES))
    assert np.isnan(px).all() and info == {"registered": False, "reason": "no cue identified"}
    with pytest.raises(ValueError, match="at least one capture"):
        decode_pose([], coded, len(CUES))
    with pytest.raises(ValueError, match="at least one capture"):
        decode_pose(dark, [coded[0], [], coded[2]], len(CUES))


def test_cue_roi_is_clipped_to_the_image() -> None:
    assert cue_roi(np.array([[5.0, 10.0], [np.nan, np.nan], [50.0, 300.0]]), (320, 400), 20) == (0, 0, 71, 320)
    assert cue_roi(np.full((3, 2), np.nan), (320, 400)) is None


def test_blobs_found_pattern_by_pattern_give_the_same_cues() -> None:
    """`capture_cues` finds each pattern's blobs while the next one is captured: the decode from them is the decode
    from the frames, to the bit (registered and plain); a blob list per pattern is required."""
    shakes = np.random.default_rng(7).normal(0, 0.6, (16, 2))
    dark, coded = _pose(shakes, 4, 7)
    blobs = [pattern_blobs(mean_image(dark), b) for b in coded]
    for register in (True, False):
        want, info_want = decode_pose(dark, coded, len(CUES), register=register)
        got, info_got = decode_pose(dark, coded, len(CUES), register=register, blobs=blobs)
        assert np.isfinite(want).all(axis=1).sum() >= len(CUES) - 1
        np.testing.assert_array_equal(got, want)
        assert info_got == info_want
    with pytest.raises(ValueError, match="blobs for 2"):
        decode_pose(dark, coded, len(CUES), blobs=blobs[:2])
