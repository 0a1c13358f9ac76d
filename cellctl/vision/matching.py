"""Matching laser spots among the cameras with the CSM models, and their 3D location (paper 000, section III).

Every camera sees the same grid of spots but in its own order, with some spots missing (occluded, on a
highlight) and perhaps a false one. The CSM models give, for a point in the nominal world frame, its pixels in
every camera (`project`), and for pixels in two or more cameras the point (`locate`). Matching:

1. About the region of interest, each camera's CSM model is linearised into a 3x4 projective map (a DLT fit
   to `project` of a small lattice of points; exact to well below a pixel over a few decimetres). That gives
   vectorised epipolar geometry between each pair of cameras.
2. Candidate pairs: spots in two cameras within `gate_px` of each other's epipolar lines, whose linear
   triangulation lies inside the region.
3. Confirmation: the candidate's projection into the third camera has a spot within `gate_px` (a triple).
   A pair without a third-camera spot is accepted only when it is unique (neither spot has another epipolar
   candidate within `ambiguity_px`), since two grid spots can share an epipolar line.
4. Uniqueness: hypotheses are accepted best first (more views, then lower reprojection error); a spot is
   used at most once.
5. Location: the CSM solver locates every accepted match (`locate_many` when the solver has it); a match whose
   CSM reprojection misses any of its spots by more than `gate_px` is dropped.

A spot seen by one camera only is never located.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from cellctl.vision._jit import njit

__all__ = ["LinearViews", "LocatedSpots", "SpotLocator", "fit_dlt", "linearise", "match_spots", "region_roi"]

FloatArray = NDArray[np.float64]


class SpotLocator(Protocol):
    """What matching needs from a CSM solver (`cellctl.csm.CsmSolver` is one)."""

    def locate(self, targets_px: Mapping[str, FloatArray]) -> FloatArray: ...
    def project(self, xyz: FloatArray) -> dict[str, FloatArray]: ...


@dataclass(frozen=True)
class LocatedSpots:
    """Matched spots and their 3D positions.

    Attributes:
        xyz: (M, 3) nominal world, m.
        pixels: {camera: (M, 2)} the matched spot in each camera, NaN where that camera has none.
        index: {camera: (M,)} the row of the spot in that camera's input, -1 where none.
        n_views: (M,) cameras that saw each spot (2 or 3).
        residual_px: (M,) worst CSM reprojection error over the spot's views.
    """

    xyz: FloatArray
    pixels: dict[str, FloatArray]
    index: dict[str, NDArray[np.int64]]
    n_views: NDArray[np.int64]
    residual_px: FloatArray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def fit_dlt(xyz: FloatArray, xy: FloatArray) -> tuple[FloatArray, float]:
    """3x4 projective map from point/pixel pairs (normalised DLT); returns (P, RMS reprojection px).

    Raises:
        ValueError: fewer than 6 pairs or mismatched shapes.
    """
    X = np.asarray(xyz, float)
    x = np.asarray(xy, float)
    if X.ndim != 2 or X.shape[1] != 3 or x.shape != (X.shape[0], 2) or X.shape[0] < 6:
        raise ValueError(f"need >= 6 pairs of (N, 3) points and (N, 2) pixels, got {X.shape} and {x.shape}")
    mX, sX = X.mean(0), X.std() + 1e-12
    mx, sx = x.mean(0), x.std() + 1e-12
    T3 = np.diag([1 / sX, 1 / sX, 1 / sX, 1.0])
    T3[:3, 3] = -mX / sX
    T2 = np.diag([1 / sx, 1 / sx, 1.0])
    T2[:2, 2] = -mx / sx
    Xn = np.c_[(X - mX) / sX, np.ones(len(X))]
    xn = (x - mx) / sx
    A = np.zeros((2 * len(X), 12))
    A[0::2, 0:4] = Xn
    A[0::2, 8:12] = -xn[:, :1] * Xn
    A[1::2, 4:8] = Xn
    A[1::2, 8:12] = -xn[:, 1:2] * Xn
    # Thin SVD: the full one builds a (2N, 2N) U for nothing (and is slow with BLAS threads under load).
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ Pn @ T3
    P /= np.linalg.norm(P[2, :3])
    rms = float(np.sqrt(np.mean(np.sum((_proj(P, X) - x) ** 2, axis=1))))
    return P, rms


def _proj(P: FloatArray, X: FloatArray) -> FloatArray:
    h = X @ P[:, :3].T + P[:, 3]
    return h[:, :2] / h[:, 2:3]


def _solve3(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Batched 3x3 solves A x = b by the adjugate: (x (M, 3), det (M,)); NaN rows where A is singular.

    Elementwise numpy instead of LAPACK: for thousands of tiny systems this is faster, and it does not pay for
    BLAS threads on a loaded machine.
    """
    a, b_, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    # Cofactors (the adjugate's entries), then Cramer's rule.
    k00, k01, k02 = e * i - f * h, c * h - b_ * i, b_ * f - c * e
    k10, k11, k12 = f * g - d * i, a * i - c * g, c * d - a * f
    k20, k21, k22 = d * h - e * g, b_ * g - a * h, a * e - b_ * d
    det = a * k00 + b_ * k10 + c * k20
    r0, r1, r2 = b[:, 0], b[:, 1], b[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        x = np.stack(
            [
                (k00 * r0 + k01 * r1 + k02 * r2) * inv,
                (k10 * r0 + k11 * r1 + k12 * r2) * inv,
                (k20 * r0 + k21 * r1 + k22 * r2) * inv,
            ],
            axis=1,
        )
    return x, det


def _fundamental(Pa: FloatArray, Pb: FloatArray) -> FloatArray:
    """F with x_b^T F x_a = 0 (from the two projective maps)."""
    M = Pa[:, :3]
    C = np.r_[np.linalg.solve(M, -Pa[:, 3]), 1.0]  # camera centre of a (homogeneous)
    e = Pb @ C
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    # Pa has full row rank: its pseudo-inverse is Pa^T (Pa Pa^T)^-1.
    return ex @ Pb @ (Pa.T @ np.linalg.inv(Pa @ Pa.T))


def _triangulate(Ps: list[FloatArray], xs: list[FloatArray], seen: NDArray[np.bool_] | None = None) -> FloatArray:
    """Linear triangulation of M points from the cameras in `Ps`: (M, 3), NaN where degenerate.

    Least squares of the DLT equations with the point's fourth coordinate fixed at one (normal equations,
    batched 3x3): the same algebraic estimate as the SVD solution for any point at a finite distance.
    `seen` (M, len(Ps)) says which cameras saw each point (default: all); the others add no equations, so
    points seen by different sets of cameras are solved in one batch.
    """
    Pa = np.stack(Ps)  # (C, 3, 4)
    x = np.stack(xs)  # (C, M, 2)
    if seen is not None:
        x = np.where(seen.T[:, :, None], x, 0.0)
    # Rows x_k P[2] - P[k] (k = 0, 1) per camera: (C, 2, M, 4); unseen cameras' rows are zeroed.
    A = x.transpose(0, 2, 1)[..., None] * Pa[:, None, None, 2, :] - Pa[:, :2, None, :]
    if seen is not None:
        A = A * seen.T[:, None, :, None]
    N = np.einsum("ckmi,ckmj->mij", A[..., :3], A[..., :3])
    r = -np.einsum("ckmi,ckm->mi", A[..., :3], A[..., 3])
    X, det = _solve3(N, r)
    X[~(np.abs(det) > 0)] = np.nan
    return X


@dataclass(frozen=True)
class LinearViews:
    """The CSM models linearised about a centre: a 3x4 projective map per camera and its fit RMS (px)."""

    centre_m: FloatArray
    P: dict[str, FloatArray]
    rms_px: dict[str, float]
    # Fundamental matrices per camera pair, filled on first use (every shot aimed at the centre shares them).
    _F: dict[tuple[str, str], FloatArray] = field(default_factory=dict, compare=False, repr=False)

    def fundamental(self, a: str, b: str) -> FloatArray:
        """F with x_b^T F x_a = 0 between cameras a and b."""
        if (a, b) not in self._F:
            self._F[(a, b)] = _fundamental(self.P[a], self.P[b])
        return self._F[(a, b)]


def linearise(solver: object, cams: list[str], centre_m: FloatArray, radius_m: float = 0.2) -> LinearViews:
    """Fit each camera's CSM model about `centre_m` by a 3x4 projective map (DLT of `project` on a 4^3 lattice).

    Reuse one `LinearViews` for every shot aimed at the same place: it costs one CSM fit.
    """
    centre = np.asarray(centre_m, float).reshape(3)
    g = np.linspace(-radius_m, radius_m, 4)
    lattice = centre + np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
    if hasattr(solver, "project_many"):
        px = solver.project_many(lattice, origin=centre)
    else:
        per = [solver.project(X) for X in lattice]  # type: ignore[attr-defined]
        px = {c: np.array([p[c] for p in per]) for c in cams}
    P: dict[str, FloatArray] = {}
    rms: dict[str, float] = {}
    for c in cams:
        P[c], rms[c] = fit_dlt(lattice, np.asarray(px[c], float))
    return LinearViews(centre_m=centre, P=P, rms_px=rms)


def region_roi(
    views: LinearViews,
    cam: str,
    radius_m: float,
    image_size: tuple[int, int] = (1280, 1024),
    margin_px: int = 16,
    beams: tuple[FloatArray, FloatArray] | None = None,
    beam_margin_m: float = 0.01,
) -> tuple[int, int, int, int] | None:
    """Pixel box (x0, y0, x1, y1) where a cube of half-size `radius_m` about the views' centre appears in a camera.

    For `laser.detect_spots(..., roi=...)`: the spots of a shot aimed at that centre fall inside it. None when
    the box misses the image.

    Args:
        views: the linearised models (`linearise`).
        cam: camera id.
        radius_m: half-size of the cube about `views.centre_m`, m.
        image_size: (width, height) px.
        margin_px: added on every side, px.
        beams: the shot's beams (origins (B, 3), unit directions (B, 3)): the box then only covers the beams'
            segments inside the cube, each widened by `beam_margin_m` (the PTU frame and the CSM frame differ by
            mm) - a spot can only be there, and the box is about a third of the cube's. None when no beam
            crosses the cube.
        beam_margin_m: widening of the beam segments, m.
    """
    if beams is None:
        px = _proj(views.P[cam], views.centre_m + _CUBE_CORNERS * radius_m)
        if not np.all(np.isfinite(px)):
            return None
        lo_f, hi_f = px.min(axis=0), px.max(axis=0)
    else:
        o, d = (np.ascontiguousarray(v, dtype=np.float64).reshape(-1, 3) for v in beams)
        box = _k_beam_box(views.P[cam], views.centre_m, float(radius_m), o, d, float(beam_margin_m))
        if box[4] == 0.0:  # no beam crosses the cube, or a point does not project
            return None
        lo_f, hi_f = box[:2], box[2:4]
    W, H = image_size
    lo_px = np.floor(lo_f) - margin_px
    hi_px = np.ceil(hi_f) + margin_px + 1
    x0, y0 = max(0, int(lo_px[0])), max(0, int(lo_px[1]))
    x1, y1 = min(W, int(hi_px[0])), min(H, int(hi_px[1]))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return x0, y0, x1, y1


_CUBE_CORNERS = np.array([[i, j, k] for i in (-1.0, 1.0) for j in (-1.0, 1.0) for k in (-1.0, 1.0)])
_BOX_OFFSETS = np.r_[np.zeros((1, 3)), _CUBE_CORNERS]  # a segment end and the corners of a cube about it


@njit
def _k_beam_box(
    P: FloatArray, centre: FloatArray, radius_m: float, o: FloatArray, d: FloatArray, margin_m: float
) -> FloatArray:
    """`region_roi`'s pixel extent of the beams' segments inside the cube: (x_min, y_min, x_max, y_max, ok).

    Slab test per beam: its parameter interval inside the cube (axis-parallel beams never leave a slab they
    start in; the tiny divisor keeps them finite). Each segment end and the 8 corners of a cube of `margin_m`
    about it are projected through P (one compiled loop instead of ~25 numpy calls on a few hundred points:
    0.13 ms a call before). ok = 0 when no beam crosses the cube or a point does not project to finite pixels.
    """
    out = np.array([np.inf, np.inf, -np.inf, -np.inf, 0.0])
    any_hit = False
    end = np.empty(3)
    for b in range(o.shape[0]):
        t0 = -np.inf
        t3 = np.inf
        for k in range(3):
            dk = d[b, k]
            if abs(dk) < 1e-12:
                dk = 1e-12
            t1 = (centre[k] - radius_m - o[b, k]) / dk
            t2 = (centre[k] + radius_m - o[b, k]) / dk
            t0 = max(t0, min(t1, t2))
            t3 = min(t3, max(t1, t2))
        t0 = max(t0, 0.0)
        if not t3 > t0:
            continue
        any_hit = True
        for t in (t0, t3):
            for k in range(3):
                end[k] = o[b, k] + t * d[b, k]
            for q in range(9):
                X0 = end[0] + _BOX_OFFSETS[q, 0] * margin_m
                X1 = end[1] + _BOX_OFFSETS[q, 1] * margin_m
                X2 = end[2] + _BOX_OFFSETS[q, 2] * margin_m
                h0 = X0 * P[0, 0] + X1 * P[0, 1] + X2 * P[0, 2] + P[0, 3]
                h1 = X0 * P[1, 0] + X1 * P[1, 1] + X2 * P[1, 2] + P[1, 3]
                h2 = X0 * P[2, 0] + X1 * P[2, 1] + X2 * P[2, 2] + P[2, 3]
                x = h0 / h2
                y = h1 / h2
                if not (np.isfinite(x) and np.isfinite(y)):
                    return out
                out[0] = min(out[0], x)
                out[1] = min(out[1], y)
                out[2] = max(out[2], x)
                out[3] = max(out[3], y)
    if any_hit:
        out[4] = 1.0
    return out


def _refine_points(P: dict[str, FloatArray], pix: dict[str, FloatArray], X: FloatArray, iters: int = 3) -> FloatArray:
    """Gauss-Newton on the reprojection error through the projective maps (NaN pixels are not used).

    All cameras at once: maps (C, 3, 4), pixels (C, M, 2).
    """
    X = X.copy()
    cams = list(P)
    Pa = np.stack([P[c] for c in cams])
    px = np.stack([pix[c] for c in cams])
    seen = np.isfinite(px[:, :, 0])[:, :, None]  # (C, M, 1)
    target = np.nan_to_num(px)
    for _ in range(iters):
        h = X @ Pa[:, :, :3].transpose(0, 2, 1) + Pa[:, None, :, 3]  # (C, M, 3)
        w = h[:, :, 2:3]
        u = h[:, :, :2] / w
        # d(u)/dX = (P[:2,:3] - u P[2,:3]) / w, zero for cameras that did not see the point.
        J = (Pa[:, None, :2, :3] - u[..., None] * Pa[:, None, 2:3, :3]) * (seen / w)[..., None]
        r = np.where(seen, u - target, 0.0)
        JtJ = np.einsum("cmij,cmik->mjk", J, J)
        Jtr = np.einsum("cmij,cmi->mj", J, r)
        dX, det = _solve3(JtJ, Jtr)
        ok = det > 1e-18
        X[ok] -= dX[ok]
    return X


def _beam_distance(X: FloatArray, beams: tuple[FloatArray, FloatArray]) -> tuple[NDArray[np.int64], FloatArray]:
    """Nearest beam line (in front of its origin) of each point and the distance to it, m (inf: none in front).

    |v|^2 - (v.d)^2 with v = X - o, expanded into matrix products: no (M, B, 3) temporaries.
    """
    o, d = beams
    od = np.einsum("bk,bk->b", o, d)
    t = X @ d.T - od[None]  # (M, B) distance along each beam
    v2 = np.einsum("mk,mk->m", X, X)[:, None] - 2.0 * (X @ o.T) + np.einsum("bk,bk->b", o, o)[None]
    perp2 = np.maximum(v2 - t * t, 0.0)
    perp2[t <= 0] = np.inf
    k = np.argmin(perp2, axis=1) if X.shape[0] else np.zeros(0, np.int64)
    return k, np.sqrt(perp2[np.arange(len(X)), k])


def _nearest_beam(
    X: FloatArray, beams: tuple[FloatArray, FloatArray], tol: float
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Index of the nearest beam line (in front of its origin) for each point, and whether it is within tol."""
    o, d = (np.asarray(v, float) for v in beams)
    k, perp = _beam_distance(X, (o, d))
    return k, perp < tol


@dataclass(frozen=True)
class _Candidates:
    """The beam-independent part of matching: epipolar pair candidates inside the region, all camera pairs.

    Per candidate: mem (K, C) its spot in each camera (the pair's two, plus the third cameras' nearest spot to
    its projection when within the gate; -1 otherwise), n_views, the epipolar distance (px), the largest
    third-camera distance among the hits (px; -inf without), its linear triangulation X (K, 3), and the keys of
    its two pair spots (pair offset + spot index) for counting competitors within each camera pair.
    """

    mem: NDArray[np.int64]
    n_views: NDArray[np.int64]
    dist: FloatArray
    third_px: FloatArray
    X: FloatArray
    key_a: NDArray[np.int64]
    key_b: NDArray[np.int64]
    n_keys: int


def _pair_candidates(
    pts: list[FloatArray],
    cams: list[str],
    views: LinearViews,
    centre: FloatArray,
    region_radius_m: float,
    gate_px: float,
    ambiguity_px: float,
) -> _Candidates:
    """Every pair of spots within `ambiguity_px` of each other's epipolar line that triangulates in the region.

    Shared by both passes of `match_spots`: only the beam tests differ between them.
    """
    P = views.P
    C = len(cams)
    mems, dists, thirds, Xs, kas, kbs = [], [], [], [], [], []
    offset = 0
    for a, b in itertools.combinations(range(C), 2):
        xa, xb = pts[a], pts[b]
        if len(xa) == 0 or len(xb) == 0:
            continue
        F = views.fundamental(cams[a], cams[b])
        la = xa @ F[:, :2].T + F[:, 2]  # epipolar lines in b of the spots in a, (Na, 3)
        nrm = np.sqrt(la[:, 0] ** 2 + la[:, 1] ** 2)[:, None]
        dist = np.abs(la[:, :2] @ xb.T + la[:, 2:3]) / nrm  # (Na, Nb)
        ia, ib = np.nonzero(dist < ambiguity_px)
        if ia.size:
            X = _triangulate([P[cams[a]], P[cams[b]]], [xa[ia], xb[ib]])
            dv = X - centre
            inside = np.einsum("mk,mk->m", dv, dv) < region_radius_m**2  # NaN compares False
            ia, ib, X = ia[inside], ib[inside], X[inside]
            dab = dist[ia, ib]
            mem = np.full((ia.size, C), -1, np.int64)
            mem[:, a] = ia
            mem[:, b] = ib
            third = np.full(ia.size, -np.inf)
            close = dab < gate_px
            for c in range(C):
                if c in (a, b) or len(pts[c]) == 0 or not close.any():
                    continue
                # Only candidates within the gate can become hypotheses: the others need no third camera.
                pc = _proj(P[cams[c]], X[close])
                diff = pc[:, None, :] - pts[c][None, :, :]
                dc = np.sqrt(np.einsum("mnk,mnk->mn", diff, diff))
                mm = np.argmin(dc, axis=1)
                dm = dc[np.arange(mm.size), mm]
                hit = np.zeros(ia.size, bool)
                hit[close] = dm < gate_px
                mem[hit, c] = mm[dm < gate_px]
                third[hit] = np.maximum(third[hit], dm[dm < gate_px])
            mems.append(mem)
            dists.append(dab)
            thirds.append(third)
            Xs.append(X)
            kas.append(offset + ia)
            kbs.append(offset + len(xa) + ib)
        offset += len(xa) + len(xb)
    if not mems:
        z = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return _Candidates(np.zeros((0, C), np.int64), zi, z, z, np.zeros((0, 3)), zi, zi, offset)
    mem_all = np.concatenate(mems)
    return _Candidates(
        mem=mem_all,
        n_views=(mem_all >= 0).sum(axis=1).astype(np.int64),
        dist=np.concatenate(dists),
        third_px=np.concatenate(thirds),
        X=np.concatenate(Xs),
        key_a=np.concatenate(kas),
        key_b=np.concatenate(kbs),
        n_keys=offset,
    )


def _select(
    cands: _Candidates,
    n_spots: list[int],
    *,
    gate_px: float,
    allow_pairs: bool,
    beams: tuple[FloatArray, FloatArray] | None,
    beam_tol_m: float,
) -> NDArray[np.int64]:
    """Hypotheses from the candidates, accepted best first with every spot (and beam) used at most once.

    Returns (M, C) spot index per camera of each accepted match, -1 where a camera has none.
    """
    C = len(n_spots)
    K = cands.dist.size
    if K == 0:
        return np.zeros((0, C), np.int64)
    close = cands.dist < gate_px
    if beams is not None:
        beam_of, perp = _beam_distance(cands.X, beams)
        ok = perp < beam_tol_m
        # How far off its beam a candidate lies, as a cost (1 px per mm): when each camera missed the other's
        # true partner, a ghost pair can have a smaller epipolar distance than the true pair of the same spot
        # and still fall within the beam tolerance; the true pair lies on the beam.
        cost = cands.dist + perp * 1e3
        # With the beams known, a ghost must also fall on a beam, so competitors are counted within the gate.
        comp = ok & close
    else:
        beam_of = np.full(K, -1, np.int64)
        ok = np.ones(K, bool)
        cost = cands.dist.copy()
        comp = ok
    cost = np.maximum(cost, cands.third_px)
    # Competitors within the ambiguity band, counted among in-region candidates of the same camera pair.
    cnt_a = np.bincount(cands.key_a[comp], minlength=cands.n_keys)
    cnt_b = np.bincount(cands.key_b[comp], minlength=cands.n_keys)
    unique_pair = allow_pairs & (cnt_a[cands.key_a] == 1) & (cnt_b[cands.key_b] == 1)
    sel = np.flatnonzero(ok & close & ((cands.n_views > 2) | unique_pair))
    mem, beam_sel, nv, cost = cands.mem[sel], beam_of[sel], cands.n_views[sel], cost[sel]
    # Best first (more views, then lower cost; ties keep the candidates' order); every spot at most once.
    # Identical triples found from different pairs collapse.
    order = np.argsort(cost, kind="stable")
    order = order[np.argsort(-nv[order], kind="stable")]
    used = [bytearray(n) for n in n_spots]
    used_beam: set[int] = set()
    chosen: list[int] = []
    for r, row, bm in zip(order.tolist(), mem[order].tolist(), beam_sel[order].tolist(), strict=True):
        if bm >= 0 and bm in used_beam:
            continue
        clash = False
        for c in range(C):
            i = row[c]
            if i >= 0 and used[c][i]:
                clash = True
                break
        if clash:
            continue
        for c in range(C):
            i = row[c]
            if i >= 0:
                used[c][i] = 1
        if bm >= 0:
            used_beam.add(bm)
        chosen.append(r)
    return mem[np.asarray(chosen, np.int64)].reshape(-1, C)


def _locate(
    chosen: NDArray[np.int64],
    pts: list[FloatArray],
    cams: list[str],
    solver: SpotLocator,
    views: LinearViews,
    centre: FloatArray,
    *,
    region_radius_m: float,
    gate_px: float,
    linear_tol_px: float,
    compiled: bool = False,
) -> LocatedSpots:
    """3D location of the accepted matches by the CSM models, then the reprojection gate with the same models."""
    M = chosen.shape[0]
    pix: dict[str, FloatArray] = {}
    idx: dict[str, NDArray[np.int64]] = {}
    for ci, c in enumerate(cams):
        i = chosen[:, ci]
        p = np.full((M, 2), np.nan)
        if len(pts[ci]):
            p[i >= 0] = pts[ci][i[i >= 0]]
        pix[c], idx[c] = p, i.copy()
    if M == 0:
        return LocatedSpots(np.zeros((0, 3)), pix, idx, np.zeros(0, np.int64), np.zeros(0))
    seen_mask = chosen >= 0
    if compiled and max(views.rms_px[c] for c in cams) <= linear_tol_px:
        xyz, res, keep = _k_locate_linear(
            np.stack([views.P[c] for c in cams]),
            np.stack([pix[c] for c in cams]),
            np.ascontiguousarray(seen_mask.T),
            centre,
            float(region_radius_m),
            float(gate_px),
        )
        n_views = seen_mask.sum(axis=1).astype(np.int64)
        return LocatedSpots(
            xyz=xyz[keep],
            pixels={c: pix[c][keep] for c in cams},
            index={c: idx[c][keep] for c in cams},
            n_views=n_views[keep],
            residual_px=res[keep],
        )
    if max(views.rms_px[c] for c in cams) <= linear_tol_px:
        # Through the linearised models (the same model to well below the gate; no further CSM fits): a linear
        # start from the cameras that saw each match (one batch), then Gauss-Newton with all views.
        P = views.P
        X0 = _triangulate([P[c] for c in cams], [pix[c] for c in cams], seen_mask)
        xyz = _refine_points({c: P[c] for c in cams}, pix, X0)
        good = np.all(np.isfinite(xyz), axis=1)
        proj = {c: _proj(P[c], np.where(good[:, None], xyz, centre)) for c in cams}
    else:
        # One batched call into the nonlinear CSM solver for all matches of the shot.
        if hasattr(solver, "locate_many"):
            xyz = np.asarray(solver.locate_many(pix, origin=centre), float)
        else:
            xyz = np.array([solver.locate({c: pix[c][r] for c in cams if np.isfinite(pix[c][r, 0])}) for r in range(M)])
        good = np.all(np.isfinite(xyz), axis=1)
        if hasattr(solver, "project_many") and good.any():
            o = np.median(xyz[good], axis=0)
            proj = solver.project_many(np.where(good[:, None], xyz, o), origin=o)
        else:
            proj_l = [solver.project(xyz[r]) if good[r] else {c: np.full(2, np.nan) for c in cams} for r in range(M)]
            proj = {c: np.array([p[c] for p in proj_l]) for c in cams}
    res = np.zeros(M)
    for c in cams:
        e = np.linalg.norm(np.asarray(proj[c], float) - pix[c], axis=1)
        res = np.fmax(res, np.where(np.isfinite(pix[c][:, 0]), e, 0.0))
    keep = (
        good
        & (res < gate_px)
        & (np.linalg.norm(np.where(good[:, None], xyz, centre) - centre, axis=1) < region_radius_m)
    )
    n_views = seen_mask.sum(axis=1).astype(np.int64)
    return LocatedSpots(
        xyz=xyz[keep],
        pixels={c: pix[c][keep] for c in cams},
        index={c: idx[c][keep] for c in cams},
        n_views=n_views[keep],
        residual_px=res[keep],
    )


def match_spots(
    spots: Mapping[str, FloatArray],
    solver: SpotLocator,
    *,
    region_centre_m: FloatArray,
    region_radius_m: float = 0.4,
    gate_px: float = 2.0,
    ambiguity_px: float = 6.0,
    allow_pairs: bool = True,
    beams: tuple[FloatArray, FloatArray] | None = None,
    beam_tol_m: float = 0.006,
    views: LinearViews | None = None,
    linear_tol_px: float = 0.05,
    compiled: bool = True,
) -> LocatedSpots:
    """Spots of one grid shot matched among the cameras and located in 3D (see the module docstring).

    Args:
        spots: {camera: (N_c, 2)} detected spot centres (px) of the same laser shot.
        solver: the CSM models (`locate`, `project`; `locate_many`/`project_many` are used when present).
        region_centre_m: where the spots are expected (rough corner / gap), nominal world, m.
        region_radius_m: matches that triangulate farther than this from the centre are rejected.
        gate_px: epipolar and reprojection gate.
        ambiguity_px: a two-camera match is refused when either spot has another epipolar candidate this close.
        allow_pairs: accept unique two-camera matches (a spot occluded in the third camera).
        beams: the shot's laser beams (origins (B, 3), unit directions (B, 3)) when known (`scan.grid_beams`):
            a match must lie within `beam_tol_m` of a beam, each beam carries at most one spot, and two-camera
            matches need only be unique among the beam-consistent candidates. The beams are known in the PTU's
            frame and the spots in the CSM (nominal) frame; the offset between the two (mm, from the arm's
            kinematic errors) is estimated from the three-camera matches first and removed.
        beam_tol_m: distance from a beam line for a match to be on it, m.
        views: the models already linearised about (near) this region (`linearise`); made here when None.
        linear_tol_px: when every camera's linearisation fits the CSM model better than this, matches are
            located through it (same model, no further CSM fits); otherwise by the solver's `locate_many`.
        compiled: the compiled pair, selection and location loops (default) or their numpy reference.

    Raises:
        ValueError: fewer than two cameras, or spot arrays not (N, 2).
    """
    cams = sorted(spots)
    if len(cams) < 2:
        raise ValueError(f"matching needs spots from at least two cameras, got {cams}")
    pts: list[FloatArray] = []
    for c in cams:
        arr = np.asarray(spots[c], float).reshape(-1, 2) if np.size(spots[c]) else np.zeros((0, 2))
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"spots[{c!r}] must be (N, 2), got {np.shape(spots[c])}")
        pts.append(arr)
    centre = np.asarray(region_centre_m, float).reshape(3)
    if views is None:
        views = linearise(solver, cams, centre, min(region_radius_m, 0.25))
    n_spots = [len(p) for p in pts]
    if compiled:
        cands = _pair_candidates_compiled(pts, cams, views, centre, region_radius_m, gate_px, ambiguity_px)
    else:
        cands = _pair_candidates(pts, cams, views, centre, region_radius_m, gate_px, ambiguity_px)

    def once(allow: bool, bm: tuple[FloatArray, FloatArray] | None, tol: float) -> LocatedSpots:
        if compiled:
            chosen = _select_compiled(cands, n_spots, gate_px=gate_px, allow_pairs=allow, beams=bm, beam_tol_m=tol)
        else:
            chosen = _select(cands, n_spots, gate_px=gate_px, allow_pairs=allow, beams=bm, beam_tol_m=tol)
        return _locate(
            chosen,
            pts,
            cams,
            solver,
            views,
            centre,
            region_radius_m=region_radius_m,
            gate_px=gate_px,
            linear_tol_px=linear_tol_px,
            compiled=compiled,
        )

    if beams is not None:
        o, d = (np.asarray(v, float) for v in beams)
        if len(cams) >= 3:
            # Pass 1: three-camera matches only, with a loose beam gate, to measure the frame offset.
            first = once(False, (o, d), 4 * beam_tol_m)
            if len(first) >= 3:
                k, _ = _beam_distance(first.xyz, (o, d))
                v = first.xyz - o[k]
                perp = v - np.sum(v * d[k], axis=1, keepdims=True) * d[k]
                o = o + np.median(perp, axis=0)
        beams = (o, d)
    return once(allow_pairs, beams, beam_tol_m)


# ---------------------------------------------------------------------------------------------------------------
# Compiled matching: the per-pair loops of `_pair_candidates`, `_select` and the linear path of `_locate` with the
# same arithmetic (float64; dot products in the reference's order, so matches and points agree to ~1e-15).
# The numpy functions above stay the reference (`match_spots(..., compiled=False)`; tests compare the two).
# ---------------------------------------------------------------------------------------------------------------


@njit
def _k_proj(P: FloatArray, X0: float, X1: float, X2: float) -> tuple[float, float]:
    h0 = X0 * P[0, 0] + X1 * P[0, 1] + X2 * P[0, 2] + P[0, 3]
    h1 = X0 * P[1, 0] + X1 * P[1, 1] + X2 * P[1, 2] + P[1, 3]
    h2 = X0 * P[2, 0] + X1 * P[2, 1] + X2 * P[2, 2] + P[2, 3]
    return h0 / h2, h1 / h2


@njit
def _k_solve3(N: FloatArray, r: FloatArray) -> tuple[float, float, float, float]:
    """`_solve3` for one system: (x0, x1, x2, det), NaN where singular (division by a zero determinant)."""
    a, b_, c = N[0, 0], N[0, 1], N[0, 2]
    d, e, f = N[1, 0], N[1, 1], N[1, 2]
    g, h, i = N[2, 0], N[2, 1], N[2, 2]
    k00, k01, k02 = e * i - f * h, c * h - b_ * i, b_ * f - c * e
    k10, k11, k12 = f * g - d * i, a * i - c * g, c * d - a * f
    k20, k21, k22 = d * h - e * g, b_ * g - a * h, a * e - b_ * d
    det = a * k00 + b_ * k10 + c * k20
    r0, r1, r2 = r[0], r[1], r[2]
    if det == 0.0:
        return np.nan, np.nan, np.nan, det
    inv = 1.0 / det
    return (
        (k00 * r0 + k01 * r1 + k02 * r2) * inv,
        (k10 * r0 + k11 * r1 + k12 * r2) * inv,
        (k20 * r0 + k21 * r1 + k22 * r2) * inv,
        det,
    )


@njit
def _k_triangulate(Ps: FloatArray, xs: FloatArray, seen: NDArray[np.bool_], m: int, out: FloatArray) -> None:
    """`_triangulate` of point m: Ps (C, 3, 4), xs (C, 2) its pixels, seen (C,); into out (3,)."""
    N = np.zeros((3, 3))
    r = np.zeros(3)
    A = np.empty(4)
    for c in range(Ps.shape[0]):
        for k in range(2):
            xk = xs[c, k] if seen[c] else 0.0
            for j in range(4):
                A[j] = xk * Ps[c, 2, j] - Ps[c, k, j]
                if not seen[c]:
                    A[j] = A[j] * 0.0
            for i in range(3):
                for j in range(3):
                    N[i, j] += A[i] * A[j]
                r[i] += A[i] * A[3]
    for i in range(3):
        r[i] = -r[i]
    x0, x1, x2, det = _k_solve3(N, r)
    if not (abs(det) > 0):
        x0 = x1 = x2 = np.nan
    out[0], out[1], out[2] = x0, x1, x2


@njit
def _k_pair_candidates(
    pts: FloatArray,
    starts: NDArray[np.int64],
    Ps: FloatArray,
    Fs: FloatArray,
    centre: FloatArray,
    region_radius_m: float,
    gate_px: float,
    ambiguity_px: float,
) -> tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64], int]:
    """`_pair_candidates` over all camera pairs: spots of camera c are pts[starts[c]:starts[c + 1]].

    Fs (C, C, 3, 3): the fundamental matrix of each pair (a < b). Returns mem, dist, third_px, X, key_a, key_b,
    n_keys.
    """
    C = Ps.shape[0]
    cap = 64
    mem = np.full((cap, C), -1, np.int64)
    dist_o = np.empty(cap)
    third_o = np.empty(cap)
    X_o = np.empty((cap, 3))
    ka_o = np.empty(cap, np.int64)
    kb_o = np.empty(cap, np.int64)
    K = 0
    offset = 0
    two = np.empty((2, 3, 4))
    xy2 = np.empty((2, 2))
    seen2 = np.ones(2, np.bool_)
    X = np.empty(3)
    for a in range(C):
        for b in range(a + 1, C):
            na = starts[a + 1] - starts[a]
            nb = starts[b + 1] - starts[b]
            if na == 0 or nb == 0:
                continue
            F = Fs[a, b]
            two[0] = Ps[a]
            two[1] = Ps[b]
            for i in range(na):
                xa0 = pts[starts[a] + i, 0]
                xa1 = pts[starts[a] + i, 1]
                l0 = xa0 * F[0, 0] + xa1 * F[0, 1] + F[0, 2]
                l1 = xa0 * F[1, 0] + xa1 * F[1, 1] + F[1, 2]
                l2 = xa0 * F[2, 0] + xa1 * F[2, 1] + F[2, 2]
                nrm = np.sqrt(l0**2 + l1**2)
                for j in range(nb):
                    xb0 = pts[starts[b] + j, 0]
                    xb1 = pts[starts[b] + j, 1]
                    dd = abs(l0 * xb0 + l1 * xb1 + l2) / nrm
                    if not (dd < ambiguity_px):
                        continue
                    xy2[0, 0], xy2[0, 1] = xa0, xa1
                    xy2[1, 0], xy2[1, 1] = xb0, xb1
                    _k_triangulate(two, xy2, seen2, 0, X)
                    dv0, dv1, dv2 = X[0] - centre[0], X[1] - centre[1], X[2] - centre[2]
                    if not (dv0 * dv0 + dv1 * dv1 + dv2 * dv2 < region_radius_m**2):
                        continue
                    if cap == K:
                        cap *= 2
                        mem2 = np.full((cap, C), -1, np.int64)
                        mem2[:K] = mem[:K]
                        mem = mem2
                        dist_o = np.concatenate((dist_o, np.empty(K)))
                        third_o = np.concatenate((third_o, np.empty(K)))
                        X_o = np.concatenate((X_o, np.empty((K, 3))))
                        ka_o = np.concatenate((ka_o, np.empty(K, np.int64)))
                        kb_o = np.concatenate((kb_o, np.empty(K, np.int64)))
                    mem[K, a] = i
                    mem[K, b] = j
                    dist_o[K] = dd
                    third = -np.inf
                    if dd < gate_px:
                        # Only candidates within the gate can become hypotheses: the others need no third camera.
                        for c in range(C):
                            if c == a or c == b:  # noqa: SIM109 (plain comparisons compile simply)
                                continue
                            nc = starts[c + 1] - starts[c]
                            if nc == 0:
                                continue
                            p0, p1 = _k_proj(Ps[c], X[0], X[1], X[2])
                            best = np.inf
                            bi = -1
                            for q in range(nc):
                                e0 = p0 - pts[starts[c] + q, 0]
                                e1 = p1 - pts[starts[c] + q, 1]
                                dq = np.sqrt(e0 * e0 + e1 * e1)
                                if bi < 0 or dq < best:  # np.argmin: the first minimum
                                    best = dq
                                    bi = q
                            if best < gate_px:
                                mem[K, c] = bi
                                third = max(third, best)
                    third_o[K] = third
                    X_o[K, 0], X_o[K, 1], X_o[K, 2] = X[0], X[1], X[2]
                    ka_o[K] = offset + i
                    kb_o[K] = offset + na + j
                    K += 1
            offset += na + nb
    return (
        mem[:K].copy(),
        dist_o[:K].copy(),
        third_o[:K].copy(),
        X_o[:K].copy(),
        ka_o[:K].copy(),
        kb_o[:K].copy(),
        offset,
    )


@njit
def _k_beam_distance(X: FloatArray, o: FloatArray, d: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
    """`_beam_distance`: nearest beam line in front of its origin and the distance to it (inf: none)."""
    M = X.shape[0]
    B = o.shape[0]
    k_o = np.zeros(M, np.int64)
    p_o = np.empty(M)
    od = np.empty(B)
    oo = np.empty(B)
    for bb in range(B):
        od[bb] = o[bb, 0] * d[bb, 0] + o[bb, 1] * d[bb, 1] + o[bb, 2] * d[bb, 2]
        oo[bb] = o[bb, 0] * o[bb, 0] + o[bb, 1] * o[bb, 1] + o[bb, 2] * o[bb, 2]
    for m in range(M):
        xx = X[m, 0] * X[m, 0] + X[m, 1] * X[m, 1] + X[m, 2] * X[m, 2]
        best = np.inf
        bi = 0
        for bb in range(B):
            t = (X[m, 0] * d[bb, 0] + X[m, 1] * d[bb, 1] + X[m, 2] * d[bb, 2]) - od[bb]
            xo = X[m, 0] * o[bb, 0] + X[m, 1] * o[bb, 1] + X[m, 2] * o[bb, 2]
            v2 = xx - 2.0 * xo + oo[bb]
            p2 = max(v2 - t * t, 0.0)
            if t <= 0:
                p2 = np.inf
            # np.argmin: the first minimum; NaN wins (as numpy's argmin returns the first NaN).
            if p2 < best or (p2 != p2 and best == best):
                best = p2
                bi = bb
                if p2 != p2:
                    break
        k_o[m] = bi
        p_o[m] = np.sqrt(best)
    return k_o, p_o


@njit
def _k_select(
    mem: NDArray[np.int64],
    n_views: NDArray[np.int64],
    dist: FloatArray,
    third_px: FloatArray,
    X: FloatArray,
    key_a: NDArray[np.int64],
    key_b: NDArray[np.int64],
    n_keys: int,
    n_spots: NDArray[np.int64],
    gate_px: float,
    allow_pairs: bool,
    use_beams: bool,
    bo: FloatArray,
    bd: FloatArray,
    beam_tol_m: float,
) -> NDArray[np.int64]:
    """`_select`: rows of `mem` accepted best first, every spot (and beam) used at most once."""
    K = dist.size
    C = n_spots.size
    if K == 0:
        return np.zeros((0, C), np.int64)
    if use_beams:
        beam_of, perp = _k_beam_distance(X, bo, bd)
    else:
        beam_of = np.full(K, -1, np.int64)
        perp = np.zeros(K)
    ok = np.empty(K, np.bool_)
    comp = np.empty(K, np.bool_)
    cost = np.empty(K)
    for k in range(K):
        close = dist[k] < gate_px
        if use_beams:
            ok[k] = perp[k] < beam_tol_m
            cost[k] = dist[k] + perp[k] * 1e3
            comp[k] = ok[k] and close
        else:
            ok[k] = True
            cost[k] = dist[k]
            comp[k] = True
        # np.maximum (NaN propagates)
        if third_px[k] > cost[k] or third_px[k] != third_px[k]:
            cost[k] = third_px[k]
    cnt_a = np.zeros(n_keys, np.int64)
    cnt_b = np.zeros(n_keys, np.int64)
    for k in range(K):
        if comp[k]:
            cnt_a[key_a[k]] += 1
            cnt_b[key_b[k]] += 1
    sel = np.empty(K, np.int64)
    ns = 0
    for k in range(K):
        unique_pair = allow_pairs and cnt_a[key_a[k]] == 1 and cnt_b[key_b[k]] == 1
        if ok[k] and dist[k] < gate_px and (n_views[k] > 2 or unique_pair):
            sel[ns] = k
            ns += 1
    sel = sel[:ns]
    cs = cost[sel]
    order = np.argsort(cs, kind="mergesort")
    nv = np.empty(ns, np.int64)
    for q in range(ns):
        nv[q] = -n_views[sel[order[q]]]
    order = order[np.argsort(nv, kind="mergesort")]
    offs = np.zeros(C + 1, np.int64)
    for c in range(C):
        offs[c + 1] = offs[c] + n_spots[c]
    used = np.zeros(offs[C], np.bool_)
    used_beam = np.zeros(max(1, bo.shape[0]), np.bool_)
    chosen = np.empty(ns, np.int64)
    nc = 0
    for q in range(ns):
        r = sel[order[q]]
        bm = beam_of[r]
        if bm >= 0 and used_beam[bm]:
            continue
        clash = False
        for c in range(C):
            i = mem[r, c]
            if i >= 0 and used[offs[c] + i]:
                clash = True
                break
        if clash:
            continue
        for c in range(C):
            i = mem[r, c]
            if i >= 0:
                used[offs[c] + i] = True
        if bm >= 0:
            used_beam[bm] = True
        chosen[nc] = r
        nc += 1
    out = np.empty((nc, C), np.int64)
    for q in range(nc):
        out[q] = mem[chosen[q]]
    return out


@njit
def _k_locate_linear(
    Ps: FloatArray, pix: FloatArray, seen: NDArray[np.bool_], centre: FloatArray, region_radius_m: float, gate_px: float
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The linear path of `_locate`: (xyz (M, 3), residual_px (M,), keep (M,)). pix (C, M, 2), seen (C, M)."""
    C = Ps.shape[0]
    M = pix.shape[1]
    xyz = np.empty((M, 3))
    res = np.zeros(M)
    keep = np.zeros(M, np.bool_)
    X = np.empty(3)
    xs = np.empty((C, 2))
    sc = np.empty(C, np.bool_)
    J = np.empty((2, 3))
    JtJ = np.empty((3, 3))
    Jtr = np.empty(3)
    for m in range(M):
        for c in range(C):
            xs[c, 0] = pix[c, m, 0]
            xs[c, 1] = pix[c, m, 1]
            sc[c] = seen[c, m]
        _k_triangulate(Ps, xs, sc, m, X)
        # `_refine_points`: Gauss-Newton on the reprojection error (3 rounds).
        for _ in range(3):
            JtJ[:] = 0.0
            Jtr[:] = 0.0
            for c in range(C):
                P = Ps[c]
                h0 = X[0] * P[0, 0] + X[1] * P[0, 1] + X[2] * P[0, 2] + P[0, 3]
                h1 = X[0] * P[1, 0] + X[1] * P[1, 1] + X[2] * P[1, 2] + P[1, 3]
                w = X[0] * P[2, 0] + X[1] * P[2, 1] + X[2] * P[2, 2] + P[2, 3]
                u0 = h0 / w
                u1 = h1 / w
                s = (1.0 if sc[c] else 0.0) / w
                for j in range(3):
                    J[0, j] = (P[0, j] - u0 * P[2, j]) * s
                    J[1, j] = (P[1, j] - u1 * P[2, j]) * s
                r0 = u0 - (xs[c, 0] if sc[c] else 0.0) if sc[c] else 0.0
                r1 = u1 - (xs[c, 1] if sc[c] else 0.0) if sc[c] else 0.0
                for j in range(3):
                    for k in range(3):
                        JtJ[j, k] += J[0, j] * J[0, k] + J[1, j] * J[1, k]
                    Jtr[j] += J[0, j] * r0 + J[1, j] * r1
            d0, d1, d2, det = _k_solve3(JtJ, Jtr)
            if det > 1e-18:
                X[0] -= d0
                X[1] -= d1
                X[2] -= d2
        xyz[m, 0], xyz[m, 1], xyz[m, 2] = X[0], X[1], X[2]
        good = np.isfinite(X[0]) and np.isfinite(X[1]) and np.isfinite(X[2])
        Y0, Y1, Y2 = (X[0], X[1], X[2]) if good else (centre[0], centre[1], centre[2])
        rm = 0.0
        for c in range(C):
            p0, p1 = _k_proj(Ps[c], Y0, Y1, Y2)
            if sc[c]:
                e = np.sqrt((p0 - xs[c, 0]) ** 2 + (p1 - xs[c, 1]) ** 2)
                if e > rm or e != e:
                    rm = e if e == e else rm  # np.fmax ignores NaN
            res[m] = rm
        dc = np.sqrt((Y0 - centre[0]) ** 2 + (Y1 - centre[1]) ** 2 + (Y2 - centre[2]) ** 2)
        keep[m] = good and rm < gate_px and dc < region_radius_m
    return xyz, res, keep


def _pair_candidates_compiled(
    pts: list[FloatArray],
    cams: list[str],
    views: LinearViews,
    centre: FloatArray,
    region_radius_m: float,
    gate_px: float,
    ambiguity_px: float,
) -> _Candidates:
    """`_pair_candidates` through `_k_pair_candidates`."""
    C = len(cams)
    Fs = np.zeros((C, C, 3, 3))
    for a, b in itertools.combinations(range(C), 2):
        if len(pts[a]) and len(pts[b]):
            Fs[a, b] = views.fundamental(cams[a], cams[b])
    starts = np.zeros(C + 1, np.int64)
    starts[1:] = np.cumsum([len(p) for p in pts])
    flat = np.ascontiguousarray(np.concatenate(pts), dtype=np.float64).reshape(-1, 2)
    mem, dist, third, X, ka, kb, n_keys = _k_pair_candidates(
        flat,
        starts,
        np.stack([views.P[c] for c in cams]),
        Fs,
        np.asarray(centre, np.float64),
        float(region_radius_m),
        float(gate_px),
        float(ambiguity_px),
    )
    return _Candidates(mem, (mem >= 0).sum(axis=1).astype(np.int64), dist, third, X, ka, kb, int(n_keys))


def _select_compiled(
    cands: _Candidates,
    n_spots: list[int],
    *,
    gate_px: float,
    allow_pairs: bool,
    beams: tuple[FloatArray, FloatArray] | None,
    beam_tol_m: float,
) -> NDArray[np.int64]:
    """`_select` through `_k_select`."""
    if beams is None:
        bo = bd = np.zeros((0, 3))
    else:
        bo, bd = (np.ascontiguousarray(v, dtype=np.float64).reshape(-1, 3) for v in beams)
    out: NDArray[np.int64] = _k_select(
        cands.mem,
        cands.n_views,
        cands.dist,
        cands.third_px,
        cands.X,
        cands.key_a,
        cands.key_b,
        int(cands.n_keys),
        np.asarray(n_spots, np.int64),
        float(gate_px),
        bool(allow_pairs),
        beams is not None,
        bo,
        bd,
        float(beam_tol_m),
    )
    return out


def _warm_up() -> None:
    """Compile the matching kernels on a tiny synthetic rig (see `cellctl.vision._jit.warm_up`)."""
    K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 512.0], [0.0, 0.0, 1.0]])
    P = {}
    for k, cx in enumerate((-0.5, 0.0, 0.5)):
        Rt = np.c_[np.eye(3), -np.array([cx, 0.0, -2.0])]
        P[f"cam{k}"] = K @ Rt
    views = LinearViews(centre_m=np.zeros(3), P=P, rms_px={c: 0.0 for c in P})
    X = np.array([[0.0, 0.0, 0.0], [0.05, 0.02, 0.01], [-0.04, 0.03, -0.02]])
    spots = {c: _proj(Pc, X) for c, Pc in P.items()}
    beams = (
        np.tile([0.0, 0.0, -2.0], (3, 1)),
        (X - [0.0, 0.0, -2.0]) / np.linalg.norm(X - [0.0, 0.0, -2.0], axis=1)[:, None],
    )
    match_spots(spots, _NoSolver(), region_centre_m=np.zeros(3), views=views, beams=beams)
    match_spots(spots, _NoSolver(), region_centre_m=np.zeros(3), views=views)
    region_roi(views, "cam0", 0.1, beams=beams)


class _NoSolver:
    """A locator that is never asked (the warm-up's views are exact): `match_spots` only needs the protocol."""

    def locate(self, targets_px: Mapping[str, FloatArray]) -> FloatArray:
        raise NotImplementedError

    def project(self, xyz: FloatArray) -> dict[str, FloatArray]:
        raise NotImplementedError
