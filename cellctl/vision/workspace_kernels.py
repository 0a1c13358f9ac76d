"""Compiled (numba) kernels of the fast workspace detector: filter verdicts, clustering, highest point, hull.

Each kernel is the numpy step of `cellctl.vision.workspace_numpy.NumpyEngine` it replaces, point for point: the
same windows, the same float32 distances, the same verdicts (tests compare them on random organized clouds).
They work on the same data: the organized cloud as padded flat float32 planes `X`, `Y`, `Z` (optical frame, m),
`R` (range, m; `FAR_M` where there is no point), `A` (per-pixel lower bound of the angle between neighbouring
rays, rad) and the padded width `wp`; the padding is `PAD` >= the largest window, so windows never leave the
arrays. `rad` caches radial verdicts per padded pixel (0 unknown, 1 passes, -1 rejected).

Compilation: every kernel is `numba.njit(cache=True, nogil=True)`. The on-disk cache goes where numba finds a
writable place (NUMBA_CACHE_DIR, else `__pycache__` beside this file, else the user's cache directory); when
none is writable (a read-only install under systemd with ProtectSystem=strict and ProtectHome=yes) it goes to
`$STATE_DIRECTORY/numba-cache` if systemd gave the unit a state directory, else the kernels compile in memory
only (`CACHE_DIR` below says which). `warm_up()` in `cellctl.vision.workspace` compiles or loads them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba.core import config as _config

from cellctl.vision._jit import _state_cache_dir  # the same fallback for every kernel module

K_MAX = 10  # largest pixel window half-size (21 x 21)
PAD = K_MAX  # padding of the point image
K_STAT = 5  # first window half-size of the 45-neighbour search (then 7, 9, K_MAX; 5 was 10 % faster than 6)
GRID = 4  # pixel stride of the cluster grid
FAR_M = 1.0e4  # range of the pixels without a point

_numba_config: Any = _config  # its settings are module attributes read at decoration time

#: Where the compiled kernels are cached: "numba" (numba's own choice), a directory, or None (memory only).
CACHE_DIR: str | None = "numba"


def _compile(fn: Callable[..., Any], inline: str, **extra: Any) -> Any:
    """`numba.njit(cache=True, nogil=True)`, falling back to the state directory, then to no disk cache."""
    global CACHE_DIR
    opts: dict[str, Any] = {"nogil": True, "inline": inline, **extra}
    if CACHE_DIR == "numba":
        try:
            return numba.njit(cache=True, **opts)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available": nowhere writable
            CACHE_DIR = _state_cache_dir()
    if CACHE_DIR is not None:
        # numba reads its cache directory when a kernel is decorated (UserProvidedCacheLocator): point it at
        # the state directory for this module's kernels only, then put the process-wide setting back.
        saved = _numba_config.CACHE_DIR
        _numba_config.CACHE_DIR = CACHE_DIR
        try:
            return numba.njit(cache=True, **opts)(fn)
        except RuntimeError:
            CACHE_DIR = None
        finally:
            _numba_config.CACHE_DIR = saved
    return numba.njit(cache=False, **opts)(fn)


def _jit(fn: Callable[..., Any]) -> Any:
    """A kernel: compiled on first use (or loaded from the on-disk cache), released GIL."""
    return _compile(fn, "never")


def _jit_inline(fn: Callable[..., Any]) -> Any:
    """A small hot helper, inlined into the kernels that call it."""
    return _compile(fn, "always")


def _jit_reassoc(fn: Callable[..., Any]) -> Any:
    """A kernel whose floating-point sums may be reordered (vectorised): only for sums exact in any order."""
    return _compile(fn, "never", fastmath={"reassoc", "nsz"})


# --- per-point verdicts ---------------------------------------------------------------------------------------


@_jit_inline
def _count_within(p, k, X, Y, Z, wp, r2, stop):  # type: ignore[no-untyped-def]
    """Points of the (2k+1)^2 window around padded pixel p closer than sqrt(r2) (itself included), up to stop."""
    px, py, pz = X[p], Y[p], Z[p]
    c = 0
    for dr in range(-k, k + 1):
        base = p + dr * wp
        for q in range(base - k, base + k + 1):
            dx = X[q] - px
            dy = Y[q] - py
            dz = Z[q] - pz
            if dx * dx + dy * dy + dz * dz < r2:
                c += 1
        if c >= stop:
            return c
    return c


@_jit_inline
def k_needed(r_m, a_rad, dist_m):  # type: ignore[no-untyped-def]
    """Smallest window half-size proven to hold every point within dist_m of a point at range r_m."""
    s = min(max(dist_m / np.float64(r_m), 0.0), 1.0)
    return math.ceil(math.asin(s) / np.float64(a_rad))


@_jit_inline
def outside(r_m, a_rad, k):  # type: ignore[no-untyped-def]
    """Lower bound of the distance from a point at range r_m to any point outside its (2k+1)^2 window."""
    return np.float64(r_m) * math.sin(min((k + 1) * np.float64(a_rad), 1.5))


@_jit
def radial_one(p, X, Y, Z, R, A, rad, wp, r2, need, radius_m):  # type: ignore[no-untyped-def]
    """Radial-filter verdict of padded pixel p (cached in rad): at least `need` points (itself included) within
    the radius, counted in a window proven to hold them all (3 x 3 first: enough there proves a pass)."""
    v = rad[p]
    if v != 0:
        return v == 1
    c = _count_within(p, 1, X, Y, Z, wp, r2, need)
    if c < need:
        # The numpy engine counts the whole window of the bucket (3, 5, 7, K_MAX) holding the proven size;
        # counting it ring by ring from the centre gives the same verdict and usually stops at ring 2.
        kr = k_needed(R[p], A[p], radius_m)
        k = 3 if kr <= 3 else 5 if kr <= 5 else 7 if kr <= 7 else K_MAX
        px, py, pz = X[p], Y[p], Z[p]
        for ring in range(2, k + 1):
            for dr in (-ring, ring):  # top and bottom rows of the ring
                base = p + dr * wp
                for q in range(base - ring, base + ring + 1):
                    dx = X[q] - px
                    dy = Y[q] - py
                    dz = Z[q] - pz
                    if dx * dx + dy * dy + dz * dz < r2:
                        c += 1
            for dr in range(-ring + 1, ring):  # left and right columns
                for q in (p + dr * wp - ring, p + dr * wp + ring):
                    dx = X[q] - px
                    dy = Y[q] - py
                    dz = Z[q] - pz
                    if dx * dx + dy * dy + dz * dz < r2:
                        c += 1
            if c >= need:
                break
    ok = c >= need
    rad[p] = 1 if ok else -1
    return ok


@_jit_inline
def _sqrt32(x):  # type: ignore[no-untyped-def]
    """float32 square root, correctly rounded (as numpy's on float32)."""
    return np.float32(math.sqrt(np.float64(x)))


@_jit_inline
def _f32_step(x, up):  # type: ignore[no-untyped-def]
    """The float32 next to positive normal x, up or down (float32 spacing from the binary exponent)."""
    m, e = math.frexp(np.float64(x))  # x = m 2^e, 0.5 <= m < 1: the spacing is 2^(e - 24) (below 2^(e - 25)
    if up:  # when x is a power of two)
        return np.float32(np.float64(x) + math.ldexp(1.0, e - 24))
    return np.float32(np.float64(x) - math.ldexp(1.0, e - 25 if m == 0.5 else e - 24))


@_jit
def _d2_limit(d_out):  # type: ignore[no-untyped-def]
    """The float32 t with d2 <= t exactly when float64(sqrt32(d2)) <= d_out, for float32 d2 >= 0, d_out > 0.

    It lets the window loops compare squared distances (no square root, no branch) with the numpy engine's
    test `sqrt(d2) <= d_out` on float32 distances.
    """
    c = np.float32(d_out)
    if np.float64(c) > d_out:
        c = _f32_step(c, False)  # the largest float32 <= d_out
    t = np.float32(np.float64(c) * np.float64(c))
    while t > 0 and _sqrt32(t) > c:
        t = _f32_step(t, False)
    while _sqrt32(_f32_step(t, True)) <= c:
        t = _f32_step(t, True)
    return t


@_jit_inline
def _f32_of_bits(b):  # type: ignore[no-untyped-def]
    """The non-negative float32 whose int32 bit pattern is b: mantissa x 2^exponent, exact (inf, NaN too)."""
    e = b >> 23
    if e == 255:
        return np.float32(np.inf) if b == 0x7F800000 else np.float32(np.nan)
    if e == 0:  # subnormal (or zero)
        return np.float32(math.ldexp(np.float64(b), -149))
    return np.float32(math.ldexp(np.float64((b & 0x7FFFFF) | 0x800000), e - 150))


#: Buckets of the kk-th smallest search (`_kth_bits`), and the most values of one bucket it sorts itself.
N_BUCKETS = 64
_BUCKET_SORT_MAX = 24
#: Entries of the squared-distance buffers (dv, float32) beyond the window's: `_kth_bits`' int32 scratch.
_SCRATCH = N_BUCKETS + _BUCKET_SORT_MAX


@_jit_inline
def _kth_bits(bits, m, kk, hi, sc):  # type: ignore[no-untyped-def]
    """Bit pattern of the kk-th smallest of the non-negative float32 values whose int32 patterns are bits[:m]
    (the largest is hi; 1 <= kk <= m, else hi). sc: int32 scratch of `_SCRATCH` entries.

    A count per bucket of [0, largest] (value x -> bucket floor(x 64 / largest), monotone in x, so the kk-th
    lies in the bucket where the running count reaches kk), then a selection among that bucket's few values:
    half the time of a binary search on the pattern (31 counting passes), which is kept for a crowded bucket
    (a far value stretching the range). Exact either way: the same pattern.
    """
    if hi == 0:
        return 0
    vals = bits.view(np.float32)
    finite = hi < 0x7F800000 and kk <= m  # else inf or NaN among them (or kk past m): no buckets
    # float64: the scale of the smallest subnormal is finite, and every product in [0, 64] (a NaN index is
    # out of the question: every value is finite, in [0, largest]).
    scale = N_BUCKETS / np.float64(_f32_of_bits(hi)) if finite else 0.0
    b = 0
    if finite:
        for t in range(N_BUCKETS):
            sc[t] = 0
        for j in range(m):
            sc[min(int(np.float64(vals[j]) * scale), N_BUCKETS - 1)] += 1
        below = 0
        while below + sc[b] < kk:
            below += sc[b]
            b += 1
    if finite and sc[b] <= _BUCKET_SORT_MAX:
        r = kk - below  # the r-th smallest of bucket b
        n = N_BUCKETS
        for j in range(m):
            if min(int(np.float64(vals[j]) * scale), N_BUCKETS - 1) == b:
                sc[n] = bits[j]
                n += 1
        for a in range(N_BUCKETS, N_BUCKETS + r):  # partial selection sort of the bucket's values
            best = a
            for q in range(a + 1, n):
                if sc[q] < sc[best]:
                    best = q
            t = sc[a]
            sc[a] = sc[best]
            sc[best] = t
        return sc[N_BUCKETS + r - 1]
    lo = 0
    while lo < hi:
        mid = (lo + hi) >> 1
        c = 0
        for j in range(m):
            c += bits[j] <= mid
        if c >= kk:
            hi = mid
        else:
            lo = mid + 1
    return lo


@_jit_reassoc
def _mean_smallest(dv, bits, m, kk, b):  # type: ignore[no-untyped-def]
    """Mean of the float32 square roots of the kk smallest of dv[:m] (squared distances), b = the kk-th's
    pattern. Summed in float64, which is exact whatever the order (kk float32 values, the largest less than
    2^23 times the smallest nonzero one, as the distances to a window's real points are): the loop may be
    vectorised (reassociated). np.sqrt of a float32 is the correctly rounded one, as `_sqrt32`'s."""
    s = 0.0
    less = 0
    for j in range(m):
        lt = bits[j] < b
        s += np.float64(np.sqrt(dv[j])) if lt else 0.0
        less += lt
    return (s + (kk - less) * np.float64(np.sqrt(_f32_of_bits(b)))) / kk


@_jit
def _drop_rejects(dv, bits, qv, m, kk, X, Y, Z, R, A, rad, wp, r2, need, radius_m):  # type: ignore[no-untyped-def]
    """Drop radial rejects among the kk smallest of dv[:m] until the kk smallest all pass.

    Returns (candidates left, the kk-th smallest's pattern); fewer than kk left: not enough survivors.
    """
    sc = bits[len(bits) - _SCRATCH :]
    hi = 0
    for j in range(m):
        hi = max(hi, bits[j])
    while True:
        b = _kth_bits(bits, m, kk, hi, sc)
        dropped = False
        j = 0
        while j < m:
            if bits[j] <= b:
                v = rad[qv[j]]
                ok = (v == 1) if v != 0 else radial_one(qv[j], X, Y, Z, R, A, rad, wp, r2, need, radius_m)
                if not ok:
                    m -= 1
                    dv[j] = dv[m]
                    qv[j] = qv[m]
                    dropped = True
                    if m < kk:
                        return m, b
                    continue
            j += 1
        if not dropped:
            return m, b


@_jit
def mean_dist_one(p, thr, cascade, verdict_only, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk):  # type: ignore[no-untyped-def]
    """Mean distance to the kk nearest radial survivors (itself included) of radial survivor p.

    The window grows (K_STAT, +2, .., K_MAX) until the kk-th nearest lies within its proven radius d_out; at
    K_MAX the window's value is used (an upper bound). A lower bound at or above `thr` (kk nearest of all
    points, anything beyond d_out counted at d_out) is returned as soon as found. Without `cascade` the
    neighbours' radial verdicts are not looked at. With `verdict_only` a window value below `thr` is returned
    at once (it bounds the true value from above, so the verdict `< thr` is already the final one).
    Distances are float32 square roots of float32 squared distances (as the numpy engine's), sums float64.
    """
    nmax = (2 * K_MAX + 1) * (2 * K_MAX + 1)
    dv = np.empty(nmax + _SCRATCH, np.float32)  # squared distances of the window's points within d_out
    qv = np.empty(nmax, np.int64)
    return _mean_dist_in(p, thr, cascade, verdict_only, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, dv, qv)


@_jit_inline
def _mean_dist_in(p, thr, cascade, verdict_only, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, dv, qv):  # type: ignore[no-untyped-def]
    """`mean_dist_one` with its scratch: dv (float32) of (2 K_MAX + 1)^2 + `_SCRATCH` entries, qv (int64) of
    (2 K_MAX + 1)^2."""
    bits = dv.view(np.int32)  # the squared distances' patterns, ordered as the values (all >= 0)
    sc = bits[len(bits) - _SCRATCH :]
    k = K_STAT
    px, py, pz = X[p], Y[p], Z[p]
    while True:
        d_out = outside(R[p], A[p], k)
        t = _d2_limit(d_out)
        m_in = 0
        for dr in range(-k, k + 1):
            base = p + dr * wp
            for q in range(base - k, base + k + 1):
                dx = X[q] - px
                dy = Y[q] - py
                dz = Z[q] - pz
                d2 = dx * dx + dy * dy + dz * dz
                dv[m_in] = d2
                qv[m_in] = q
                m_in += d2 <= t
        last = k >= K_MAX
        if m_in < kk:
            s_in = 0.0
            for j in range(m_in):
                s_in += np.float64(_sqrt32(dv[j]))
            lower = (s_in + (kk - m_in) * d_out) / kk
            if lower >= thr:
                return lower
            if last:
                return _window_mean(p, k, cascade, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk)
            k = min(k + 2, K_MAX)
            continue
        hi = 0
        for j in range(m_in):
            hi = max(hi, bits[j])
        lower = _mean_smallest(dv, bits, m_in, kk, _kth_bits(bits, m_in, kk, hi, sc))
        if lower >= thr or not cascade:
            return lower  # without cascade: the kk nearest of all points, all within d_out: exact
        m, b = _drop_rejects(dv, bits, qv, m_in, kk, X, Y, Z, R, A, rad, wp, r2, need, radius_m)
        if m >= kk:
            return _mean_smallest(dv, bits, m, kk, b)
        # Fewer than kk survivors within d_out: not proven in this window.
        if verdict_only or last:
            md = _window_mean(p, k, cascade, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk)
            if last or md < thr:
                return md
        k = min(k + 2, K_MAX)


@_jit
def _window_mean(p, k, cascade, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk):  # type: ignore[no-untyped-def]
    """Mean distance to the kk nearest (radial survivors if cascade) of the whole (2k+1)^2 window, inf if
    fewer: the value used where the window cannot prove the true one."""
    n = (2 * k + 1) * (2 * k + 1)
    dv = np.empty(n + _SCRATCH, np.float32)
    bits = dv.view(np.int32)
    qv = np.empty(n, np.int64)
    px, py, pz = X[p], Y[p], Z[p]
    hi = 0
    i = 0
    for dr in range(-k, k + 1):
        base = p + dr * wp
        for q in range(base - k, base + k + 1):
            dx = X[q] - px
            dy = Y[q] - py
            dz = Z[q] - pz
            dv[i] = dx * dx + dy * dy + dz * dz
            qv[i] = q
            hi = max(hi, bits[i])
            i += 1
    m = n
    if cascade:
        m, b = _drop_rejects(dv, bits, qv, m, kk, X, Y, Z, R, A, rad, wp, r2, need, radius_m)
        if m < kk:
            return np.inf
    else:
        b = _kth_bits(bits, m, kk, hi, bits[n:])
    return _mean_smallest(dv, bits, m, kk, b)


@_jit_inline
def in_cluster_one(p, X, Y, Z, wp, grid_pts, grid_in, eps2):  # type: ignore[no-untyped-def]
    """Whether a grid node of the largest cluster within two grid steps lies within eps of padded pixel p."""
    gh, gw = grid_in.shape
    row = p // wp
    col = p - row * wp
    gr = (row - PAD) // GRID
    gc = (col - PAD) // GRID
    px, py, pz = X[p], Y[p], Z[p]
    for dr in range(-2, 3):
        r = min(max(gr + dr, 0), gh - 1)
        for dc in range(-2, 3):
            c = min(max(gc + dc, 0), gw - 1)
            if grid_in[r, c]:
                dx = grid_pts[r, c, 0] - px
                dy = grid_pts[r, c, 1] - py
                dz = grid_pts[r, c, 2] - pz
                if dx * dx + dy * dy + dz * dz < eps2:
                    return True
    return False


@_jit
def survives_one(p, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):  # type: ignore[no-untyped-def]
    """Whether padded pixel p survives both filters and lies in the largest cluster."""
    # The same AND as the numpy engine's, cheapest test first.
    if not radial_one(p, X, Y, Z, R, A, rad, wp, r2, need, radius_m):
        return False
    if not in_cluster_one(p, X, Y, Z, wp, grid_pts, grid_in, eps2):
        return False
    return mean_dist_one(p, thr, True, True, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk) < thr


@_jit
def radial_many(pf, X, Y, Z, R, A, rad, wp, r2, need, radius_m):  # type: ignore[no-untyped-def]
    """`radial_one` for each padded pixel of pf (1-D)."""
    out = np.empty(len(pf), np.bool_)
    for i in range(len(pf)):
        out[i] = radial_one(pf[i], X, Y, Z, R, A, rad, wp, r2, need, radius_m)
    return out


@_jit
def mean_dist_many(pf, thr, cascade, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk):  # type: ignore[no-untyped-def]
    """`mean_dist_one` (full value, not verdict only) for each padded pixel of pf (radial survivors)."""
    out = np.empty(len(pf), np.float64)
    nmax = (2 * K_MAX + 1) * (2 * K_MAX + 1)
    dv = np.empty(nmax + _SCRATCH, np.float32)
    qv = np.empty(nmax, np.int64)
    for i in range(len(pf)):
        out[i] = _mean_dist_in(pf[i], thr, cascade, False, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, dv, qv)
    return out


@_jit
def survives_many(pf, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):  # type: ignore[no-untyped-def]
    """`survives_one` for each padded pixel of pf."""
    out = np.empty(len(pf), np.bool_)
    for i in range(len(pf)):
        out[i] = survives_one(pf[i], thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2)
    return out


@_jit
def first_distinct_valid(flat, valid8, n_keep, wp):  # type: ignore[no-untyped-def]
    """Padded indices of the first n_keep distinct entries of flat (image indices) that are valid pixels,
    in their order of first appearance (the numpy engine's np.unique(return_index) selection)."""
    h, w = valid8.shape
    seen = np.zeros(h * w, np.bool_)
    out = np.empty(min(n_keep, len(flat)), np.int64)
    m = 0
    for t in range(len(flat)):
        f = flat[t]
        i = f // w
        j = f - i * w
        if seen[f] or not valid8[i, j]:
            continue
        seen[f] = True
        out[m] = (i + PAD) * wp + j + PAD
        m += 1
        if m == len(out):
            break
    return out[:m]


# --- deprojection and cluster ---------------------------------------------------------------------------------


@_jit
def valid_pixels(depth, mask, lo_mm):  # type: ignore[no-untyped-def]
    """The numpy engine's valid mask in one pass: 255 where mask != 0 and lo_mm <= depth <= 65534 (cv2.inRange
    and cv2.bitwise_and with the mask), else 0; with their count and bounding box (first row, last row, first
    column, last column; rows > last when there is none), as cv2.countNonZero and cv2.boundingRect."""
    h, w = depth.shape
    out = np.empty((h, w), np.uint8)
    col_any = np.zeros(w, np.uint8)
    y0, y1 = h, -1
    n = 0
    for i in range(h):
        c = 0
        for j in range(w):  # branch-free: vectorises
            d = depth[i, j]
            v = (mask[i, j] != 0) & (d >= lo_mm) & (d <= 65534)
            out[i, j] = 255 if v else 0
            col_any[j] |= v
            c += v
        if c:
            y0 = min(y0, i)
            y1 = i
        n += c
    x0, x1 = w, -1
    for j in range(w):
        if col_any[j]:
            x0 = min(x0, j)
            x1 = j
    return out, n, y0, y1, x0, x1


@_jit
def deproject_rows(depth, valid8, RX, RY, RZ, t2, X, Y, Z, R, rad, pr0, pr1, px0, px1, n_valid):  # type: ignore[no-untyped-def]
    """Fill padded rows [pr0, pr1) x columns [px0, px1) of the planes: ray x range (float32, mm x 1e-3) where
    valid8, ray x FAR_M elsewhere (disjoint row ranges can be filled by different threads).

    Only the bounding box of the valid pixels grown by PAD needs writing: no window or grid read that matters
    reaches beyond it (windows are centred on valid pixels; grid nodes and candidates are valid pixels). A
    pixel without a point whose range is already FAR_M is left as it is: the planes are reused from frame to
    frame (`workspace._scratch`), and such a pixel was written pointless by an earlier frame, in full.
    Returns the padded indices of the valid pixels in raster order and their base z (float32, as the numpy
    engine's: (ray . T[2, :3]) x range + T[2, 3]); t2 = the z row of T_base_cam (4,). n_valid: the number of
    valid pixels in the rows and columns (the caller counts them: cv2.countNonZero is cheaper than a pass here).
    """
    tz0, tz1, tz2, tz3 = np.float32(t2[0]), np.float32(t2[1]), np.float32(t2[2]), np.float32(t2[3])
    h, w = depth.shape
    wp = w + 2 * PAD
    far = np.float32(FAR_M)
    milli = np.float32(1e-3)
    vidx = np.empty(n_valid, np.int64)
    zv = np.empty(n_valid, np.float32)
    m = 0
    for pi in range(pr0, pr1):
        i = pi - PAD
        for pj in range(px0, px1):
            j = pj - PAD
            q = pi * wp + pj
            if 0 <= i < h and 0 <= j < w and valid8[i, j]:
                if m == n_valid:
                    raise ValueError("more valid pixels than n_valid")
                r = np.float32(depth[i, j]) * milli
                R[q] = r
                rad[q] = 0
                vidx[m] = q
                zr = RX[q] * tz0
                zr = zr + RY[q] * tz1
                zr = zr + RZ[q] * tz2
                zv[m] = zr * r + tz3
                m += 1
            else:
                if R[q] == far:  # pointless since an earlier frame (X, Y, Z = ray x FAR_M, verdict -1): as is
                    continue
                r = far
                R[q] = far
                rad[q] = -1
            X[q] = RX[q] * r
            Y[q] = RY[q] * r
            Z[q] = RZ[q] * r
    if m != n_valid:
        raise ValueError("fewer valid pixels than n_valid")
    return vidx, zv


@_jit
def _find(parent, i):  # type: ignore[no-untyped-def]
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@_jit
def grid_labels(node, right, down):  # type: ignore[no-untyped-def]
    """Connected components of a grid graph (union-find), labelled 1.. in raster order of their first node.

    Args: node (H, W) bool; right (H, W - 1) edge (i, j)-(i, j + 1); down (H - 1, W) edge (i, j)-(i + 1, j);
    an edge counts only between two nodes. Returns (labels including the background 0, labels (H, W) int32).
    """
    gh, gw = node.shape
    parent = np.arange(gh * gw)
    for i in range(gh):
        for j in range(gw):
            if not node[i, j]:
                continue
            a = i * gw + j
            if j + 1 < gw and right[i, j] and node[i, j + 1]:
                ra, rb = _find(parent, a), _find(parent, a + 1)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
            if i + 1 < gh and down[i, j] and node[i + 1, j]:
                ra, rb = _find(parent, a), _find(parent, a + gw)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    labels = np.zeros((gh, gw), np.int32)
    root_label = np.zeros(gh * gw, np.int32)
    n_lab = 1
    for i in range(gh):
        for j in range(gw):
            if node[i, j]:
                r = _find(parent, i * gw + j)
                if root_label[r] == 0:
                    root_label[r] = n_lab
                    n_lab += 1
                labels[i, j] = root_label[r]
    return n_lab, labels


@_jit
def grid_cluster(valid8, X, Y, Z, wp, eps2):  # type: ignore[no-untyped-def]
    """The cluster grid: every GRID-th pixel, 4-neighbour edges closer than sqrt(eps2) between valid nodes.

    Returns (grid points (gh, gw, 3) float32, nodes (gh, gw) bool, labels count, labels (gh, gw) int32).
    """
    h, w = valid8.shape
    gh = (h + GRID - 1) // GRID
    gw = (w + GRID - 1) // GRID
    pts = np.empty((gh, gw, 3), np.float32)
    node = np.zeros((gh, gw), np.bool_)
    for i in range(gh):
        for j in range(gw):
            q = (i * GRID + PAD) * wp + j * GRID + PAD
            pts[i, j, 0] = X[q]
            pts[i, j, 1] = Y[q]
            pts[i, j, 2] = Z[q]
            node[i, j] = valid8[i * GRID, j * GRID] > 0
    right = np.zeros((gh, max(gw - 1, 0)), np.bool_)
    down = np.zeros((max(gh - 1, 0), gw), np.bool_)
    for i in range(gh):
        for j in range(gw):
            for di, dj in ((0, 1), (1, 0)):
                i2, j2 = i + di, j + dj
                if i2 >= gh or j2 >= gw:
                    continue
                dx = pts[i2, j2, 0] - pts[i, j, 0]
                dy = pts[i2, j2, 1] - pts[i, j, 1]
                dz = pts[i2, j2, 2] - pts[i, j, 2]
                e = dx * dx + dy * dy + dz * dz < eps2 and node[i, j] and node[i2, j2]
                if di == 0:
                    right[i, j] = e
                else:
                    down[i, j] = e
    n_lab, labels = grid_labels(node, right, down)
    return pts, node, n_lab, labels


@_jit
def largest_component(pts, node, n_lab, node_lab, t2):  # type: ignore[no-untyped-def]
    """The largest labelled component of the cluster grid: (node count, its nodes (gh, gw) bool, their base z
    float64 in raster order: x t2[0] + y t2[1] + z t2[2] + t2[3], as the numpy engine computes it). Label 0
    (background) never wins; ties go to the lower label. Count 0 when there is none."""
    gh, gw = node.shape
    sizes = np.zeros(max(n_lab, 1), np.int64)
    for i in range(gh):
        for j in range(gw):
            if node[i, j]:
                sizes[node_lab[i, j]] += 1
    sizes[0] = 0
    best = 0
    for lab in range(1, n_lab):
        if sizes[lab] > sizes[best]:
            best = lab
    in_best = np.zeros((gh, gw), np.bool_)
    zb = np.empty(sizes[best], np.float64)
    m = 0
    if best > 0:
        for i in range(gh):
            for j in range(gw):
                if node_lab[i, j] == best:
                    in_best[i, j] = True
                    x, y, z = np.float64(pts[i, j, 0]), np.float64(pts[i, j, 1]), np.float64(pts[i, j, 2])
                    zb[m] = x * t2[0] + y * t2[1] + z * t2[2] + t2[3]
                    m += 1
    return sizes[best], in_best, zb[:m]


# --- highest point and hull -----------------------------------------------------------------------------------


@_jit
def highest(vidx, zall, lows, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):  # type: ignore[no-untyped-def]
    """Padded pixel of the highest point (base z) that survives, or -1.

    Candidates (the valid pixels vidx, raster order, base z zall from `deproject`) are taken in height bands
    (lo, done] for lo in `lows` (descending; -inf last), each in descending z (ties in raster order), until
    one survives: everything above it was checked.
    """
    n = len(vidx)
    done = np.inf
    for lo in lows:
        # Count (branch-free: vectorises), then fill (growing an array inside the loop would cost reference
        # counting per pixel).
        m = 0
        for t in range(n):
            m += (zall[t] > lo) & (zall[t] <= done)
        cand = np.empty(m, np.int64)
        zc = np.empty(m, np.float32)
        m = 0
        for t in range(n):
            z = zall[t]
            if z > lo and z <= done:
                cand[m] = vidx[t]
                zc[m] = -z
                m += 1
        order = np.argsort(zc, kind="mergesort")
        for o in order:
            p = cand[o]
            if survives_one(p, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):
                return p
        done = lo
    return -1


@_jit
def _best_survivor(
    cand, score, verdict, pf, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2
):  # type: ignore[no-untyped-def]
    """Index (into the hull's points) of the highest-scoring survivor among cand, or -1.

    The top `m` by score (not known rejected) are checked in order; if none survives, the next top 2m, ...
    """
    n = len(cand)
    m = 16
    while True:
        top_i = np.empty(m, np.int64)
        top_s = np.empty(m, np.float64)
        cnt = 0
        for t in range(n):
            c = cand[t]
            if verdict[c] == -1:
                continue
            s = score[t]
            if cnt < m:
                j = cnt
                cnt += 1
            elif s > top_s[m - 1]:
                j = m - 1
            else:
                continue
            while j > 0 and top_s[j - 1] < s:  # sorted descending; ties keep the earlier candidate first
                top_s[j] = top_s[j - 1]
                top_i[j] = top_i[j - 1]
                j -= 1
            top_s[j] = s
            top_i[j] = c
        if cnt == 0:
            return -1
        for t in range(cnt):
            c = top_i[t]
            if verdict[c] == 0:
                ok = survives_one(pf[c], thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2)
                verdict[c] = 1 if ok else -1
            if verdict[c] == 1:
                return c
        if cnt < m:
            return -1
        m *= 2


@_jit
def _beyond(P, a, b, cand, verdict):  # type: ignore[no-untyped-def]
    """Candidates strictly left of the directed line a -> b (not known rejected), with their distance score."""
    dx = P[b, 0] - P[a, 0]
    dy = P[b, 1] - P[a, 1]
    keep = np.empty(len(cand), np.int64)
    score = np.empty(len(cand), np.float64)
    m = 0
    for t in range(len(cand)):
        c = cand[t]
        if verdict[c] == -1:
            continue
        cr = dx * (P[c, 1] - P[a, 1]) - dy * (P[c, 0] - P[a, 0])
        if cr > 0:
            keep[m] = c
            score[m] = cr
            m += 1
    return keep[:m], score[:m]


@_jit
def hull_extreme(
    P, greatest, verdict, pf, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2
):  # type: ignore[no-untyped-def]
    """QuickHull's first step, survival evaluated lazily: the surviving point of least x (greatest: of greatest
    x), an index into P, or -1; verdicts (0 unknown, 1 survives, -1 rejected) go into verdict, for
    `hull_chain`. The two extremes can be searched at once (their lists are the two ends of the points; where
    they meet both write the same verdict).
    """
    score = P[:, 0] * (1.0 if greatest else -1.0)  # exact
    args = (thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2)
    return _best_survivor(np.arange(len(P)), score, verdict, pf, *args)


@_jit
def hull_chain(P, u0, v0, verdict, pf, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):  # type: ignore[no-untyped-def]
    """The hull's vertices strictly left of the directed line u0 -> v0, in order from u0 to v0 (indices into P).

    QuickHull with survival evaluated lazily: an edge's farthest point is searched in order of distance and
    the first survivor becomes a vertex; everything farther was checked and rejected. The two chains of
    `hull_extreme`'s two extremes hold disjoint candidates, so they can run at once (each writes only its own
    verdicts; the radial cache gets the same verdict whoever writes it).
    """
    args = (thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2)
    nxt = {u0: v0}
    c0, s0 = _beyond(P, u0, v0, np.arange(len(P)), verdict)
    stack_a = [u0]
    stack_b = [v0]
    stack_c = [c0]
    stack_s = [s0]
    while len(stack_a):
        u = stack_a.pop()
        v = stack_b.pop()
        cand = stack_c.pop()
        score = stack_s.pop()
        if len(cand) == 0:
            continue
        c = _best_survivor(cand, score, verdict, pf, *args)
        if c < 0:
            continue
        nxt[u] = c
        nxt[c] = v
        for e0, e1 in ((u, c), (c, v)):
            sc, ss = _beyond(P, e0, e1, cand, verdict)
            stack_a.append(e0)
            stack_b.append(e1)
            stack_c.append(sc)
            stack_s.append(ss)
    out = []
    i = nxt[u0]
    while i != v0:
        out.append(i)
        i = nxt[i]
    return np.array(out, np.int64)


@_jit
def base_xy(pf, X, Y, Z, T):  # type: ignore[no-untyped-def]
    """Base-frame (x, y) float64 of padded pixels pf, with T = T_base_cam (4, 4)."""
    out = np.empty((len(pf), 2), np.float64)
    for i in range(len(pf)):
        p = pf[i]
        x, y, z = np.float64(X[p]), np.float64(Y[p]), np.float64(Z[p])
        out[i, 0] = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        out[i, 1] = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
    return out


@_jit
def _inside_all_edges(hull, sign, bx, by):  # type: ignore[no-untyped-def]
    """Inside or on the convex polygon (either orientation, `sign` of its area): every edge's cross >= 0."""
    k = len(hull)
    for e in range(k):
        f = (e + 1) % k
        cr = (hull[f, 0] - hull[e, 0]) * (by - hull[e, 1]) - (hull[f, 1] - hull[e, 1]) * (bx - hull[e, 0])
        if sign * cr < 0:
            return False
    return True


@_jit
def outside_hull_survivor(
    interior, hull, T, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2
):  # type: ignore[no-untyped-def]
    """Whether a surviving node of the largest cluster's grid inside the band's interior lies outside the hull.

    interior: (H, W) uint8 (the image pixels farther than the band from the subject's boundary); hull (K, 2).
    A node is inside when every edge's cross product is >= 0 (as `_inside_convex`); a fan wedge search
    (O(log K)) settles the clear cases, the edge-by-edge test the ones within rounding of the boundary.
    """
    gh, gw = grid_in.shape
    k = len(hull)
    area2 = 0.0
    for e in range(k):
        f = (e + 1) % k
        area2 += hull[e, 0] * hull[f, 1] - hull[f, 0] * hull[e, 1]
    sign = 1.0 if area2 >= 0 else -1.0
    ccw = hull if sign > 0 else hull[::-1].copy()
    ox, oy = ccw[0, 0], ccw[0, 1]
    scale = 0.0
    for e in range(k):
        scale = max(scale, abs(ccw[e, 0] - ox) + abs(ccw[e, 1] - oy))
    margin = 1e-9 * scale * scale
    for i in range(gh):
        for j in range(gw):
            if not (grid_in[i, j] and interior[i * GRID, j * GRID] > 0):
                continue
            x, y, z = np.float64(grid_pts[i, j, 0]), np.float64(grid_pts[i, j, 1]), np.float64(grid_pts[i, j, 2])
            bx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
            by = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
            clear = False
            if k >= 3:
                px, py = bx - ox, by - oy
                lo, hi = 1, k - 1
                c_lo = (ccw[lo, 0] - ox) * py - (ccw[lo, 1] - oy) * px
                c_hi = (ccw[hi, 0] - ox) * py - (ccw[hi, 1] - oy) * px
                if c_lo > margin and c_hi < -margin:
                    while hi - lo > 1:  # the wedge v0, v_lo, v_hi holding the node
                        mid = (lo + hi) // 2
                        c = (ccw[mid, 0] - ox) * py - (ccw[mid, 1] - oy) * px
                        if c >= 0:
                            lo = mid
                        else:
                            hi = mid
                    ex, ey = ccw[hi, 0] - ccw[lo, 0], ccw[hi, 1] - ccw[lo, 1]
                    clear = ex * (by - ccw[lo, 1]) - ey * (bx - ccw[lo, 0]) > margin
            if clear or _inside_all_edges(hull, sign, bx, by):
                continue
            p = (i * GRID + PAD) * wp + j * GRID + PAD
            if survives_one(p, thr, X, Y, Z, R, A, rad, wp, r2, need, radius_m, kk, grid_pts, grid_in, eps2):
                return True
    return False


# --- the hull band --------------------------------------------------------------------------------------------


@_jit
def band(valid8, depth, band_px, jump_mm, y0, y1, x0, x1):  # type: ignore[no-untyped-def]
    """The numpy engine's `_band` (cv2 morphology) computed directly; exact (binary morphology).

    region = valid8 closed by a 3 x 3 square (dilation with 0 outside, erosion with 1 outside), then cleared at
    both pixels of every 4-neighbour depth jump > jump_mm between valid pixels; interior = region eroded by a
    (2 band_px + 1)^2 square with 0 outside the image. Returns (interior uint8 (H, W), padded indices of the
    valid pixels outside the interior, raster order).

    Only the window rows [y0, y1] x columns [x0, x1] (the valid pixels' bounding box) grown by
    2 is computed: the closing cannot reach farther, and everything outside is 0.
    """
    h, w = valid8.shape
    interior = np.zeros((h, w), np.uint8)
    if y1 < y0:
        return interior, np.empty(0, np.int64)
    wy0, wy1 = max(y0 - 2, 0), min(y1 + 3, h)
    wx0, wx1 = max(x0 - 2, 0), min(x1 + 3, w)
    hh, ww = wy1 - wy0, wx1 - wx0
    v = valid8[wy0:wy1, wx0:wx1]
    # 3 x 3 closing, separably: dilation (rows, then columns; nothing outside), erosion (likewise; outside the
    # image ignored). The window's own edges are not the image's: beyond them everything is 0.
    t = np.zeros((hh, ww), np.uint8)
    for i in range(hh):
        for j in range(ww):
            t[i, j] = (v[i, j] > 0) | (j > 0 and v[i, j - 1] > 0) | (j + 1 < ww and v[i, j + 1] > 0)
    dil = np.zeros((hh, ww), np.uint8)
    for i in range(hh):
        for j in range(ww):
            dil[i, j] = t[i, j] | (i > 0 and t[i - 1, j]) | (i + 1 < hh and t[i + 1, j])
    left_edge, right_edge = wx0 == 0, wx1 == w
    top_edge, bottom_edge = wy0 == 0, wy1 == h
    for i in range(hh):
        for j in range(ww):
            lft = dil[i, j - 1] if j > 0 else left_edge
            rgt = dil[i, j + 1] if j + 1 < ww else right_edge
            t[i, j] = dil[i, j] & lft & rgt
    region = np.zeros((hh, ww), np.uint8)
    for i in range(hh):
        for j in range(ww):
            up = t[i - 1, j] if i > 0 else top_edge
            dn = t[i + 1, j] if i + 1 < hh else bottom_edge
            region[i, j] = t[i, j] & up & dn
    d = depth[wy0:wy1, wx0:wx1]
    for i in range(hh):
        for j in range(ww):
            if not v[i, j]:
                continue
            d0 = np.int64(d[i, j])
            if j + 1 < ww and v[i, j + 1] and abs(np.int64(d[i, j + 1]) - d0) > jump_mm:
                region[i, j] = 0
                region[i, j + 1] = 0
            if i + 1 < hh and v[i + 1, j] and abs(np.int64(d[i + 1, j]) - d0) > jump_mm:
                region[i, j] = 0
                region[i + 1, j] = 0
    size = 2 * band_px + 1
    # Erosion by the square, separably: a pixel's row run, then its column run, of ones covering the window
    # (region is 0 beyond the window, and the image's outside counts as 0 here).
    rowok = np.zeros((hh, ww), np.uint8)
    for i in range(hh):
        run = 0
        for j in range(ww):
            run = run + 1 if region[i, j] else 0
            if run >= size:
                rowok[i, j - band_px] = 1
    for j in range(ww):
        run = 0
        for i in range(hh):
            run = run + 1 if rowok[i, j] else 0
            if run >= size:
                interior[wy0 + i - band_px, wx0 + j] = 1
    wp = w + 2 * PAD
    m = 0
    for i in range(wy0, wy1):
        for j in range(wx0, wx1):
            if valid8[i, j] and not interior[i, j]:
                m += 1
    out = np.empty(m, np.int64)
    m = 0
    for i in range(wy0, wy1):
        for j in range(wx0, wx1):
            if valid8[i, j] and not interior[i, j]:
                out[m] = (i + PAD) * wp + j + PAD
                m += 1
    return interior, out


# --- IR scaling (segmentation) --------------------------------------------------------------------------------


@_jit
def ir_clean_sample(ir, depth, near_mm, step):  # type: ignore[no-untyped-def]
    """One pass for `workspace_common.ir_to_u8`: the IR with the returns nearer than near_mm zeroed (a copy),
    whether any pixel is saturated (65535), and the histogram (int32, 65536 bins) and count of every step-th
    unsaturated value in raster order (numpy's ir[ir != 65535][::step])."""
    h, w = ir.shape
    out = np.empty((h, w), np.uint16)
    row_sat = np.zeros(h, np.int64)
    for i in range(h):  # branch-free: vectorises
        n_sat = 0
        for j in range(w):
            d = depth[i, j]
            v = np.uint16(0) if (d > 0) & (d < near_mm) else ir[i, j]
            out[i, j] = v
            n_sat += v == 65535
        row_sat[i] = n_sat
    hist = np.zeros(65536, np.int32)
    n = 0
    c = 0  # unsaturated pixels seen so far, modulo step: the next one is sampled when c == 0
    for i in range(h):
        if row_sat[i] == 0:  # the row's samples are evenly spaced
            for j in range((step - c) % step, w, step):
                hist[out[i, j]] += 1
                n += 1
            c = (c + w) % step
            continue
        for j in range(w):
            v = out[i, j]
            if v == 65535:
                continue
            if c == 0:
                hist[v] += 1
                n += 1
            c += 1
            if c == step:
                c = 0
    return out, hist, n, bool(row_sat.sum() > 0)


@_jit
def hist_kth(hist, k):  # type: ignore[no-untyped-def]
    """The k-th smallest (0-based) of the values counted in hist (bin = value); -1 past the last."""
    c = 0
    for v in range(len(hist)):
        c += hist[v]
        if c > k:
            return v
    return -1


@_jit
def ir_scale_u8(ir, alpha):  # type: ignore[no-untyped-def]
    """cv2.convertScaleAbs(ir, alpha=alpha) for uint16 ir (float32 product, rounded half to even, saturated),
    with saturated pixels (65535) set to 0."""
    h, w = ir.shape
    a = np.float32(alpha)
    out = np.empty((h, w), np.uint8)
    for i in range(h):
        for j in range(w):
            v = ir[i, j]
            x = np.rint(np.float32(v) * a)
            x = min(x, np.float32(255.0))
            out[i, j] = 0 if v == 65535 else np.uint8(x)
    return out


@_jit
def any_valid_depth(depth):  # type: ignore[no-untyped-def]
    """Whether any depth pixel carries a range (neither 0 nor 65535); stops at the first."""
    h, w = depth.shape
    for i in range(h):
        for j in range(w):
            d = depth[i, j]
            if d != 0 and d != 65535:
                return True
    return False
