"""The compiled shake registration against its numpy reference, and its Lanczos resampling against cv2's."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from cellctl.vision.laser import _k_median
from cellctl.vision.shake import _resample_kernel, _resample_numpy, frame_shift, mean_pose_shift, register

H, W = 120, 160


def _scene(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 160 + 40
    img[30:60, 50:90] *= 0.6
    return cv2.GaussianBlur(img, (0, 0), 0.8).astype(np.float32)


def _shaken(scene: np.ndarray, shake: tuple[float, float], noise: float, seed: int, gain: float) -> np.ndarray:
    img = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(scene), (shake[1], shake[0]))).real
    rng = np.random.default_rng(seed)
    return np.clip(np.round(gain * img + rng.normal(0, noise, img.shape)), 0, 255).astype(np.uint8)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    ux=st.floats(-7.5, 7.5),
    uy=st.floats(-7.5, 7.5),
    stride=st.integers(1, 10),  # above 8 the lattice rows' windows leave source rows out
)
def test_compiled_resampling_is_the_reference_bit_for_bit(seed: int, ux: float, uy: float, stride: int) -> None:
    rng = np.random.default_rng(seed)
    img = (rng.random((40, 50)) * 255).astype(np.float32)
    # A lattice from the crop's edge inward: the taps reach past the border (replicated) for large shifts.
    c0, r0 = int(rng.integers(0, 6)), int(rng.integers(0, 6))
    nx, ny = (50 - c0) // stride, (40 - r0) // stride
    out = np.empty(nx * ny)
    _resample_kernel(img, c0, r0, stride, nx, ny, ux, uy, out)
    cols, rows = c0 + stride * np.arange(nx), r0 + stride * np.arange(ny)
    np.testing.assert_array_equal(out, _resample_numpy(img, cols, rows, np.array([ux, uy])).ravel())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), kx=st.integers(-100, 100), ky=st.integers(-100, 100))
def test_resampling_is_opencvs_lanczos4_at_its_phase_steps(seed: int, kx: int, ky: int) -> None:
    # On OpenCV's 1/32 px phase grid the exact-phase window is cv2.remap's INTER_LANCZOS4 (float32 there).
    rng = np.random.default_rng(seed)
    img = (rng.random((40, 50)) * 255).astype(np.float32)
    u = np.array([kx / 32, ky / 32])
    cols, rows = np.arange(50), np.arange(40)
    mx, my = np.meshgrid(cols + u[0], rows + u[1])
    want = cv2.remap(
        img, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REPLICATE
    )
    np.testing.assert_allclose(_resample_numpy(img, cols, rows, u), want, rtol=0, atol=2e-3)


def test_a_shift_between_phase_steps_is_a_fixed_point() -> None:
    # The iteration converges (it stops moving) instead of following its start: two starts 0.01 px apart end at
    # the same shift (with cv2.remap's 1/32 px phases the answer moved with the start).
    scene = _scene(2)
    ref = _shaken(scene, (0.0, 0.0), 1.0, 3, 1.0)
    frame = _shaken(scene, (0.4131, -0.2717), 1.0, 4, 1.03)
    a = register(frame, ref, start_px=(-0.40, 0.26), tol_px=1e-6, iterations=30)
    b = register(frame, ref, start_px=(-0.41, 0.27), tol_px=1e-6, iterations=30)
    assert a.shift_px == pytest.approx(b.shift_px, abs=1e-5)
    assert a.shift_px == pytest.approx((-0.4131, 0.2717), abs=0.02)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 1000),
    jx=st.floats(-3.0, 3.0),
    jy=st.floats(-3.0, 3.0),
    gain=st.floats(0.8, 1.2),
    spots=st.integers(0, 20),
    highlight=st.booleans(),
    roi=st.one_of(
        st.none(), st.tuples(st.integers(0, 40), st.integers(0, 30), st.integers(90, 170), st.integers(70, 130))
    ),
    stride=st.integers(2, 4),
)
def test_compiled_shift_is_the_reference_shift(
    seed: int,
    jx: float,
    jy: float,
    gain: float,
    spots: int,
    highlight: bool,
    roi: tuple[int, int, int, int] | None,
    stride: int,
) -> None:
    scene = _scene(seed % 7)
    ref = _shaken(scene, (0.0, 0.0), 2.0, seed, 1.0)
    frame = _shaken(scene, (jx, jy), 2.0, seed + 1, gain).astype(np.float32)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    for cx, cy in rng.uniform([10, 10], [W - 10, H - 10], (spots, 2)):  # laser spots, saturated cores
        frame += 255 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 1.5**2))
    if highlight:
        frame[40:50, 100:115] = 255
    f8 = np.clip(frame, 0, 255).astype(np.uint8)
    want: tuple[float, float] | str
    try:
        want = frame_shift(f8, ref, roi=roi, stride=stride, compiled=False)
    except ValueError as e:
        want = str(e)
    try:
        got: tuple[float, float] | str = frame_shift(f8, ref, roi=roi, stride=stride)
    except ValueError as e:
        got = str(e)
    if isinstance(want, str) or isinstance(got, str):
        assert got == want
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_untextured_region_raises_in_both() -> None:
    flat = np.full((H, W), 120, np.uint8)
    for compiled in (False, True):
        with pytest.raises(ValueError, match=r"texture|usable"):
            frame_shift(flat, flat, compiled=compiled)


def test_mean_pose_compiled_and_reference() -> None:
    scene = _scene(3)
    darks = [_shaken(scene, tuple(j), 1.5, 10 + k, 1.0) for k, j in enumerate([[0.6, -0.4], [-0.2, 0.3], [0.1, 0.5]])]
    np.testing.assert_allclose(mean_pose_shift(darks), mean_pose_shift(darks, compiled=False), rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 100), min_size=1, max_size=200), st.booleans())
def test_kernel_median_is_numpys(v: list[float], ties: bool) -> None:
    a = np.asarray(v)
    if ties:
        a = np.round(a / 10)
    assert _k_median(a.copy(), a.size) == float(np.median(a))


def test_frames_other_than_mono8_take_the_reference_path() -> None:
    scene = _scene(5)
    ref = _shaken(scene, (0.0, 0.0), 1.5, 1, 1.0)
    frame = _shaken(scene, (0.7, -0.3), 1.5, 2, 1.05)
    got = frame_shift(frame.astype(np.float32), ref.astype(np.float32))
    np.testing.assert_allclose(got, frame_shift(frame, ref), rtol=0, atol=1e-9)


def test_an_iteration_stopped_by_its_round_limit_says_so_in_both_and_still_answers() -> None:
    from cellctl.vision.shake import _gauss_newton_kernel, _gauss_newton_numpy

    scene = _scene(4)
    ref = _shaken(scene, (0.0, 0.0), 1.5, 1, 1.0)
    frame = _shaken(scene, (1.3, -0.6), 1.5, 2, 1.02)
    m = 10
    x0, y0, x1, y1 = m, m, W - m, H - m
    rc = ref[y0 - m : y1 + m, x0 - m : x1 + m].astype(np.float32)
    box = (x0, y0, x1, y1, x0 - m, y0 - m)
    for rounds, want in ((1, 4), (30, 0)):  # 4: still moving after the last round; 0: converged
        a = _gauss_newton_kernel(frame, rc, np.array(box, np.int64), 3, np.zeros(2), rounds, 8.0, 1e-4)
        b = _gauss_newton_numpy(frame, rc, box, 3, np.zeros(2), rounds, 8.0, 1e-4)
        assert a[0] == b[0] == want
        np.testing.assert_allclose(a[1:3], b[1:3], rtol=0, atol=1e-9)
    # register takes a round-limited estimate as it got (after trying the other start), as before the status.
    u = register(frame, ref, iterations=2, tol_px=1e-6).shift_px
    assert u == pytest.approx((-1.3, 0.6), abs=0.1)
