"""A `scan_spots` decision re-runs with the two boxes states/laser_scan.py used: the spots searched in one (the
shot's beams), the frame's shake measured over another (the shot's cube); older recordings have one box for both."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cellctl.recording import topics as tp
from cellctl.recording.checks import REGISTRY, plain, resolve, scan_spots_inputs
from cellctl.vision.laser import SpotParams, detect_spots

shake = pytest.importorskip("cellctl.vision.shake")

SHAPE = (240, 320)
SEARCH = (100, 80, 220, 170)  # where the spots are
WIDE = (20, 20, 300, 220)  # the textured scene around them


def _frames(rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray]:
    """Three dark frames and a laser-on frame: printed texture, the on frame shifted by (0.6, -0.4) px (camera
    shake) with four spots inside SEARCH."""
    h, w = SHAPE
    yy, xx = np.mgrid[0:h, 0:w].astype(float)

    def scene(dx: float, dy: float) -> np.ndarray:
        x, y = xx - dx, yy - dy
        return 80 + 30 * np.sin(x / 7.0) * np.cos(y / 11.0) + 15 * np.sin((x + 2 * y) / 5.0)

    darks = [np.clip(scene(0, 0) + rng.normal(0, 1.5, SHAPE), 0, 255).astype(np.uint8) for _ in range(3)]
    blob = np.zeros(SHAPE)
    for x0, y0 in ((130.3, 100.6), (170.8, 110.2), (140.1, 150.4), (200.5, 140.9)):
        blob += 150 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.6**2))
    on = np.clip(scene(0.6, -0.4) + blob + rng.normal(0, 1.5, SHAPE), 0, 255).astype(np.uint8)
    return darks, on


def _decision(shake_roi: Any) -> tuple[dict[str, Any], dict[Any, np.ndarray], list[np.ndarray], np.ndarray]:
    darks, on = _frames(np.random.default_rng(3))
    frames = {(tp.camera_image("cam0"), "t", 1000 + k): d for k, d in enumerate(darks)}
    frames[(tp.camera_image("cam0"), "t", 2000)] = on
    inputs = scan_spots_inputs(
        {"cam0": [1000, 1001, 1002]},
        {"cam0": WIDE},
        [{"cam0": 2000}],
        [{"cam0": SEARCH}],
        params=SpotParams(),
        shake=True,
        shots_shake_roi=None if shake_roi is None else [{"cam0": shake_roi}],
    )
    return inputs, frames, darks, on


def _daemon_spots(darks: list[np.ndarray], on: np.ndarray, shake_roi: Any) -> np.ndarray:
    """What laser_scan's detect finds: spots in SEARCH, moved into the mean pose by the shift over shake_roi."""
    xy = detect_spots(on, darks[0], roi=SEARCH)
    u = shake.frame_shift(on, darks[0], roi=shake_roi)
    return np.asarray(shake.to_mean_pose(xy, u, shake.mean_pose_shift(darks, roi=WIDE)))


def test_the_frames_shake_is_measured_over_the_recorded_shake_box() -> None:
    inputs, frames, darks, on = _decision(WIDE)
    assert inputs["shots"][0]["cameras"]["cam0"]["shake_roi"] == WIDE
    got = np.asarray(plain(REGISTRY["scan_spots"].fn(resolve(inputs, frames)))["shots"][0]["cam0"])
    wide, narrow = _daemon_spots(darks, on, WIDE), _daemon_spots(darks, on, SEARCH)
    assert len(got) == 4
    np.testing.assert_allclose(got, wide, rtol=0, atol=1e-12)
    # The two boxes give different shifts here, so the re-run above did use the recorded shake box.
    assert np.max(np.abs(wide - narrow)) > 1e-6


def test_a_recording_without_a_shake_box_measures_the_shake_over_the_search_box() -> None:
    inputs, frames, darks, on = _decision(None)
    assert "shake_roi" not in inputs["shots"][0]["cameras"]["cam0"]
    got = np.asarray(plain(REGISTRY["scan_spots"].fn(resolve(inputs, frames)))["shots"][0]["cam0"])
    np.testing.assert_allclose(got, _daemon_spots(darks, on, SEARCH), rtol=0, atol=1e-12)


def test_no_shake_box_means_the_spots_keep_the_frames_shake() -> None:
    """The cube's box missed the image: the state does not move the spots, nor does the re-run."""
    inputs, frames, darks, on = _decision(None)
    inputs["shots"][0]["cameras"]["cam0"]["shake_roi"] = None
    got = np.asarray(plain(REGISTRY["scan_spots"].fn(resolve(inputs, frames)))["shots"][0]["cam0"])
    np.testing.assert_allclose(got, detect_spots(on, darks[0], roi=SEARCH), rtol=0, atol=0)
