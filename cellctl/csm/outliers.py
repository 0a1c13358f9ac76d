"""Gross-outlier rejection for cue samples: RANSAC over a full projective camera (DLT).

A cue that one camera cannot see can still leave a blob in its laser-on minus laser-off difference (a
highlight, a flicker edge), and that blob would pair the cue's nominal position with a wrong pixel. One such
sample among a hundred wrecks a least-squares fit of the view parameters. Near the sampled region every camera
is, to well below a pixel, a 3x4 projective map of the nominal cue positions (the kinematic errors are
millimetres), so samples that disagree with the best-supported projective map by more than a few pixels are
not the cue they claim to be.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MIN_POINTS = 6  # a DLT has 11 degrees of freedom: 6 correspondences give 12 equations


def _normalise(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Hartley normalisation: centroid to the origin, mean distance sqrt(dim)."""
    c = pts.mean(axis=0)
    d = np.linalg.norm(pts - c, axis=1).mean()
    s = np.sqrt(pts.shape[1]) / max(d, 1e-12)
    T = np.eye(pts.shape[1] + 1)
    T[:-1, :-1] *= s
    T[:-1, -1] = -s * c
    return (pts - c) * s, T


def fit_projection(xyz: FloatArray, xy: FloatArray) -> FloatArray:
    """The 3x4 projection P (x ~ P [X; 1]) that best fits the correspondences (normalised DLT).

    Raises:
        ValueError: fewer than 6 correspondences.
    """
    if len(xyz) < MIN_POINTS:
        raise ValueError(f"a DLT needs at least {MIN_POINTS} correspondences, got {len(xyz)}")
    X, TX = _normalise(np.asarray(xyz, dtype=float))
    x, Tx = _normalise(np.asarray(xy, dtype=float))
    n = len(X)
    Xh = np.hstack([X, np.ones((n, 1))])
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -x[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -x[:, 1:2] * Xh
    P = np.linalg.svd(A)[2][-1].reshape(3, 4)
    return np.linalg.inv(Tx) @ P @ TX


def reprojection_px(P: FloatArray, xyz: FloatArray, xy: FloatArray) -> FloatArray:
    """Pixel distance of each observation from its projection."""
    h = np.hstack([xyz, np.ones((len(xyz), 1))]) @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = h[:, :2] / h[:, 2:3]
    err = np.linalg.norm(proj - xy, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def consistent_samples(
    xyz: FloatArray,
    xy: FloatArray,
    *,
    threshold_px: float = 4.0,
    iterations: int = 300,
    seed: int = 0,
) -> BoolArray:
    """Which samples agree with the best-supported projective camera (True = keep).

    Args:
        xyz: nominal cue positions (N, 3), m.
        xy: observed pixels (N, 2).
        threshold_px: a sample farther than this from the consensus camera's projection is an outlier.
        iterations: RANSAC rounds of 6 random samples.
        seed: RNG seed (the result is deterministic for given inputs).

    Returns:
        A boolean mask (N,); all True when there are too few samples to judge.
    """
    xyz = np.asarray(xyz, dtype=float)
    xy = np.asarray(xy, dtype=float)
    n = len(xyz)
    if n < MIN_POINTS + 2:
        return np.ones(n, dtype=bool)
    rng = np.random.default_rng(seed)
    best = np.ones(n, dtype=bool)
    best_count = -1
    for _ in range(iterations):
        idx = rng.choice(n, MIN_POINTS, replace=False)
        try:
            P = fit_projection(xyz[idx], xy[idx])
        except (ValueError, np.linalg.LinAlgError):
            continue
        inl = reprojection_px(P, xyz, xy) < threshold_px
        count = int(inl.sum())
        if count > best_count:
            best, best_count = inl, count
            if count == n:
                break
    if best_count >= MIN_POINTS:
        # Refit on the consensus set: the final verdict comes from all inliers, not from six of them.
        P = fit_projection(xyz[best], xy[best])
        best = reprojection_px(P, xyz, xy) < threshold_px
    return best
