"""Tool cues by binary-coded lighting: which blob is which cue, from a few frames instead of one per cue.

Cue k (0-based) is lit in frame b when bit b of its code k + 1 is set, so with B frames up to 2**B - 1 cues
are told apart (6 cues: 3 frames, plus one dark frame to difference against, instead of 6 + 1). A blob is
identified by the set of frames it shows up in; blobs seen in a pattern no cue has (a highlight that flickered
into one frame) or two blobs claiming one code are dropped rather than guessed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def frames_needed(n_cues: int) -> int:
    """Lit frames needed for `n_cues` distinct non-zero codes."""
    if n_cues < 1:
        raise ValueError(f"need at least one cue, got {n_cues}")
    return max(1, math.ceil(math.log2(n_cues + 1)))


def lit_in_frame(n_cues: int, frame: int) -> list[int]:
    """The cue indices lit in coded frame `frame`."""
    return [k for k in range(n_cues) if (k + 1) >> frame & 1]


def decode_cues(detections: Sequence[FloatArray], n_cues: int, tol_px: float = 2.5) -> FloatArray:
    """Pixel of every cue from the blobs detected in each coded frame (NaN where a cue was not identified).

    Args:
        detections: per coded frame b (len = frames_needed(n_cues)), the blob centres (N_b, 2) of the frame's
            difference against the dark frame.
        n_cues: number of cues.
        tol_px: blobs of different frames closer than this are the same cue (the tool stands still; the
            cameras jitter by a fraction of a pixel).

    Returns:
        (n_cues, 2) pixel per cue, the mean over the frames it was seen in; NaN rows for cues not identified.
    """
    n_frames = frames_needed(n_cues)
    if len(detections) != n_frames:
        raise ValueError(f"{n_cues} cues need {n_frames} coded frames, got {len(detections)}")
    # Greedy clustering of every blob of every frame into tracks.
    tracks: list[tuple[list[FloatArray], int]] = []  # (positions, code bits)
    for b, pts in enumerate(detections):
        arr = np.asarray(pts, dtype=float).reshape(-1, 2)
        for p in arr:
            best, best_d = None, tol_px
            for i, (pos, bits) in enumerate(tracks):
                if bits >> b & 1:
                    continue  # that track already has a blob in this frame
                d = float(np.linalg.norm(np.mean(pos, axis=0) - p))
                if d < best_d:
                    best, best_d = i, d
            if best is None:
                tracks.append(([p], 1 << b))
            else:
                pos, bits = tracks[best]
                pos.append(p)
                tracks[best] = (pos, bits | 1 << b)
    out = np.full((n_cues, 2), np.nan)
    claims: dict[int, list[FloatArray]] = {}
    for pos, bits in tracks:
        k = bits - 1
        if 0 <= k < n_cues:
            claims.setdefault(k, []).append(np.mean(pos, axis=0))
    for k, found in claims.items():
        if len(found) == 1:  # two blobs with one code: neither can be trusted
            out[k] = found[0]
    return out
