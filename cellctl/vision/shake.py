"""Camera shake between frames: the image shift of one frame against a reference frame, and the mean pose.

The ceiling cameras vibrate (paper 000, section V): every frame is the scene seen through a slightly rotated
camera. A small rotation about the camera centre moves every pixel of a small region by (almost) the same shift,
so within a region of interest the frame is the reference shifted by u (plus a gain and offset from the
lighting): frame(x) ~= g * ref(x + u) + b. The CSM models are fitted to cue samples from many frames, so they
describe the camera's mean pose; a spot found in one frame is off by that frame's shake (0.4 px per axis at
0.02 degrees, 1.5 mm in the located spot). Correcting every spot by its frame's shift against the scan's dark
frame, and the dark frame by its shift against the mean of several dark frames, leaves the mean pose's own
uncertainty (the shake divided by the square root of the number of dark frames).

Convention: `frame_shift(frame, ref)` returns u with frame(x) ~= g * ref(x + u) + b; a scene point at pixel x in
`frame` is at x + u in `ref`.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["frame_shift", "mean_pose_shift", "to_mean_pose"]

FloatArray = NDArray[np.float64]
_SATURATED = 250


def _lanczos(img: NDArray[np.float32], x: FloatArray, y: FloatArray) -> FloatArray:
    # remap wants maps under 32767 rows and columns: lay the samples out as a block of 256 columns.
    n = x.size
    cols = 256
    pad = (-n) % cols
    mx = np.concatenate([x, np.zeros(pad)]).astype(np.float32).reshape(-1, cols)
    my = np.concatenate([y, np.zeros(pad)]).astype(np.float32).reshape(-1, cols)
    out = cv2.remap(img, mx, my, interpolation=cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float64).ravel()[:n]


def frame_shift(
    frame: NDArray[np.uint8],
    ref: NDArray[np.uint8],
    *,
    roi: tuple[int, int, int, int] | None = None,
    stride: int = 3,
    max_shift_px: float = 8.0,
    iterations: int = 6,
) -> tuple[float, float]:
    """Image shift u (px, (x, y)) with frame(x) ~= g * ref(x + u) + b inside the region.

    Phase correlation for the start (robust to shifts of several pixels), then Gauss-Newton on a pixel lattice
    (every `stride`-th pixel) with gain and offset as nuisance parameters; pixels that do not fit (laser spots,
    cue LEDs, saturated highlights) are left out by a robust gate.

    Args:
        frame, ref: mono8 (H, W) images of the same shape.
        roi: (x0, y0, x1, y1) region (end exclusive); None: the whole frame.
        stride: lattice step, px.
        max_shift_px: the search stays within this; a larger estimate raises ValueError.
        iterations: Gauss-Newton rounds.

    Raises:
        ValueError: images of different shapes or not 2-D, a region too small, too little texture to register,
            or a shift beyond `max_shift_px`.
    """
    f = np.asarray(frame)
    r = np.asarray(ref)
    if f.ndim != 2 or f.shape != r.shape:
        raise ValueError(f"frame {f.shape} and reference {r.shape} must be 2-D images of the same shape")
    h, w = f.shape
    m = int(np.ceil(max_shift_px)) + 2
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
    x0, y0, x1, y1 = max(x0, m), max(y0, m), min(x1, w - m), min(y1, h - m)
    if x1 - x0 < 8 * stride or y1 - y0 < 8 * stride:
        raise ValueError(f"region {roi} is too small to register in a {w}x{h} frame")
    ys, xs = np.mgrid[y0:y1:stride, x0:x1:stride]
    xs = xs.ravel().astype(np.float64)
    ys = ys.ravel().astype(np.float64)
    # Crop with the margin once (float32) and sample it.
    cx0, cy0 = x0 - m, y0 - m
    rc = r[cy0 : y1 + m, cx0 : x1 + m].astype(np.float32)

    def grads(img: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        gx = np.zeros_like(img)
        gy = np.zeros_like(img)
        gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
        gy[1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
        return gx, gy

    fcm = f[cy0 : y1 + m, cx0 : x1 + m].astype(np.float32)
    gfx_img, gfy_img = grads(fcm)
    li, lj = (ys.astype(np.intp) - cy0), (xs.astype(np.intp) - cx0)
    gfx = gfx_img[li, lj].astype(np.float64)
    gfy = gfy_img[li, lj].astype(np.float64)
    fv0 = f[ys.astype(np.intp), xs.astype(np.intp)].astype(np.float64)
    ok = (fv0 < _SATURATED) & (fv0 > 2)
    fc = f[y0:y1, x0:x1].astype(np.float32)
    win = cv2.createHanningWindow((x1 - x0, y1 - y0), cv2.CV_32F)
    (sx, sy), _resp = cv2.phaseCorrelate(fc, r[y0:y1, x0:x1].astype(np.float32), win)
    u = np.array([sx, sy], dtype=np.float64)
    if np.any(np.abs(u) > max_shift_px):
        u = np.zeros(2)
    g, b = 1.0, 0.0
    for it in range(iterations):
        # The reference resampled at x + u with an 8x8 Lanczos kernel: a shorter kernel smooths by an amount that
        # depends on the sub-pixel phase (bilinear biased the shift by 0.09 px, bicubic by 0.04 px).
        rx, ry = xs + u[0] - cx0, ys + u[1] - cy0
        R = _lanczos(rc, rx, ry)
        F = fv0
        # The frame's own gradient stands in for the reference's at x + u (frame(x) ~ ref(x + u)): it needs no
        # resampling, and the fixed point of the iteration does not depend on it (only the convergence).
        Gx, Gy = g * gfx, g * gfy
        use = ok & (R < _SATURATED)
        if it > 0:
            res = F - (g * R + b)
            sig = 1.4826 * float(np.median(np.abs(res[use]))) + 1e-3
            use &= np.abs(res) < 4.0 * sig + 1.0
        if use.sum() < 50:
            raise ValueError("too few usable pixels to register the frames")
        # Linearised about the current (g, b, u): F ~= g' R + b' + (Gx, Gy) . du.
        A = np.stack([R[use], np.ones(int(use.sum())), Gx[use], Gy[use]], axis=1)
        AtA = A.T @ A
        if np.linalg.cond(AtA) > 1e12:
            raise ValueError("the region has too little texture to register the frames")
        sol = np.linalg.solve(AtA, A.T @ F[use])
        g, b = float(sol[0]), float(sol[1])
        du = sol[2:4]
        u = u + du
        if np.any(np.abs(u) > max_shift_px):
            raise ValueError(f"frame shift {u.round(2).tolist()} px is beyond {max_shift_px} px")
        if float(np.max(np.abs(du))) < 1e-4:
            break
    return float(u[0]), float(u[1])


def mean_pose_shift(
    darks: Sequence[NDArray[np.uint8]], *, roi: tuple[int, int, int, int] | None = None
) -> tuple[float, float]:
    """Shift from the first dark frame to the cameras' mean pose: the mean of every dark frame's shift against it.

    With the convention of `frame_shift` (u_k = shake_0 - shake_k), the mean over the frames (u_0 = 0) is the
    first frame's shake about the mean: subtract it from a pixel of the first frame to reach the mean pose.

    Raises:
        ValueError: no frames, or a frame cannot be registered (see `frame_shift`).
    """
    if len(darks) == 0:
        raise ValueError("need at least one dark frame")
    us = [(0.0, 0.0)] + [frame_shift(d, darks[0], roi=roi) for d in darks[1:]]
    # (frame_shift(d_k, d_0) is shake_0 - shake_k, the negative of d_k's shake relative to frame 0.)
    arr = np.asarray(us)
    return float(arr[:, 0].mean()), float(arr[:, 1].mean())


def to_mean_pose(xy: FloatArray, frame_to_ref: tuple[float, float], ref_to_mean: tuple[float, float]) -> FloatArray:
    """Spot pixels (N, 2) of a frame moved into the mean pose: + the frame's shift to the reference, - the
    reference's shake about the mean (`mean_pose_shift`)."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    return p + np.array(frame_to_ref) - np.array(ref_to_mean)
