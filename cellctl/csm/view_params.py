"""The orthographic camera model of CSM with six view parameters (paper 000, eqs 1-10), and flattening.

Model (eqs 1-10). A sample at nominal-world position r, relative to a local origin r0 (dr = r - r0, axes parallel
to the nominal world frame), appears in camera space at

    Xc = A11 dx + A12 dy + A13 dz + C5          A11 = C1^2 + C2^2 - C3^2 - C4^2,  A12 = 2 (C2 C3 + C1 C4),
    Yc = A21 dx + A22 dy + A23 dz + C6          A13 = 2 (C2 C4 - C1 C3),          A21 = 2 (C2 C3 - C1 C4),
                                                A22 = C1^2 - C2^2 + C3^2 - C4^2,  A23 = 2 (C3 C4 + C1 C2).

(C1..C4) is an unnormalised quaternion: with s = C1^2 + C2^2 + C3^2 + C4^2 the rows A1 / s, A2 / s are the
camera's X and Y axes in the nominal world frame, orthonormal, and s is the scale (pixels per metre at the
local origin). Their cross product r3 = (A1 x A2) / s^2 is the optical axis Z (pointing from the camera into the
scene for image x = column, y = row). C5, C6 are the camera-space position of the local origin.

Flattening (paper section II, Fig. 6; Gonzalez-Galvan, Skaar et al.). Derivation: a pinhole camera with focal
length f (px) and principal point p maps a point at camera coordinates (X, Y, Z) to x = p + f (X, Y) / Z. Write
the point relative to the local origin, whose depth along the optical axis is Z0: X = X0 + r1.dr,
Y = Y0 + r2.dr, Z = Z0 + r3.dr. Then

    (x - p) Z / Z0 = (f / Z0) (X0 + r1.dr, Y0 + r2.dr),

which is exactly the orthographic model above with s = f / Z0 and (C5, C6) = p + f (X0, Y0) / Z0. So the
"flattened" sample x_flat = p + (x - p) Z_i / Z0, with Z_i = Z0 + r3.dr_i (the paper's X_ci Z_i / Z0 with image
coordinates taken about the principal point), is what an orthographic camera at the local origin's depth would
have seen; the orthographic fit to flattened samples is a perspective fit without knowing f. Z_i needs the
optical axis, which comes from the current view parameters, so fitting and flattening alternate (a fixed point
reached in two or three rounds). Z0 is an estimate of the camera's distance to the local origin; an error in it
only rescales the (small) perspective correction, and the weighting keeps the model local where it matters.

Inverting the flattening gives the model's prediction of a raw pixel, x = p + (x_flat - p) Z0 / Z, i.e. a
pinhole with the fitted pose. For 3D location the same relation is linear in dr:
A dr + C56 - p = (x - p)(1 + r3.dr / Z0), i.e. [A - (x - p) r3^T / Z0] dr = x - C56: two linear equations
per camera (see `locate_linear`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import leastsq

from cellctl.vision._jit import njit

FloatArray = NDArray[np.float64]


def _lm(fun: Any, jac: Any, x0: FloatArray, max_nfev: int) -> FloatArray:
    """Levenberg-Marquardt (MINPACK's lmder) to xtol = ftol = 1e-12: what `least_squares(fun, x0, jac=jac,
    method="lm", xtol=1e-12, ftol=1e-12, max_nfev=max_nfev)` computes (its "lm" method calls the same lmder with
    these arguments, gtol 1e-8, diag None), the same floats, without its ~1 ms of checks and wrapping per call
    (a CSM fit is four such calls; `matching.linearise` pays one fit per aim point).
    """
    x, *_ = leastsq(fun, x0, Dfun=jac, full_output=True, ftol=1e-12, xtol=1e-12, gtol=1e-8, maxfev=max_nfev)
    return np.asarray(x, dtype=float)


@dataclass(frozen=True)
class ViewParams:
    """Six view parameters of one camera about a local origin, plus the flattening they were fitted with.

    Attributes:
        c: (C1, ..., C6); C1..C4 an unnormalised quaternion, C5, C6 pixels of the local origin.
        origin_m: the local origin in the nominal world frame, m.
        z0_m: depth of the local origin along the optical axis used for flattening (None: pure orthographic).
        principal_px: principal point used for flattening, px.
        rms_px: weighted rms residual of the fit, raw pixels.
        n_samples: samples with non-zero weight in the fit.
    """

    c: tuple[float, float, float, float, float, float]
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    z0_m: float | None = None
    principal_px: tuple[float, float] = (0.0, 0.0)
    rms_px: float = 0.0
    n_samples: int = 0

    @property
    def scale_px_per_m(self) -> float:
        """s = C1^2 + C2^2 + C3^2 + C4^2: image scale at the local origin."""
        return float(sum(v * v for v in self.c[:4]))

    @property
    def A(self) -> FloatArray:
        """The 2x3 linear part (A11..A23) of eqs 1-2."""
        return view_matrix(np.asarray(self.c, dtype=float))[:, :3]

    @property
    def rotation(self) -> FloatArray:
        """Camera axes (rows X, Y, Z) in the nominal world frame, 3x3 orthonormal."""
        return rotation_of(np.asarray(self.c, dtype=float))

    @property
    def optical_axis(self) -> FloatArray:
        """Unit optical axis Z in the nominal world frame (into the scene)."""
        return self.rotation[2]

    def project(self, xyz: FloatArray) -> FloatArray:
        """Raw camera-space positions (N, 2) the model predicts for nominal-world points (N, 3)."""
        pts = np.atleast_2d(np.asarray(xyz, dtype=float))
        d = pts - np.asarray(self.origin_m)
        flat = project_ortho(np.asarray(self.c, dtype=float), d)
        if self.z0_m is None:
            return flat
        p = np.asarray(self.principal_px)
        z = self.z0_m + d @ self.optical_axis
        return p + (flat - p) * (self.z0_m / z)[:, None]

    def summary(self) -> dict[str, object]:
        """Plain data for logs and MCAP."""
        return {
            "c": [round(v, 6) for v in self.c],
            "origin_m": [round(v, 6) for v in self.origin_m],
            "z0_m": self.z0_m,
            "principal_px": list(self.principal_px),
            "rms_px": round(self.rms_px, 4),
            "n_samples": self.n_samples,
            "scale_px_per_m": round(self.scale_px_per_m, 3),
        }


def view_matrix(c: FloatArray) -> FloatArray:
    """The 2x4 matrix [A | (C5, C6)] of eqs 1-10 for view parameters c (6,)."""
    c1, c2, c3, c4, c5, c6 = (float(v) for v in c)
    return np.array(
        [
            [c1 * c1 + c2 * c2 - c3 * c3 - c4 * c4, 2 * (c2 * c3 + c1 * c4), 2 * (c2 * c4 - c1 * c3), c5],
            [2 * (c2 * c3 - c1 * c4), c1 * c1 - c2 * c2 + c3 * c3 - c4 * c4, 2 * (c3 * c4 + c1 * c2), c6],
        ]
    )


def rotation_of(c: FloatArray) -> FloatArray:
    """Camera axes (rows) in the world frame from C1..C4; the third row completes a right-handed frame."""
    M = view_matrix(c)[:, :3]
    s = float(np.sum(np.asarray(c[:4], dtype=float) ** 2))
    if s <= 0.0:
        raise ValueError("view parameters C1..C4 are all zero")
    r1, r2 = M[0] / s, M[1] / s
    return np.array([r1, r2, _cross(r1, r2)])


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a x b of two 3-vectors: the products and differences of `np.cross` in its order (the same floats), without
    its axis handling (~0.1 ms a call; the CSM fits call it a few hundred times each)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def view_params_from_rotation(R_cam_world: FloatArray, scale_px_per_m: float, c5: float, c6: float) -> FloatArray:
    """View parameters (6,) for a camera whose axes (rows of R) are given in the world frame.

    The paper's matrix is R(q)^T of the usual unit-quaternion rotation R(q), q = (w, x, y, z) = (C1..C4) / sqrt(s).
    """
    R = np.asarray(R_cam_world, dtype=float).T  # R(q)
    q = _quat_from_matrix(R)
    return np.concatenate([q * math.sqrt(scale_px_per_m), [c5, c6]])


def _quat_from_matrix(R: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method: largest pivot for stability)."""
    tr = float(np.trace(R))
    cands = [tr, R[0, 0], R[1, 1], R[2, 2]]
    i = int(np.argmax(cands))
    if i == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    elif i == 1:
        x = math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0)) / 2
        q = [(R[2, 1] - R[1, 2]) / (4 * x), x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x)]
    elif i == 2:
        y = math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0)) / 2
        q = [(R[0, 2] - R[2, 0]) / (4 * y), (R[0, 1] + R[1, 0]) / (4 * y), y, (R[1, 2] + R[2, 1]) / (4 * y)]
    else:
        z = math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0)) / 2
        q = [(R[1, 0] - R[0, 1]) / (4 * z), (R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z), z]
    qa = np.array(q)
    return qa / np.linalg.norm(qa)


def project_ortho(c: FloatArray, dxyz: FloatArray) -> FloatArray:
    """Eqs 1-2: camera-space positions (N, 2) of points (N, 3) relative to the local origin."""
    M = view_matrix(c)
    d = np.atleast_2d(np.asarray(dxyz, dtype=float))
    return d @ M[:, :3].T + M[:, 3]


def jacobian_ortho(c: FloatArray, dxyz: FloatArray) -> FloatArray:
    """d(Xc, Yc)/d(C1..C6) for each point: (N, 2, 6)."""
    c1, c2, c3, c4 = (float(v) for v in c[:4])
    d = np.atleast_2d(np.asarray(dxyz, dtype=float))
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    n = d.shape[0]
    J = np.zeros((n, 2, 6))
    # Xc = (c1^2 + c2^2 - c3^2 - c4^2) dx + 2 (c2 c3 + c1 c4) dy + 2 (c2 c4 - c1 c3) dz + c5
    J[:, 0, 0] = 2 * (c1 * dx + c4 * dy - c3 * dz)
    J[:, 0, 1] = J[:, 1, 2] = 2 * (c2 * dx + c3 * dy + c4 * dz)  # the same derivative in both rows
    J[:, 0, 2] = 2 * (-c3 * dx + c2 * dy - c1 * dz)
    J[:, 0, 3] = J[:, 1, 0] = 2 * (-c4 * dx + c1 * dy + c2 * dz)
    J[:, 0, 4] = 1.0
    # Yc = 2 (c2 c3 - c1 c4) dx + (c1^2 - c2^2 + c3^2 - c4^2) dy + 2 (c3 c4 + c1 c2) dz + c6
    J[:, 1, 1] = 2 * (c3 * dx - c2 * dy + c1 * dz)
    J[:, 1, 3] = 2 * (-c1 * dx - c4 * dy + c3 * dz)
    J[:, 1, 5] = 1.0
    return J


def _check_samples(xyz: FloatArray, xy: FloatArray, weights: FloatArray | None) -> tuple[FloatArray, ...]:
    pts = np.asarray(xyz, dtype=float)
    pix = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {pts.shape}")
    if pix.shape != (pts.shape[0], 2):
        raise ValueError(f"xy must be (N, 2) matching xyz (N={pts.shape[0]}), got shape {pix.shape}")
    w = np.ones(pts.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (pts.shape[0],):
        raise ValueError(f"weights must be (N,) with N={pts.shape[0]}, got shape {w.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(pix)) and np.all(np.isfinite(w))):
        raise ValueError("samples and weights must be finite")
    if np.any(w < 0):
        raise ValueError("weights must be non-negative")
    return pts, pix, w


def initial_view_params(dxyz: FloatArray, xy: FloatArray, weights: FloatArray) -> FloatArray:
    """A starting guess: weighted affine fit, then the nearest scaled rotation (polar decomposition).

    Raises:
        ValueError: the weighted samples do not span 3D (fewer than 4 non-coplanar points).
    """
    sw = np.sqrt(weights)
    G = np.hstack([dxyz, np.ones((dxyz.shape[0], 1))]) * sw[:, None]
    if np.linalg.matrix_rank(G, tol=1e-9 * max(1.0, float(np.abs(G).max()))) < 4:
        raise ValueError("samples do not span three dimensions; cannot estimate view parameters")
    sol, *_ = np.linalg.lstsq(G, xy * sw[:, None], rcond=None)
    M = sol[:3].T  # 2x3, approximately s * [r1; r2]
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    s = float(np.mean(S))
    R2 = U @ Vt  # nearest 2x3 with orthonormal rows
    R = np.vstack([R2, np.cross(R2[0], R2[1])])
    return view_params_from_rotation(R, s, float(sol[3, 0]), float(sol[3, 1]))


def estimate_view_params(
    xyz: FloatArray,
    xy: FloatArray,
    weights: FloatArray | None,
    origin: FloatArray,
    initial: ViewParams | FloatArray | None = None,
) -> ViewParams:
    """Weighted nonlinear least squares for the six view parameters of eqs 1-10 (no flattening).

    Args:
        xyz: nominal-world sample positions (N, 3), m.
        xy: their camera-space positions (N, 2), px (already flattened if flattening is wanted).
        weights: per-sample weights (N,), non-negative; None for equal weights.
        origin: local origin (3,), m.
        initial: starting view parameters (e.g. the previous fit); default from a linear fit.

    Raises:
        ValueError: bad shapes, non-finite values, fewer than 4 weighted samples or coplanar samples.
    """
    pts, pix, w = _check_samples(xyz, xy, weights)
    o = np.asarray(origin, dtype=float).reshape(3)
    used = w > 0
    if int(used.sum()) < 4:
        raise ValueError(f"need at least 4 samples with non-zero weight, got {int(used.sum())}")
    d, pix, w = pts[used] - o, pix[used], w[used]
    w = w / w.max()
    if initial is None:
        c0 = initial_view_params(d, pix, w)
    else:
        c0 = np.asarray(initial.c if isinstance(initial, ViewParams) else initial, dtype=float).copy()
        if isinstance(initial, ViewParams):
            # The same camera about another origin: only C5, C6 move.
            shift = o - np.asarray(initial.origin_m)
            c0[4:] = project_ortho(c0, shift[None, :])[0]
    sw = np.sqrt(w)
    # The residuals and their Jacobian compiled (`_k_ortho_residual`, `_k_ortho_jacobian`): MINPACK calls them
    # ten to twenty times a fit, and the numpy forms cost ~50 us a call in small-array overhead.
    dc, pc, swc = (np.ascontiguousarray(v, dtype=np.float64) for v in (d, pix, sw))

    def fun(c: FloatArray) -> FloatArray:
        return _k_ortho_residual(np.asarray(c, dtype=np.float64), dc, pc, swc)  # type: ignore[no-any-return]

    def jac(c: FloatArray) -> FloatArray:
        return _k_ortho_jacobian(np.asarray(c, dtype=np.float64), dc, swc)  # type: ignore[no-any-return]

    c = _lm(fun, jac, c0, 200)
    r = project_ortho(c, d) - pix
    rms = math.sqrt(float(np.sum(w * np.sum(r * r, axis=1)) / float(np.sum(w))))
    return ViewParams(c=tuple(float(v) for v in c), origin_m=tuple(float(v) for v in o), rms_px=rms, n_samples=len(w))  # type: ignore[arg-type]


def flatten(
    xyz: FloatArray, xy: FloatArray, origin: FloatArray, optical_axis: FloatArray, z0_m: float, principal_px: FloatArray
) -> FloatArray:
    """Flattened camera-space samples x_flat = p + (x - p) Z_i / Z0 with Z_i = Z0 + axis.(r_i - r0).

    Raises:
        ValueError: a sample lies behind the camera for this Z0 and axis.
    """
    d = np.atleast_2d(np.asarray(xyz, dtype=float)) - np.asarray(origin, dtype=float)
    z = z0_m + d @ np.asarray(optical_axis, dtype=float)
    if np.any(z <= 0.0):
        raise ValueError("a sample lies behind the camera for this Z0; Z0 is too small")
    p = np.asarray(principal_px, dtype=float)
    return p + (np.asarray(xy, dtype=float) - p) * (z / z0_m)[:, None]


def estimate_view_params_flattened(
    xyz: FloatArray,
    xy: FloatArray,
    weights: FloatArray | None,
    origin: FloatArray,
    z0_m: float,
    principal_px: FloatArray,
    initial: ViewParams | None = None,
    rounds: int = 4,
    tol_px: float = 1e-4,
) -> ViewParams:
    """View parameters from samples flattened about `origin`: fit, flatten with the fitted axis, refit.

    Args:
        xyz: nominal-world sample positions (N, 3), m.
        xy: raw camera-space positions (N, 2), px.
        weights: per-sample weights (N,) or None.
        origin: local origin (3,), m.
        z0_m: estimated depth of the local origin along the optical axis, m (> 0).
        principal_px: estimated principal point (2,), px.
        initial: starting view parameters.
        rounds: at most this many flatten-and-refit rounds.
        tol_px: stop when the flattened samples move less than this.

    Raises:
        ValueError: as `estimate_view_params`, or z0_m not positive.
    """
    if not z0_m > 0.0:
        raise ValueError(f"z0_m must be positive, got {z0_m}")
    pts, pix, w = _check_samples(xyz, xy, weights)
    p = np.asarray(principal_px, dtype=float).reshape(2)
    view = estimate_view_params(pts, pix, w, origin, initial)
    flat_prev = pix
    for _ in range(rounds):
        flat = flatten(pts, pix, origin, view.optical_axis, z0_m, p)
        view = estimate_view_params(pts, flat, w, origin, view)
        moved = float(np.abs(flat - flat_prev).max())
        flat_prev = flat
        if moved < tol_px:
            break
    out = ViewParams(
        c=view.c, origin_m=view.origin_m, z0_m=float(z0_m), principal_px=(float(p[0]), float(p[1])), n_samples=0
    )
    # Report the residual in raw pixels (what the camera saw), weighted like the fit.
    used = w > 0
    r = out.project(pts[used]) - pix[used]
    wu = w[used]
    rms = math.sqrt(float(np.sum(wu * np.sum(r * r, axis=1)) / float(np.sum(wu))))
    return ViewParams(
        c=out.c, origin_m=out.origin_m, z0_m=out.z0_m, principal_px=out.principal_px, rms_px=rms, n_samples=len(wu)
    )


def locate_linear(views: list[ViewParams], xy: FloatArray) -> tuple[FloatArray, FloatArray]:
    """3D points from two or more cameras' models, vectorised over M targets.

    Each camera contributes [A - (x - p) r3^T / Z0] dr = x - C56 (see the module docstring), linear in the
    offset dr from that camera's local origin; all views must share one origin.

    Args:
        views: K view parameter sets with the same origin.
        xy: raw camera-space targets (K, M, 2); NaN where a camera did not see a target.

    Returns:
        (xyz (M, 3), cameras_used (M,)): NaN rows where fewer than two cameras saw the target.
    """
    obs = np.asarray(xy, dtype=float)
    K, M = obs.shape[0], obs.shape[1]
    if len(views) != K:
        raise ValueError(f"{len(views)} views but observations for {K} cameras")
    o = np.asarray(views[0].origin_m)
    for v in views[1:]:
        if not np.allclose(v.origin_m, o, atol=1e-12):
            raise ValueError("all views must share one local origin")
    H = np.zeros((M, 3, 3))
    b = np.zeros((M, 3))
    seen = np.zeros(M, dtype=int)
    for k, v in enumerate(views):
        W = view_matrix(np.asarray(v.c, dtype=float))
        A, c56 = W[:, :3], W[:, 3]
        x = obs[k]
        ok = np.all(np.isfinite(x), axis=1)
        x0 = np.where(ok[:, None], x, 0.0)
        if v.z0_m is None:
            L = np.broadcast_to(A, (M, 2, 3))
        else:
            p = np.asarray(v.principal_px)
            L = A[None] - (x0 - p)[:, :, None] * (v.optical_axis / v.z0_m)[None, None, :]
        rhs = x0 - c56
        m = ok.astype(float)
        H += np.einsum("mij,mik->mjk", L, L) * m[:, None, None]
        b += np.einsum("mij,mi->mj", L, rhs) * m[:, None]
        seen += ok
    out = np.full((M, 3), np.nan)
    good = seen >= 2
    if np.any(good):
        out[good] = np.linalg.solve(H[good], b[good][:, :, None])[:, :, 0] + o
    return out, seen


def project_perspective(c: FloatArray, inv_z0: float, dxyz: FloatArray, principal_px: FloatArray) -> FloatArray:
    """The flattened model read back as raw pixels: x = p + (A dr + C56 - p) / (1 + r3.dr / Z0).

    Parameterised by 1 / Z0 so that 0 is the pure orthographic model of eqs 1-2.
    """
    d = np.atleast_2d(np.asarray(dxyz, dtype=float))
    flat = project_ortho(c, d)
    p = np.asarray(principal_px, dtype=float)
    return p + (flat - p) / (1.0 + inv_z0 * (d @ rotation_of(c)[2]))[:, None]


def _axis_and_jacobian(c: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Optical axis r3 (3,) from C1..C4 and d r3 / d(C1..C4) (3, 4).

    r3 = m3 / s with m3 = (2 (C2 C4 + C1 C3), 2 (C3 C4 - C1 C2), C1^2 - C2^2 - C3^2 + C4^2) (the third row of
    the rotation whose first two rows eqs 3-10 give), s = C1^2 + C2^2 + C3^2 + C4^2.
    """
    c1, c2, c3, c4 = (float(v) for v in c[:4])
    s = c1 * c1 + c2 * c2 + c3 * c3 + c4 * c4
    m3 = np.array([2 * (c2 * c4 + c1 * c3), 2 * (c3 * c4 - c1 * c2), c1 * c1 - c2 * c2 - c3 * c3 + c4 * c4])
    dm = 2.0 * np.array([[c3, c4, c1, c2], [-c2, -c1, c4, c3], [c1, -c2, -c3, c4]])
    J = dm / s - np.outer(m3, 2.0 * np.array([c1, c2, c3, c4])) / (s * s)
    return m3 / s, J


def jacobian_perspective(c: FloatArray, inv_z0: float, dxyz: FloatArray, principal_px: FloatArray) -> FloatArray:
    """d(x, y)/d(C1..C6, 1/Z0) of `project_perspective`: (N, 2, 7)."""
    d = np.atleast_2d(np.asarray(dxyz, dtype=float))
    p = np.asarray(principal_px, dtype=float)
    flat = project_ortho(c, d)
    r3, dr3 = _axis_and_jacobian(c)
    depth = d @ r3  # (N,)
    D = 1.0 + inv_z0 * depth
    J = np.zeros((d.shape[0], 2, 7))
    Jf = jacobian_ortho(c, d)  # (N, 2, 6)
    ddepth = d @ dr3  # (N, 4): d depth / d C1..C4
    rel = (flat - p) / (D * D)[:, None]  # (N, 2)
    J[:, :, :6] = Jf / D[:, None, None]
    J[:, :, :4] -= rel[:, :, None] * (inv_z0 * ddepth)[:, None, :]
    J[:, :, 6] = -rel * depth[:, None]
    return J


def estimate_view_params_z0(
    xyz: FloatArray,
    xy: FloatArray,
    weights: FloatArray | None,
    origin: FloatArray,
    z0_m: float,
    principal_px: FloatArray,
    initial: ViewParams | None = None,
    z0_bounds_m: tuple[float, float] = (0.3, 30.0),
    z0_sigma_rel: float = 0.25,
    pixel_sigma_px: float = 0.3,
    principal_sigma_px: float | None = None,
) -> ViewParams:
    """Flattened view parameters with the flattening depth Z0 estimated from the samples as well.

    The perspective the flattening removes is itself a signal: over samples spread in depth, a wrong Z0 leaves a
    residual that grows with the spread. So Z0 joins C1..C6 in one weighted least-squares fit on the raw pixels
    (7 parameters, `project_perspective`), started from the flattened fit at the given Z0, or, when `initial` is
    such a fit of the same camera about another origin (the solver's previous one), from that model itself. The
    given Z0 is also a prior (relative sigma `z0_sigma_rel` on 1 / Z0): samples with little depth spread hardly
    constrain Z0, and an unconstrained Z0 then wanders and spoils extrapolation to the target. If the estimate
    still leaves the bounds, the given Z0 is kept.

    Args:
        xyz, xy, weights, origin, principal_px, initial: as `estimate_view_params_flattened`.
        z0_m: prior estimate of Z0, m (the layout's camera distance).
        z0_bounds_m: plausible range for Z0, m.
        z0_sigma_rel: relative uncertainty of the prior.
        pixel_sigma_px: assumed pixel noise, which sets the prior's weight against the samples.
        principal_sigma_px: if given, the principal point is estimated too, with the given one as a prior of
            this sigma (px): flattening is about the principal point, and an error in it leaves a model error
            linear in depth that a scalar Z0 cannot absorb.

    Raises:
        ValueError: as `estimate_view_params`.
    """
    pts, pix, w = _check_samples(xyz, xy, weights)
    o = np.asarray(origin, dtype=float).reshape(3)
    p = np.asarray(principal_px, dtype=float).reshape(2)
    used = w > 0
    d, pu, wu = pts[used] - o, pix[used], w[used] / w[used].max()
    sw = np.sqrt(wu)

    inv_prior = 1.0 / float(z0_m)
    prior_scale = pixel_sigma_px / (z0_sigma_rel * inv_prior)

    fit_pp = principal_sigma_px is not None
    dc, puc, swc = (np.ascontiguousarray(v, dtype=np.float64) for v in (d, pu, sw))

    # Compiled (`_k_perspective_*`): MINPACK calls these tens of times a fit. With the principal point (x[7:9])
    # two more columns and its prior's two rows, of weight pixel_sigma / principal_sigma.
    pp_scale = pixel_sigma_px / principal_sigma_px if principal_sigma_px is not None else 0.0

    def fun(x: FloatArray) -> FloatArray:
        xa = np.asarray(x, dtype=np.float64)
        if not fit_pp:
            return _k_perspective_residual(xa, dc, puc, swc, p, prior_scale, inv_prior)  # type: ignore[no-any-return]
        return _k_perspective_pp_residual(xa, dc, puc, swc, p, prior_scale, inv_prior, pp_scale)  # type: ignore[no-any-return]

    def jac(x: FloatArray) -> FloatArray:
        xa = np.asarray(x, dtype=np.float64)
        if not fit_pp:
            return _k_perspective_jacobian(xa, dc, swc, p, prior_scale)  # type: ignore[no-any-return]
        return _k_perspective_pp_jacobian(xa, dc, swc, prior_scale, pp_scale)  # type: ignore[no-any-return]

    def rms_of(x: FloatArray) -> float:
        r = project_perspective(x[:6], float(x[6]), d, x[7:9] if fit_pp else p) - pu
        return math.sqrt(float(np.sum(wu * np.sum(r * r, axis=1)) / float(np.sum(wu))))

    def view_of(x: FloatArray, rms: float) -> ViewParams:
        pp = x[7:9] if fit_pp else p
        return ViewParams(
            c=tuple(float(v) for v in x[:6]),  # type: ignore[arg-type]
            origin_m=tuple(float(v) for v in o),  # type: ignore[arg-type]
            z0_m=1.0 / float(x[6]),
            principal_px=(float(pp[0]), float(pp[1])),
            rms_px=rms,
            n_samples=len(wu),
        )

    in_bounds = (1.0 / z0_bounds_m[1], 1.0 / z0_bounds_m[0])
    warm = _warm_start(initial, o, p, fit_pp, z0_bounds_m)
    if warm is not None:
        # The same camera fitted about another origin (the solver's previous fit): the joint fit starts from that
        # model itself, re-expressed about this origin, instead of from the flattened start below (three more
        # MINPACK fits: 3/4 of a CSM fit's time). Both starts end at the same minimum (over 144 models of the
        # speed bench's default groups the maps agree within 3e-6 px, the principal points within 1e-4 px, the
        # residuals within 4e-9 px, and no fit took the fallbacks below). If the fit leaves the bounds or fits
        # worse than the model it started from, it is redone from the flattened start.
        x = _lm(fun, jac, warm, 600)
        if in_bounds[0] < float(x[6]) < in_bounds[1]:
            rms = rms_of(x)
            if rms <= rms_of(warm):
                return view_of(x, rms)
    z_start = z0_m
    if initial is not None and initial.z0_m is not None:
        # The same camera about another origin: its depth moves with the origin along the optical axis.
        z_init = initial.z0_m + float(initial.optical_axis @ (o - np.asarray(initial.origin_m)))
        if z0_bounds_m[0] < z_init < z0_bounds_m[1]:
            z_start = z_init
    # Two flatten-and-refit rounds give a start close enough for the joint fit below.
    start = estimate_view_params_flattened(pts, pix, w, o, z_start, p, initial, rounds=2)
    x0 = np.concatenate([np.asarray(start.c), [1.0 / float(start.z0_m)]])  # type: ignore[arg-type]
    if fit_pp:
        x0 = np.concatenate([x0, p])
    x = _lm(fun, jac, x0, 600)
    if not (in_bounds[0] < float(x[6]) < in_bounds[1]):
        return start
    rms = rms_of(x)
    if rms > start.rms_px:
        return start
    return view_of(x, rms)


def _warm_start(
    initial: ViewParams | None, o: FloatArray, p: FloatArray, fit_pp: bool, z0_bounds_m: tuple[float, float]
) -> FloatArray | None:
    """The joint fit's parameters (C1..C6, 1 / Z0[, principal point]) of `initial`'s pinhole about origin o: the
    same camera model (x = p + f (X, Y) / Z with f = s Z0), its depth moved along the optical axis, its scale
    s = f / Z0 with it, C5, C6 the new origin's pixel. None when `initial` is not such a model (no Z0, a
    principal point other than the fixed one, a depth out of bounds)."""
    if initial is None or initial.z0_m is None:
        return None
    if not fit_pp and tuple(initial.principal_px) != (float(p[0]), float(p[1])):
        return None
    z_new = initial.z0_m + float(initial.optical_axis @ (o - np.asarray(initial.origin_m)))
    if not (z0_bounds_m[0] < z_new < z0_bounds_m[1]):
        return None
    q = np.asarray(initial.c[:4], dtype=float) * math.sqrt(initial.z0_m / z_new)
    c56 = initial.project(o[None, :])[0]
    x0 = np.concatenate([q, c56, [1.0 / z_new]])
    return np.concatenate([x0, np.asarray(initial.principal_px, dtype=float)]) if fit_pp else x0


# ---------------------------------------------------------------------------------------------------------------
# Compiled residuals and Jacobians of the fits MINPACK iterates (`estimate_view_params`, and
# `estimate_view_params_z0` with a fixed or an estimated principal point): the same formulas as `project_ortho`,
# `jacobian_ortho`, `project_perspective` and `jacobian_perspective` (tests compare them), as loops over the
# samples; the principal point's columns are d x / d p = 1 - 1 / D per image axis. The numpy forms reach their
# products through BLAS (d @ M.T), whose summation may fuse multiply and add: the compiled values agree to the
# last bits, not bit for bit, and the fits to ~1e-12 of their parameters.
# ---------------------------------------------------------------------------------------------------------------


@njit
def _k_view_rows(c: FloatArray) -> tuple[float, float, float, float, float, float]:
    """A11..A13, A21..A23 of `view_matrix`."""
    c1, c2, c3, c4 = c[0], c[1], c[2], c[3]
    return (
        c1 * c1 + c2 * c2 - c3 * c3 - c4 * c4,
        2 * (c2 * c3 + c1 * c4),
        2 * (c2 * c4 - c1 * c3),
        2 * (c2 * c3 - c1 * c4),
        c1 * c1 - c2 * c2 + c3 * c3 - c4 * c4,
        2 * (c3 * c4 + c1 * c2),
    )


@njit
def _k_ortho_residual(c: FloatArray, d: FloatArray, pix: FloatArray, sw: FloatArray) -> FloatArray:
    """((project_ortho(c, d) - pix) * sw[:, None]).ravel()."""
    a11, a12, a13, a21, a22, a23 = _k_view_rows(c)
    n = d.shape[0]
    out = np.empty(2 * n)
    for k in range(n):
        x = d[k, 0] * a11 + d[k, 1] * a12 + d[k, 2] * a13 + c[4]
        y = d[k, 0] * a21 + d[k, 1] * a22 + d[k, 2] * a23 + c[5]
        out[2 * k] = (x - pix[k, 0]) * sw[k]
        out[2 * k + 1] = (y - pix[k, 1]) * sw[k]
    return out


@njit
def _k_ortho_rows(c: FloatArray, dx: float, dy: float, dz: float, J: FloatArray, row: int, scale: float) -> None:
    """`jacobian_ortho`'s two rows for one sample, times `scale`, into J[row], J[row + 1] (columns 0-5)."""
    c1, c2, c3, c4 = c[0], c[1], c[2], c[3]
    j00 = 2 * (c1 * dx + c4 * dy - c3 * dz)
    j01 = 2 * (c2 * dx + c3 * dy + c4 * dz)
    j02 = 2 * (-c3 * dx + c2 * dy - c1 * dz)
    j03 = 2 * (-c4 * dx + c1 * dy + c2 * dz)
    J[row, 0] = j00 * scale
    J[row, 1] = j01 * scale
    J[row, 2] = j02 * scale
    J[row, 3] = j03 * scale
    J[row, 4] = scale
    J[row, 5] = 0.0
    J[row + 1, 0] = j03 * scale
    J[row + 1, 1] = 2 * (c3 * dx - c2 * dy + c1 * dz) * scale
    J[row + 1, 2] = j01 * scale
    J[row + 1, 3] = 2 * (-c1 * dx - c4 * dy + c3 * dz) * scale
    J[row + 1, 4] = 0.0
    J[row + 1, 5] = scale


@njit
def _k_ortho_jacobian(c: FloatArray, d: FloatArray, sw: FloatArray) -> FloatArray:
    """(jacobian_ortho(c, d) * sw[:, None, None]).reshape(-1, 6)."""
    n = d.shape[0]
    J = np.empty((2 * n, 6))
    for k in range(n):
        _k_ortho_rows(c, d[k, 0], d[k, 1], d[k, 2], J, 2 * k, sw[k])
    return J


@njit
def _k_perspective_fill_residual(
    x: FloatArray, d: FloatArray, pu: FloatArray, sw: FloatArray, px: float, py: float, out: FloatArray
) -> None:
    """The samples' residuals of `project_perspective` about the principal point (px, py), into out[: 2 n]."""
    a11, a12, a13, a21, a22, a23 = _k_view_rows(x)
    c1, c2, c3, c4 = x[0], x[1], x[2], x[3]
    s = c1 * c1 + c2 * c2 + c3 * c3 + c4 * c4  # `rotation_of`: the axis as the cross product of the rows / s
    r1x, r1y, r1z = a11 / s, a12 / s, a13 / s
    r2x, r2y, r2z = a21 / s, a22 / s, a23 / s
    r3x = r1y * r2z - r1z * r2y
    r3y = r1z * r2x - r1x * r2z
    r3z = r1x * r2y - r1y * r2x
    inv_z0 = x[6]
    for k in range(d.shape[0]):
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        fx = dx * a11 + dy * a12 + dz * a13 + x[4]
        fy = dx * a21 + dy * a22 + dz * a23 + x[5]
        D = 1.0 + inv_z0 * (dx * r3x + dy * r3y + dz * r3z)
        out[2 * k] = ((px + (fx - px) / D) - pu[k, 0]) * sw[k]
        out[2 * k + 1] = ((py + (fy - py) / D) - pu[k, 1]) * sw[k]


@njit
def _k_perspective_residual(
    x: FloatArray, d: FloatArray, pu: FloatArray, sw: FloatArray, p: FloatArray, prior_scale: float, inv_prior: float
) -> FloatArray:
    """`estimate_view_params_z0`'s residuals (fixed principal point): the samples', then the 1 / Z0 prior's."""
    n = d.shape[0]
    out = np.empty(2 * n + 1)
    _k_perspective_fill_residual(x, d, pu, sw, p[0], p[1], out)
    out[2 * n] = prior_scale * (x[6] - inv_prior)
    return out


@njit
def _k_perspective_pp_residual(
    x: FloatArray,
    d: FloatArray,
    pu: FloatArray,
    sw: FloatArray,
    p: FloatArray,
    prior_scale: float,
    inv_prior: float,
    pp_scale: float,
) -> FloatArray:
    """`estimate_view_params_z0`'s residuals with the principal point x[7:9] estimated: the samples', the 1 / Z0
    prior's, then the principal point prior's (about p, weight pp_scale)."""
    n = d.shape[0]
    out = np.empty(2 * n + 3)
    _k_perspective_fill_residual(x, d, pu, sw, x[7], x[8], out)
    out[2 * n] = prior_scale * (x[6] - inv_prior)
    out[2 * n + 1] = (x[7] - p[0]) * pp_scale
    out[2 * n + 2] = (x[8] - p[1]) * pp_scale
    return out


@njit
def _k_perspective_fill_jacobian(
    x: FloatArray, d: FloatArray, sw: FloatArray, px: float, py: float, J: FloatArray
) -> None:
    """`jacobian_perspective` about the principal point (px, py) times the sample weights, into J[: 2 n, :7]; with
    9 columns also d x / d p = 1 - 1 / D into columns 7, 8 (J zeroed by the caller)."""
    a11, a12, a13, a21, a22, a23 = _k_view_rows(x)
    c1, c2, c3, c4 = x[0], x[1], x[2], x[3]
    inv_z0 = x[6]
    # `_axis_and_jacobian`: r3 = m3 / s and d r3 / d(C1..C4) = dm / s - m3 (2 c)^T / s^2.
    s = c1 * c1 + c2 * c2 + c3 * c3 + c4 * c4
    m3 = (2 * (c2 * c4 + c1 * c3), 2 * (c3 * c4 - c1 * c2), c1 * c1 - c2 * c2 - c3 * c3 + c4 * c4)
    dm = np.array([[c3, c4, c1, c2], [-c2, -c1, c4, c3], [c1, -c2, -c3, c4]]) * 2.0
    cc = np.array([c1, c2, c3, c4]) * 2.0
    dr3 = np.empty((3, 4))
    for i in range(3):
        for j in range(4):
            dr3[i, j] = dm[i, j] / s - m3[i] * cc[j] / (s * s)
    r3x, r3y, r3z = m3[0] / s, m3[1] / s, m3[2] / s
    with_pp = J.shape[1] == 9
    for k in range(d.shape[0]):
        dx, dy, dz = d[k, 0], d[k, 1], d[k, 2]
        fx = dx * a11 + dy * a12 + dz * a13 + x[4]
        fy = dx * a21 + dy * a22 + dz * a23 + x[5]
        depth = dx * r3x + dy * r3y + dz * r3z
        D = 1.0 + inv_z0 * depth
        relx = (fx - px) / (D * D)
        rely = (fy - py) / (D * D)
        _k_ortho_rows(x, dx, dy, dz, J, 2 * k, 1.0)
        w = sw[k]
        for j in range(6):
            J[2 * k, j] = J[2 * k, j] / D
            J[2 * k + 1, j] = J[2 * k + 1, j] / D
        for j in range(4):
            dd = dx * dr3[0, j] + dy * dr3[1, j] + dz * dr3[2, j]
            J[2 * k, j] -= relx * (inv_z0 * dd)
            J[2 * k + 1, j] -= rely * (inv_z0 * dd)
        J[2 * k, 6] = -relx * depth
        J[2 * k + 1, 6] = -rely * depth
        for j in range(7):
            J[2 * k, j] *= w
            J[2 * k + 1, j] *= w
        if with_pp:
            g = (1.0 - 1.0 / D) * w
            J[2 * k, 7] = g
            J[2 * k + 1, 8] = g


@njit
def _k_perspective_jacobian(
    x: FloatArray, d: FloatArray, sw: FloatArray, p: FloatArray, prior_scale: float
) -> FloatArray:
    """`estimate_view_params_z0`'s Jacobian (fixed principal point): `jacobian_perspective` times the sample
    weights, then the prior's row."""
    n = d.shape[0]
    J = np.zeros((2 * n + 1, 7))
    _k_perspective_fill_jacobian(x, d, sw, p[0], p[1], J)
    J[2 * n, 6] = prior_scale
    return J


@njit
def _k_perspective_pp_jacobian(
    x: FloatArray, d: FloatArray, sw: FloatArray, prior_scale: float, pp_scale: float
) -> FloatArray:
    """`estimate_view_params_z0`'s Jacobian with the principal point x[7:9] estimated (9 columns): the samples'
    rows, the 1 / Z0 prior's, the principal point prior's two."""
    n = d.shape[0]
    J = np.zeros((2 * n + 3, 9))
    _k_perspective_fill_jacobian(x, d, sw, x[7], x[8], J)
    J[2 * n, 6] = prior_scale
    J[2 * n + 1, 7] = pp_scale
    J[2 * n + 2, 8] = pp_scale
    return J


def _warm_up() -> None:
    """Compile the fits' kernels on a few samples (see `cellctl.vision._jit.warm_up`)."""
    c = np.array([30.0, 1.0, 2.0, 3.0, 640.0, 512.0])
    d = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
    xy, sw, p = np.zeros((3, 2)), np.ones(3), np.array([640.0, 512.0])
    _k_ortho_residual(c, d, xy, sw)
    _k_ortho_jacobian(c, d, sw)
    x = np.append(c, 0.5)
    _k_perspective_residual(x, d, xy, sw, p, 1.0, 0.5)
    _k_perspective_jacobian(x, d, sw, p, 1.0)
    xp = np.append(x, p)
    _k_perspective_pp_residual(xp, d, xy, sw, p, 1.0, 0.5, 0.01)
    _k_perspective_pp_jacobian(xp, d, sw, 1.0, 0.01)
