"""The mean of a camera's frames at one pose (cue sampling averages the cameras' shake and noise)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cellctl.vision.cue_frames import mean_image

frames = st.lists(arrays(np.uint8, (6, 7)), min_size=1, max_size=5)


@given(frames)
def test_the_mean_lies_between_the_frames_and_rounds_to_the_nearest_level(images: list[np.ndarray]) -> None:
    m = mean_image(images)
    stack = np.stack(images).astype(float)
    assert m.dtype == np.uint8 and m.shape == images[0].shape
    assert (m >= stack.min(axis=0)).all() and (m <= stack.max(axis=0)).all()
    assert np.abs(m - stack.mean(axis=0)).max() <= 0.5 + 1e-6


def test_a_blob_seen_at_two_positions_is_averaged_to_between_them() -> None:
    a = np.zeros((9, 9), np.uint8)
    b = np.zeros((9, 9), np.uint8)
    a[4, 3] = b[4, 5] = 200
    m = mean_image([a, b]).astype(float)
    cx = (m.sum(axis=0) * np.arange(9)).sum() / m.sum()
    assert cx == 4.0
