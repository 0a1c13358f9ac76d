"""Binary-coded cue lighting: identities recovered, ambiguity and stray blobs dropped, never mislabelled."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.vision.cues import decode_cues, frames_needed, lit_in_frame


def coded_detections(px: np.ndarray, visible: np.ndarray, rng: np.random.Generator, noise: float = 0.3) -> list:
    n = len(px)
    out = []
    for b in range(frames_needed(n)):
        lit = [k for k in lit_in_frame(n, b) if visible[k]]
        pts = px[lit] + rng.normal(0, noise, (len(lit), 2))
        out.append(pts[rng.permutation(len(pts))])
    return out


def test_frames_needed() -> None:
    assert [frames_needed(n) for n in (1, 2, 3, 4, 6, 7, 8)] == [1, 2, 2, 3, 3, 3, 4]
    with pytest.raises(ValueError):
        frames_needed(0)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 7), st.integers(0, 2**31 - 1))
def test_every_visible_cue_is_identified(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    px = rng.uniform(0, 1000, (n, 2))
    # keep cues apart: decoding needs them more than the tolerance apart
    if n > 1:
        d = np.linalg.norm(px[:, None] - px[None], axis=2) + np.eye(n) * 1e9
        if d.min() < 10:
            return
    visible = rng.random(n) > 0.3
    out = decode_cues(coded_detections(px, visible, rng), n)
    for k in range(n):
        if visible[k]:
            assert np.linalg.norm(out[k] - px[k]) < 2.0  # identity, not accuracy: noise is 0.3 px per frame
        else:
            assert np.isnan(out[k]).all()


def test_a_stray_blob_never_takes_a_cues_identity() -> None:
    rng = np.random.default_rng(1)
    px = np.array([[100.0, 100], [300, 100], [500, 100], [100, 300], [300, 300], [500, 300]])
    dets = coded_detections(px, np.ones(6, bool), rng)
    dets[0] = np.vstack([dets[0], [[700.0, 700.0]]])  # a highlight in frame 0 only: code 1 = cue 0
    out = decode_cues(dets, 6)
    assert np.isnan(out[0]).all()  # cue 0's code is now claimed twice: dropped, not guessed
    assert np.allclose(out[1:], px[1:], atol=1.0)


def test_frame_count_is_checked() -> None:
    with pytest.raises(ValueError, match="need 3 coded frames"):
        decode_cues([np.zeros((0, 2))], 6)
