"""`shake.register`'s ref_cache: the reference's crops and coarse levels made once per region give the same
registrations as made per frame (the laser scan registers every shot's frame against one dark frame)."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from cellctl.vision.shake import frame_shift, register

H, W = 160, 200


def _scene(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 2.0)
    return (img - img.min()) / (img.max() - img.min()) * 160 + 40


def _shaken(scene: np.ndarray, u: tuple[float, float], seed: int) -> np.ndarray:
    img = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(scene), (u[1], u[0]))).real
    rng = np.random.default_rng(seed)
    return np.clip(np.round(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    shakes=st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)), min_size=2, max_size=5),
)
def test_a_cached_reference_registers_every_frame_as_a_fresh_one(seed: int, shakes: list) -> None:
    scene = _scene(seed % 1000)
    ref = _shaken(scene, (0.0, 0.0), seed)
    regions = [(20, 20, 150, 120), (40, 30, 190, 150)]
    cache: dict = {}
    for k, u in enumerate(shakes):
        frame = _shaken(scene, u, seed + k + 1)
        for roi in regions:
            want = register(frame, ref, roi=roi)
            got = register(frame, ref, roi=roi, ref_cache=cache)
            assert got == want  # shift, gain and offset: the same floats
            assert frame_shift(frame, ref, roi=roi, ref_cache=cache) == want.shift_px
    # One float crop and one coarse level per region, whatever the number of frames.
    assert len(cache) == 2 * len(regions)
