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

import contextlib
import functools
import math
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.vision._jit import njit
from cellctl.vision.laser import _k_median  # the one quickselect median of the vision kernels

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


def _lanczos4_table() -> NDArray[np.float32]:
    """OpenCV's INTER_LANCZOS4 1-D coefficients for the 32 sub-pixel phases (`interpolateLanczos4`), float32.

    The kernel below reproduces `cv2.remap(..., INTER_LANCZOS4, BORDER_REPLICATE)` bit for bit (phases rounded to
    1/32 px, float32 products and sums in OpenCV's order); the tests compare the two.
    """
    s45 = 0.70710678118654752440084436210485
    cs = ((1.0, 0.0), (-s45, -s45), (0.0, 1.0), (s45, -s45), (-1.0, 0.0), (s45, s45), (0.0, -1.0), (-s45, s45))
    tab = np.zeros((32, 8), np.float32)
    for k in range(32):
        x = np.float32(np.float32(1.0 / 32) * np.float32(k))
        y0 = -(float(x) + 3.0) * math.pi * 0.25
        s0, c0 = math.sin(y0), math.cos(y0)
        co = np.zeros(8, np.float32)
        total = np.float32(0.0)
        for i in range(8):
            y0_ = np.float32(x + np.float32(3 - i))
            if abs(y0_) >= np.float32(1e-6):
                yy = -float(y0_) * math.pi * 0.25
                co[i] = np.float32((cs[i][0] * s0 + cs[i][1] * c0) / (yy * yy))
            else:
                co[i] = np.float32(1e30)
            total = np.float32(total + co[i])
        tab[k] = co * np.float32(np.float32(1.0) / total)
    return tab


_L4 = _lanczos4_table()


@njit
def _lanczos_at(img: NDArray[np.float32], x: float, y: float, tab: NDArray[np.float32]) -> float:
    """`cv2.remap` INTER_LANCZOS4 / BORDER_REPLICATE at one point (x, y) (float64 in, float32 arithmetic)."""
    h, w = img.shape
    sx = int(np.rint(np.float32(x) * np.float32(32.0)))
    sy = int(np.rint(np.float32(y) * np.float32(32.0)))
    x0 = (sx >> 5) - 3
    y0 = (sy >> 5) - 3
    wx = tab[sx & 31]
    wy = tab[sy & 31]
    s = np.float32(0.0)
    if 0 <= x0 < w - 7 and 0 <= y0 < h - 7:
        # OpenCV's inner path: each row's eight products summed left to right, then added to the total.
        for r in range(8):
            row = img[y0 + r]
            wr = wy[r]
            a = row[x0] * (wr * wx[0])
            for c in range(1, 8):
                a = a + row[x0 + c] * (wr * wx[c])
            s = s + a
    else:
        # Its border path: the 64 terms one by one, the pixel indices clamped (replicated edge).
        for r in range(8):
            yy = min(max(y0 + r, 0), h - 1)
            wr = wy[r]
            for c in range(8):
                xx = min(max(x0 + c, 0), w - 1)
                s = s + img[yy, xx] * (wr * wx[c])
    return float(s)


@njit
def _lanczos_kernel(img: NDArray[np.float32], x: FloatArray, y: FloatArray, tab: NDArray[np.float32]) -> FloatArray:
    out = np.empty(x.size)
    for i in range(x.size):
        out[i] = _lanczos_at(img, x[i], y[i], tab)
    return out


@njit
def _lanczos_row(
    img: NDArray[np.float32],
    lx0: int,
    step: int,
    ux: float,
    cx0: int,
    y: float,
    tab: NDArray[np.float32],
    out: FloatArray,
    acc: NDArray[np.float32],
    part: NDArray[np.float32],
) -> None:
    """`_lanczos_at` at the points ((lx0 + step i) + ux - cx0, y), i < out.size, of one lattice row, into `out`.

    The same arithmetic per point. When every point of the row has the same sub-pixel phase and lies inside
    (the usual case: a lattice shifted by one u), the weights are shared and the loops run over the points
    innermost (independent float32 sums, which the compiler vectorises); otherwise point by point.
    """
    h, w = img.shape
    n = out.size
    syi = int(np.rint(np.float32(y) * np.float32(32.0)))
    y0 = (syi >> 5) - 3
    sx0 = int(np.rint(np.float32(float(lx0) + ux - cx0) * np.float32(32.0)))
    x00 = (sx0 >> 5) - 3
    uniform = 0 <= y0 < h - 7 and x00 >= 0 and x00 + step * (n - 1) < w - 7
    if uniform:
        for i in range(n):
            xi = float(lx0 + step * i) + ux - cx0
            if int(np.rint(np.float32(xi) * np.float32(32.0))) != sx0 + 32 * step * i:
                uniform = False
                break
    if not uniform:
        for i in range(n):
            out[i] = _lanczos_at(img, float(lx0 + step * i) + ux - cx0, y, tab)
        return
    wy = tab[syi & 31]
    wx = tab[sx0 & 31]
    for i in range(n):
        acc[i] = np.float32(0.0)
    for r in range(8):
        row = img[y0 + r]
        wr = wy[r]
        w0 = wr * wx[0]
        for i in range(n):
            part[i] = row[x00 + step * i] * w0
        for c in range(1, 8):
            wc = wr * wx[c]
            for i in range(n):
                part[i] = part[i] + row[x00 + c + step * i] * wc
        for i in range(n):
            acc[i] = acc[i] + part[i]
    for i in range(n):
        out[i] = float(acc[i])


@njit
def _gauss_newton_kernel(
    f: NDArray[np.uint8],
    rc: NDArray[np.float32],
    box: NDArray[np.int64],
    stride: int,
    u_start: FloatArray,
    iterations: int,
    max_shift_px: float,
    tab: NDArray[np.float32],
) -> tuple[int, float, float]:
    """The Gauss-Newton rounds of `frame_shift` (same lattice, gate and solves as `_gauss_newton_numpy`).

    `box` = (x0, y0, x1, y1, cx0, cy0): the lattice region in frame pixels and the crop origin of `rc`.
    Returns (status, ux, uy): 0 ok, 1 too few usable pixels, 2 too little texture, 3 shift beyond the limit.
    """
    x0, y0, x1, y1, cx0, cy0 = box[0], box[1], box[2], box[3], box[4], box[5]
    nx = (x1 - x0 + stride - 1) // stride
    ny = (y1 - y0 + stride - 1) // stride
    n = nx * ny
    xs = np.empty(n)
    ys = np.empty(n)
    fv = np.empty(n)
    gfx = np.empty(n)
    gfy = np.empty(n)
    ok = np.empty(n, np.bool_)
    k = 0
    for j in range(ny):
        yy = y0 + j * stride
        for i in range(nx):
            xx = x0 + i * stride
            xs[k] = xx
            ys[k] = yy
            v = float(f[yy, xx])
            fv[k] = v
            ok[k] = v < 250.0 and v > 2.0
            # float32 central differences, as the reference computes them on the float32 crop.
            gfx[k] = float(np.float32(0.5) * (np.float32(f[yy, xx + 1]) - np.float32(f[yy, xx - 1])))
            gfy[k] = float(np.float32(0.5) * (np.float32(f[yy + 1, xx]) - np.float32(f[yy - 1, xx])))
            k += 1
    u0 = u_start[0]
    u1 = u_start[1]
    g = 1.0
    b = 0.0
    R = np.empty(n)
    use = np.empty(n, np.bool_)
    absr = np.empty(n)
    accb = np.empty(nx, np.float32)
    partb = np.empty(nx, np.float32)
    outb = np.empty(nx)
    qx = np.empty(nx, np.int64)  # the 1/32 px sample positions of the last resampling (R depends on nothing else)
    qy = np.empty(ny, np.int64)
    for it in range(iterations):
        same = it > 0
        for i in range(nx):
            v = int(np.rint(np.float32(float(x0 + stride * i) + u0 - cx0) * np.float32(32.0)))
            same = same and v == qx[i]
            qx[i] = v
        for j in range(ny):
            v = int(np.rint(np.float32(ys[j * nx] + u1 - cy0) * np.float32(32.0)))
            same = same and v == qy[j]
            qy[j] = v
        if not same:  # u moved by less than a resampling step: the same R (it is near its fixed point)
            for j in range(ny):
                _lanczos_row(rc, x0, stride, u0, cx0, ys[j * nx] + u1 - cy0, tab, outb, accb, partb)
                R[j * nx : (j + 1) * nx] = outb
        m = 0
        for q in range(n):
            use[q] = ok[q] and R[q] < 250.0
            if use[q]:
                absr[m] = abs(fv[q] - (g * R[q] + b))
                m += 1
        if it > 0 and m > 0:
            sig = 1.4826 * _k_median(absr, m) + 1e-3
            lim = 4.0 * sig + 1.0
            for q in range(n):
                if use[q] and not (abs(fv[q] - (g * R[q] + b)) < lim):
                    use[q] = False
        # Normal equations of the rows [R, 1, g gfx, g gfy] (the ten distinct sums of the symmetric A^T A).
        s00 = s01 = s02 = s03 = s11 = s12 = s13 = s22 = s23 = s33 = 0.0
        b0 = b1 = b2 = b3 = 0.0
        cnt = 0
        for q in range(n):
            if not use[q]:
                continue
            cnt += 1
            a0 = R[q]
            a2 = g * gfx[q]
            a3 = g * gfy[q]
            fq = fv[q]
            s00 += a0 * a0
            s01 += a0
            s02 += a0 * a2
            s03 += a0 * a3
            s11 += 1.0
            s12 += a2
            s13 += a3
            s22 += a2 * a2
            s23 += a2 * a3
            s33 += a3 * a3
            b0 += a0 * fq
            b1 += fq
            b2 += a2 * fq
            b3 += a3 * fq
        AtA = np.array(
            [[s00, s01, s02, s03], [s01, s11, s12, s13], [s02, s12, s22, s23], [s03, s13, s23, s33]], np.float64
        )
        Atb = np.array([b0, b1, b2, b3])
        if cnt < 50:
            return 1, u0, u1
        sv = np.linalg.svd(AtA)[1]
        # np.linalg.cond: s_max / s_min (infinite for a singular matrix; NaN passes, as it does there).
        if sv[3] == 0.0 or sv[0] / sv[3] > 1e12:
            return 2, u0, u1
        sol = np.linalg.solve(AtA, Atb)
        g = sol[0]
        b = sol[1]
        u0 += sol[2]
        u1 += sol[3]
        if abs(u0) > max_shift_px or abs(u1) > max_shift_px:
            return 3, u0, u1
        if max(abs(sol[2]), abs(sol[3])) < 1e-4:
            break
    return 0, u0, u1


def _gauss_newton_numpy(
    f: NDArray[np.uint8],
    rc: NDArray[np.float32],
    box: tuple[int, int, int, int, int, int],
    stride: int,
    u_start: FloatArray,
    iterations: int,
    max_shift_px: float,
) -> tuple[int, float, float]:
    """The reference form of `_gauss_newton_kernel` (numpy and cv2.remap); the same (status, ux, uy)."""
    x0, y0, x1, y1, cx0, cy0 = box
    ys, xs = np.mgrid[y0:y1:stride, x0:x1:stride]
    xs = xs.ravel().astype(np.float64)
    ys = ys.ravel().astype(np.float64)
    # Central differences of the float32 crop at the lattice (the crop starts at (cx0, cy0) in the frame).
    li, lj = ys.astype(np.intp) - cy0, xs.astype(np.intp) - cx0
    fcm = f[cy0 : y1 + (y0 - cy0), cx0 : x1 + (x0 - cx0)].astype(np.float32)
    gfx = (0.5 * (fcm[li, lj + 1] - fcm[li, lj - 1])).astype(np.float64)
    gfy = (0.5 * (fcm[li + 1, lj] - fcm[li - 1, lj])).astype(np.float64)
    fv0 = fcm[li, lj].astype(np.float64)
    ok = (fv0 < _SATURATED) & (fv0 > 2)
    u = np.array(u_start, dtype=np.float64)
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
            return 1, float(u[0]), float(u[1])
        # Linearised about the current (g, b, u): F ~= g' R + b' + (Gx, Gy) . du.
        A = np.stack([R[use], np.ones(int(use.sum())), Gx[use], Gy[use]], axis=1)
        AtA = A.T @ A
        if np.linalg.cond(AtA) > 1e12:
            return 2, float(u[0]), float(u[1])
        sol = np.linalg.solve(AtA, A.T @ F[use])
        g, b = float(sol[0]), float(sol[1])
        du = sol[2:4]
        u = u + du
        if np.any(np.abs(u) > max_shift_px):
            return 3, float(u[0]), float(u[1])
        if float(np.max(np.abs(du))) < 1e-4:
            break
    return 0, float(u[0]), float(u[1])


def frame_shift(
    frame: NDArray[np.uint8],
    ref: NDArray[np.uint8],
    *,
    roi: tuple[int, int, int, int] | None = None,
    stride: int = 3,
    max_shift_px: float = 8.0,
    iterations: int = 6,
    compiled: bool = True,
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
        compiled: the compiled Gauss-Newton (default) or its numpy reference (tests compare the two).

    Raises:
        ValueError: images of different shapes or not 2-D, a region too small, too little texture to register,
            or a shift beyond `max_shift_px`.
    """
    f = np.asarray(frame)
    r = np.asarray(ref)
    if f.ndim != 2 or f.shape != r.shape:
        raise ValueError(f"frame {f.shape} and reference {r.shape} must be 2-D images of the same shape")
    if f.dtype != np.uint8 or r.dtype != np.uint8:
        compiled = False  # the kernel is compiled for mono8 frames; other types take the reference path
    h, w = f.shape
    m = int(np.ceil(max_shift_px)) + 2
    x0, y0, x1, y1 = (0, 0, w, h) if roi is None else (int(v) for v in roi)
    x0, y0, x1, y1 = max(x0, m), max(y0, m), min(x1, w - m), min(y1, h - m)
    if x1 - x0 < 8 * stride or y1 - y0 < 8 * stride:
        raise ValueError(f"region {roi} is too small to register in a {w}x{h} frame")
    # Crop with the margin once (float32) and sample it.
    cx0, cy0 = x0 - m, y0 - m
    rc = r[cy0 : y1 + m, cx0 : x1 + m].astype(np.float32)
    fc = f[y0:y1, x0:x1].astype(np.float32)
    win = _hanning(x1 - x0, y1 - y0)
    (sx, sy), _resp = cv2.phaseCorrelate(fc, rc[m:-m, m:-m], win)
    u = np.array([sx, sy], dtype=np.float64)
    if np.any(np.abs(u) > max_shift_px):
        u = np.zeros(2)
    box = (x0, y0, x1, y1, cx0, cy0)
    if compiled:
        status, ux, uy = _gauss_newton_kernel(
            f, rc, np.array(box, np.int64), int(stride), u, int(iterations), float(max_shift_px), _L4
        )
    else:
        status, ux, uy = _gauss_newton_numpy(f, rc, box, int(stride), u, int(iterations), float(max_shift_px))
    if status == 1:
        raise ValueError("too few usable pixels to register the frames")
    if status == 2:
        raise ValueError("the region has too little texture to register the frames")
    if status == 3:
        raise ValueError(f"frame shift {[round(ux, 2), round(uy, 2)]} px is beyond {max_shift_px} px")
    return float(ux), float(uy)


@functools.lru_cache(maxsize=64)
def _hanning(w: int, h: int) -> NDArray[np.float32]:
    """The phase correlation's window (one per region size; the scan's regions repeat)."""
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    win.setflags(write=False)
    return np.asarray(win, dtype=np.float32)


def _warm_up() -> None:
    """Compile the kernels on a tiny textured pair (see `cellctl.vision._jit.warm_up`)."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (64, 64)).astype(np.float32), (0, 0), 1.5)
    a = np.clip(img, 0, 255).astype(np.uint8)
    with contextlib.suppress(ValueError):
        frame_shift(a, a)
    _lanczos_kernel(np.asarray(img, np.float32), np.array([10.3]), np.array([11.7]), _L4)


def mean_pose_shift(
    darks: Sequence[NDArray[np.uint8]], *, roi: tuple[int, int, int, int] | None = None, compiled: bool = True
) -> tuple[float, float]:
    """Shift from the first dark frame to the cameras' mean pose: the mean of every dark frame's shift against it.

    With the convention of `frame_shift` (u_k = shake_0 - shake_k), the mean over the frames (u_0 = 0) is the
    first frame's shake about the mean: subtract it from a pixel of the first frame to reach the mean pose.

    Raises:
        ValueError: no frames, or a frame cannot be registered (see `frame_shift`).
    """
    if len(darks) == 0:
        raise ValueError("need at least one dark frame")
    us = [(0.0, 0.0)] + [frame_shift(d, darks[0], roi=roi, compiled=compiled) for d in darks[1:]]
    # (frame_shift(d_k, d_0) is shake_0 - shake_k, the negative of d_k's shake relative to frame 0.)
    arr = np.asarray(us)
    return float(arr[:, 0].mean()), float(arr[:, 1].mean())


def to_mean_pose(xy: FloatArray, frame_to_ref: tuple[float, float], ref_to_mean: tuple[float, float]) -> FloatArray:
    """Spot pixels (N, 2) of a frame moved into the mean pose: + the frame's shift to the reference, - the
    reference's shake about the mean (`mean_pose_shift`)."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    return p + np.array(frame_to_ref) - np.array(ref_to_mean)
