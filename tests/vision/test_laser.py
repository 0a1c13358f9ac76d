"""Spot detection on synthetic frames with known centres: sub-pixel error, false positives, misses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from vision_synth import make_scene, match_points, render_spots

from cellctl.faults import FrameInvalid
from cellctl.vision.laser import MASK_FIG7, SpotParams, detect_spot, detect_spots, detect_spots_scored


def _visible(scene_off: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Spots whose neighbourhood is not saturated in the laser-off frame (nothing is visible on a highlight)."""
    keep = []
    for x, y in xy:
        xi, yi = round(float(x)), round(float(y))
        keep.append(scene_off[max(0, yi - 6) : yi + 7, max(0, xi - 6) : xi + 7].max() < 250)
    return np.asarray(keep, bool)


def test_mask_is_fig7() -> None:
    assert MASK_FIG7.shape == (7, 7)
    assert MASK_FIG7.sum() == 100
    assert MASK_FIG7[3, 3] == 8
    np.testing.assert_array_equal(MASK_FIG7, MASK_FIG7.T)
    np.testing.assert_array_equal(MASK_FIG7, MASK_FIG7[::-1, ::-1])


@pytest.mark.parametrize("seed", range(4))
def test_grid_spots_under_noise_flicker_texture_shake(seed: int) -> None:
    sc = make_scene(seed, flicker=0.12, shake_px=0.5, texture="printed", highlights=3, stray=3)
    vis = _visible(sc.off, sc.spots_xy)
    found = detect_spots(sc.on, sc.off)
    errs, fp, _ = match_points(found, sc.spots_xy, gate=3.0)
    _, _, miss = match_points(found, sc.spots_xy[vis], gate=3.0)
    assert fp == 0, f"{fp} false positives"
    assert miss == 0, f"{miss} visible spots missed"
    assert np.median(errs) < 0.1
    assert np.max(errs) < 0.6


def test_stray_reflections_get_low_confidence() -> None:
    sc = make_scene(7, stray=6, texture="kraft")
    xy, conf = detect_spots_scored(sc.on, sc.off)
    d_stray = np.linalg.norm(xy[:, None, :] - sc.stray_xy[None, :, :], axis=2).min(axis=1)
    d_true = np.linalg.norm(xy[:, None, :] - sc.spots_xy[None, :, :], axis=2).min(axis=1)
    stray = (d_stray < 25) & (d_true > 3)
    assert stray.any(), "the strays should at least be candidates"
    assert conf[stray].max() < SpotParams().min_confidence
    assert conf[d_true < 1].min() >= SpotParams().min_confidence


@settings(max_examples=25, deadline=None)
@given(
    x=st.floats(10, 90),
    y=st.floats(10, 70),
    amp=st.floats(40, 600),
    sigma=st.floats(0.9, 2.5),
    gain=st.floats(0.85, 1.15),
)
def test_single_spot_subpixel(x: float, y: float, amp: float, sigma: float, gain: float) -> None:
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:80, 0:100]
    bg = 90 + 40 * np.sin(xx / 17.0) * np.cos(yy / 23.0) + rng.normal(0, 3, (80, 100))
    off = np.clip(np.rint(bg + rng.normal(0, 2, bg.shape)), 0, 255).astype(np.uint8)
    spot = render_spots(bg.shape, np.array([[x, y]]), np.array([amp]), sigma)
    on = np.clip(np.rint(gain * bg + spot + rng.normal(0, 2, bg.shape)), 0, 255).astype(np.uint8)
    got = detect_spot(on, off)
    assert got is not None
    # Saturated, flat-topped spots are allowed a little more.
    tol = 0.25 if amp / (2 * np.pi * sigma**2) * 2 * np.pi * sigma**2 < 200 else 0.4
    assert np.hypot(got[0] - x, got[1] - y) < tol


def test_no_spot_returns_none() -> None:
    sc = make_scene(3, n_spots=0, flicker=0.1, shake_px=0.4)
    assert detect_spot(sc.on, sc.off) is None
    assert detect_spots(sc.on, sc.off).shape == (0, 2)


def test_roi_keeps_full_frame_coordinates() -> None:
    sc = make_scene(5, texture="kraft")
    full = detect_spots(sc.on, sc.off)
    cx, cy = sc.spots_xy.mean(axis=0)
    roi = (int(cx - 200), int(cy - 200), int(cx + 200), int(cy + 200))
    part = detect_spots(sc.on, sc.off, roi=roi)
    assert part.shape[0] > 10
    _, fp, _ = match_points(part, full, gate=0.05)
    assert fp == 0


@pytest.mark.parametrize(
    ("on", "off"),
    [
        (np.zeros((100, 100), np.uint16), np.zeros((100, 100), np.uint8)),
        (np.zeros((100, 100), np.uint8), np.zeros((100, 90), np.uint8)),
        (np.zeros((100, 100, 3), np.uint8), np.zeros((100, 100, 3), np.uint8)),
        (np.zeros((5, 5), np.uint8), np.zeros((5, 5), np.uint8)),
        ([[0]], np.zeros((100, 100), np.uint8)),
    ],
)
def test_bad_frames_raise(on: object, off: object) -> None:
    with pytest.raises(FrameInvalid):
        detect_spots(on, off)  # type: ignore[arg-type]
    with pytest.raises(ValueError):  # FrameInvalid is a ValueError too
        detect_spot(on, off)  # type: ignore[arg-type]


def _greedy_reference(px: np.ndarray, py: np.ndarray, sep: int, max_keep: int) -> list[int]:
    """The plain sequential rule: keep a point unless a kept (stronger, earlier) point is closer than sep."""
    kept: list[int] = []
    for i in range(px.size):
        if len(kept) >= max_keep:
            break
        if all((px[i] - px[j]) ** 2 + (py[i] - py[j]) ** 2 >= sep * sep for j in kept):
            kept.append(i)
    return kept


@settings(max_examples=40, deadline=None)
@given(
    pts=st.lists(st.tuples(st.integers(0, 60), st.integers(0, 60)), min_size=0, max_size=300),
    sep=st.integers(1, 9),
    max_keep=st.integers(1, 400),
)
def test_one_peak_per_separation_matches_the_sequential_rule(
    pts: list[tuple[int, int]], sep: int, max_keep: int
) -> None:
    from cellctl.vision.laser import _one_per_separation

    p = np.asarray(pts, dtype=np.int64).reshape(-1, 2)
    got = _one_per_separation(p[:, 0], p[:, 1], sep, max_keep).tolist()
    assert got == _greedy_reference(p[:, 0], p[:, 1], sep, max_keep)


def test_roi_of_the_whole_frame_is_no_roi() -> None:
    sc = make_scene(1, flicker=0.1, shake_px=0.3, texture="printed", highlights=2, stray=2)
    xy_all, c_all = detect_spots_scored(sc.on, sc.off)
    xy_roi, c_roi = detect_spots_scored(sc.on, sc.off, roi=(0, 0, sc.on.shape[1], sc.on.shape[0]))
    np.testing.assert_array_equal(xy_roi, xy_all)
    np.testing.assert_array_equal(c_roi, c_all)


@pytest.mark.parametrize("seed", range(3))
def test_spots_on_the_roi_edge_are_whole_or_absent(seed: int) -> None:
    # A roi whose edges run through spots: a spot is reported (with its true centre, not one cut by the edge)
    # when its peak is inside, never with a centroid pulled toward the edge.
    sc = make_scene(seed, flicker=0.1, shake_px=0.3, texture="printed", highlights=0, stray=0)
    inner = sc.spots_xy[(sc.spots_xy[:, 0] > 200) & (sc.spots_xy[:, 1] > 200)]
    left, top = inner[np.argmin(inner[:, 0])], inner[np.argmin(inner[:, 1])]
    roi = (round(float(left[0])), round(float(top[1])), sc.on.shape[1] - 100, sc.on.shape[0] - 100)
    found = detect_spots(sc.on, sc.off, roi=roi)
    errs, fp, _ = match_points(found, sc.spots_xy, gate=3.0)
    assert fp == 0
    assert max(errs) < 0.3, f"a spot on the roi edge was reported {max(errs):.2f} px off"
    # The spots the edges run through have their centres within half a pixel of it: whole or absent.
    for s in (left, top):
        d = np.linalg.norm(found - s, axis=1)
        assert d.size == 0 or d.min() > 3.0 or d.min() < 0.3
