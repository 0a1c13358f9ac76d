"""Cue pixels of one sampling pose from its captures, in the mean camera pose of all of them.

At a sampling pose each camera takes `cue_frames` captures of the dark pattern and of each binary-coded LED
pattern (`cellctl.vision.cues`). The cameras shake from capture to capture (0.4-1 px on the twin): a cue's blob
in the mean image of a pattern's captures sits at the mean of those captures' shakes, so without correction
each cue carries the shake of the few captures its code is lit in (4 to 12 of 16), and the CSM models fitted to
such samples carry it as residual (0.4-0.5 px on the default scenario, most of the models' error; on
`bench/csm_accuracy.py` 0.02 degrees of shake per frame took the CSM from 0.39 / 0.68 mm to 1.59 / 3.16 mm).
Each capture's shift against the pose's first capture is measured in the region around the cues (the tool stands
still during the pose, so only the LEDs differ between captures: the registration's robust gate leaves them
out), and every pattern's blobs are moved into the mean pose of all the pose's captures, the same convention
as the laser scan's spots (`cellctl.vision.shake`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.vision.cues import decode_cues
from cellctl.vision.laser import detect_spots
from cellctl.vision.shake import frame_shift, to_mean_pose

FloatArray = NDArray[np.float64]

# Around the cues found in the mean images: the tool and the scene behind it, enough texture to register (the
# cues span 0.18 m x 0.12 m on the tool, 60-120 px in the cell's cameras), small enough that the camera's roll
# leaves one shift for the whole region.
ROI_MARGIN_PX = 96


def mean_image(images: Sequence[NDArray[np.uint8]]) -> NDArray[np.uint8]:
    """The mean of frames of one camera at one pose: a cue's blob lands at its mean position over the frames'
    camera shake, and the sensor noise drops by the square root of their number."""
    if len(images) == 1:
        return images[0]
    acc = np.zeros(images[0].shape, dtype=np.float32)
    for im in images:
        acc += im
    return np.rint(acc / len(images)).astype(np.uint8)


def cue_roi(
    pixels: FloatArray, shape: tuple[int, ...], margin_px: int = ROI_MARGIN_PX
) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) around the finite cue pixels (N, 2), clipped to an image of `shape`; None without any."""
    p = np.asarray(pixels, dtype=float).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return None
    h, w = int(shape[0]), int(shape[1])
    x0, y0 = np.floor(p.min(axis=0)).astype(int) - margin_px
    x1, y1 = np.ceil(p.max(axis=0)).astype(int) + margin_px + 1
    return max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)


def pattern_blobs(dark_mean: NDArray[np.uint8], captures: Sequence[NDArray[np.uint8]]) -> FloatArray:
    """The blobs of one coded pattern (N, 2): the mean image of its captures differenced against the dark
    pattern's mean image (`mean_image`). `decode_pose` takes them as they are, so a caller may find each
    pattern's while the next one is being captured."""
    return detect_spots(mean_image(captures), dark_mean)


def decode_pose(
    dark: Sequence[NDArray[np.uint8]],
    coded: Sequence[Sequence[NDArray[np.uint8]]],
    n_cues: int,
    *,
    register: bool = True,
    margin_px: int = ROI_MARGIN_PX,
    blobs: Sequence[FloatArray] | None = None,
) -> tuple[FloatArray, dict[str, object]]:
    """Pixel of every cue (NaN where not identified) from one camera's captures at a pose, and how it was got.

    Args:
        dark: the dark pattern's captures (at least one).
        coded: per coded pattern (`cues.frames_needed(n_cues)` of them), its captures.
        n_cues: cues on the tool.
        register: move the blobs into the mean pose of all the captures (see the module); False: the blobs of
            each pattern's mean image as they are.
        margin_px: the registration region's margin around the cues.
        blobs: per coded pattern, its `pattern_blobs` against the mean of `dark`, when the caller found them
            already (the same answer); None: found here.

    Returns:
        ((n_cues, 2) pixels, info): info["registered"] is False when the shifts could not be measured (too little
        texture around the tool, a shift beyond the registration's reach): the pixels are then the plain
        means', as without `register`, and info["reason"] says why.

    Raises:
        ValueError: no dark capture, or a coded pattern without captures.
    """
    if len(dark) == 0 or any(len(b) == 0 for b in coded):
        raise ValueError("every pattern needs at least one capture")
    if blobs is None:
        dark_mean = mean_image(dark)
        blobs = [pattern_blobs(dark_mean, b) for b in coded]
    elif len(blobs) != len(coded):
        raise ValueError(f"{len(coded)} coded patterns but blobs for {len(blobs)}")
    plain = decode_cues(blobs, n_cues)
    info: dict[str, object] = {"registered": False}
    if not register:
        return plain, info
    roi = cue_roi(plain, dark[0].shape, margin_px)
    if roi is None:
        info["reason"] = "no cue identified"
        return plain, info
    ref = dark[0]
    # Every capture is registered against the same reference over the same region: its float crop and coarse
    # level are made once (`shake.register`'s ref_cache: the same arrays, so the same shifts).
    ref_cache: dict[Any, Any] = {}

    def shift(f: NDArray[np.uint8]) -> FloatArray:
        return np.asarray(frame_shift(f, ref, roi=roi, ref_cache=ref_cache))

    try:
        # u = shake_ref - shake_capture (`shake.frame_shift`): a scene point at x in the capture is at x + u in ref.
        u_dark = [np.zeros(2)] + [shift(f) for f in dark[1:]]
        u_coded = [[shift(f) for f in b] for b in coded]
    except ValueError as exc:
        info["reason"] = str(exc)
        return plain, info
    every = np.vstack(u_dark + [u for b in u_coded for u in b])
    ref_to_mean = every.mean(axis=0)  # the reference's shake about the mean of all the captures
    # A pattern's blob is at the mean of its captures' positions, so their mean shift takes it to the reference.
    moved = [
        to_mean_pose(bl, tuple(np.mean(u, axis=0)), tuple(ref_to_mean)) for bl, u in zip(blobs, u_coded, strict=True)
    ]
    info.update(
        {
            "registered": True,
            "roi": roi,
            "shake_rms_px": float(np.sqrt(((every - every.mean(axis=0)) ** 2).sum(axis=1).mean())),
        }
    )
    return decode_cues(moved, n_cues), info
