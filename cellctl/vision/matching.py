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
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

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
    _, _, vt = np.linalg.svd(A)
    Pn = vt[-1].reshape(3, 4)
    P = np.linalg.inv(T2) @ Pn @ T3
    P /= np.linalg.norm(P[2, :3])
    rms = float(np.sqrt(np.mean(np.sum((_proj(P, X) - x) ** 2, axis=1))))
    return P, rms


def _proj(P: FloatArray, X: FloatArray) -> FloatArray:
    h = np.c_[X, np.ones(len(X))] @ P.T
    return h[:, :2] / h[:, 2:3]


def _fundamental(Pa: FloatArray, Pb: FloatArray) -> FloatArray:
    """F with x_b^T F x_a = 0 (from the two projective maps)."""
    _, _, vt = np.linalg.svd(Pa)
    C = vt[-1]  # camera centre of a (homogeneous)
    e = Pb @ C
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    return ex @ Pb @ np.linalg.pinv(Pa)


def _triangulate(Ps: list[FloatArray], xs: list[FloatArray]) -> FloatArray:
    """Linear triangulation of M points seen by every camera in `Ps`: (M, 3)."""
    M = xs[0].shape[0]
    A = np.zeros((M, 2 * len(Ps), 4))
    for k, (P, x) in enumerate(zip(Ps, xs, strict=True)):
        A[:, 2 * k] = x[:, :1] * P[2] - P[0]
        A[:, 2 * k + 1] = x[:, 1:2] * P[2] - P[1]
    _, _, vt = np.linalg.svd(A)
    Xh = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


@dataclass(frozen=True)
class LinearViews:
    """The CSM models linearised about a centre: a 3x4 projective map per camera and its fit RMS (px)."""

    centre_m: FloatArray
    P: dict[str, FloatArray]
    rms_px: dict[str, float]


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
) -> tuple[int, int, int, int] | None:
    """Pixel box (x0, y0, x1, y1) where a cube of half-size `radius_m` about the views' centre appears in a camera.

    For `laser.detect_spots(..., roi=...)`: the spots of a shot aimed at that centre fall inside it. None when
    the box misses the image.
    """
    g = np.array([-radius_m, radius_m])
    cube = views.centre_m + np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
    px = _proj(views.P[cam], cube)
    if not np.all(np.isfinite(px)):
        return None
    W, H = image_size
    x0, y0 = (np.floor(px.min(axis=0)) - margin_px).astype(int)
    x1, y1 = (np.ceil(px.max(axis=0)) + margin_px + 1).astype(int)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def _refine_points(P: dict[str, FloatArray], pix: dict[str, FloatArray], X: FloatArray, iters: int = 3) -> FloatArray:
    """Gauss-Newton on the reprojection error through the projective maps (NaN pixels are not used)."""
    X = X.copy()
    for _ in range(iters):
        JtJ = np.zeros((len(X), 3, 3))
        Jtr = np.zeros((len(X), 3))
        for c, Pc in P.items():
            x = pix[c]
            seen = np.isfinite(x[:, 0])
            h = np.c_[X, np.ones(len(X))] @ Pc.T
            w = h[:, 2:3]
            u = h[:, :2] / w
            # d(u)/dX = (P[:2,:3] - u P[2,:3]) / w
            J = (Pc[None, :2, :3] - u[:, :, None] * Pc[None, 2:3, :3]) / w[:, :, None]
            r = np.where(seen[:, None], u - np.nan_to_num(x), 0.0)
            J = np.where(seen[:, None, None], J, 0.0)
            JtJ += np.einsum("mij,mik->mjk", J, J)
            Jtr += np.einsum("mij,mi->mj", J, r)
        ok = np.linalg.det(JtJ) > 1e-18
        dX = np.zeros_like(X)
        dX[ok] = np.linalg.solve(JtJ[ok], Jtr[ok][..., None])[..., 0]
        X -= dX
    return X


def _nearest_beam(
    X: FloatArray, beams: tuple[FloatArray, FloatArray], tol: float
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Index of the nearest beam line (in front of its origin) for each point, and whether it is within tol."""
    o, d = (np.asarray(v, float) for v in beams)
    v = X[:, None, :] - o[None]  # (M, B, 3)
    t = np.einsum("mbk,bk->mb", v, d)
    perp = np.linalg.norm(v - t[..., None] * d[None], axis=2)
    perp[t <= 0] = np.inf
    k = np.argmin(perp, axis=1)
    return k, perp[np.arange(len(X)), k] < tol


def _match_once(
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
) -> LocatedSpots:
    """One matching pass of `match_spots` (which documents the arguments), with the beams as given."""
    cams = sorted(spots)
    if len(cams) < 2:
        raise ValueError(f"matching needs spots from at least two cameras, got {cams}")
    pts: dict[str, FloatArray] = {}
    for c in cams:
        arr = np.asarray(spots[c], float).reshape(-1, 2) if np.size(spots[c]) else np.zeros((0, 2))
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"spots[{c!r}] must be (N, 2), got {np.shape(spots[c])}")
        pts[c] = arr
    centre = np.asarray(region_centre_m, float).reshape(3)
    if views is None:
        views = linearise(solver, cams, centre, min(region_radius_m, 0.25))
    P = views.P

    # Hypotheses: (views, cost, {cam: index}).
    hyps: list[tuple[int, float, dict[str, int]]] = []
    for a, b in itertools.combinations(cams, 2):
        xa, xb = pts[a], pts[b]
        if len(xa) == 0 or len(xb) == 0:
            continue
        F = _fundamental(P[a], P[b])
        la = np.c_[xa, np.ones(len(xa))] @ F.T  # epipolar lines in b of the spots in a, (Na, 3)
        nrm = np.linalg.norm(la[:, :2], axis=1, keepdims=True)
        dist = np.abs(la @ np.c_[xb, np.ones(len(xb))].T) / nrm  # (Na, Nb)
        ia, ib = np.nonzero(dist < ambiguity_px)
        if ia.size == 0:
            continue
        X = _triangulate([P[a], P[b]], [xa[ia], xb[ib]])
        inside = np.linalg.norm(X - centre, axis=1) < region_radius_m
        beam_of = np.full(len(X), -1)
        beam_px = np.zeros(len(X))
        if beams is not None:
            beam_of, on_beam = _nearest_beam(X, beams, beam_tol_m)
            inside &= on_beam
            # How far off its beam a candidate lies, as a cost (1 px per mm): when each camera missed the other's
            # true partner, a ghost pair can have a smaller epipolar distance than the true pair of the same spot
            # and still fall within the beam tolerance; the true pair lies on the beam.
            o_b, d_b = (np.asarray(v, float) for v in beams)
            v_b = X - o_b[beam_of]
            beam_px = np.linalg.norm(v_b - np.sum(v_b * d_b[beam_of], axis=1, keepdims=True) * d_b[beam_of], axis=1)
            beam_px *= 1e3
        close = dist[ia, ib] < gate_px
        # Competitors within the ambiguity band, counted among in-region candidates only.
        # With the beams known, a ghost must also fall on a beam, so competitors are counted within the gate.
        comp = inside & (close if beams is not None else True)
        cnt_a = np.bincount(ia[comp], minlength=len(xa))
        cnt_b = np.bincount(ib[comp], minlength=len(xb))
        others = [c for c in cams if c not in (a, b)]
        ks = np.nonzero(inside & close)[0]
        if ks.size == 0:
            continue
        # Third-camera confirmation for all candidates at once: nearest spot to each projection.
        third: dict[str, tuple[NDArray[np.int64], FloatArray]] = {}
        for c in others:
            if len(pts[c]) == 0:
                continue
            pc = _proj(P[c], X[ks])
            dc = np.linalg.norm(pc[:, None, :] - pts[c][None, :, :], axis=2)
            m = np.argmin(dc, axis=1)
            third[c] = (m, dc[np.arange(ks.size), m])
        for n, k in enumerate(ks):
            i, j = int(ia[k]), int(ib[k])
            members = {a: i, b: j}
            if beams is not None:
                members["__beam__"] = int(beam_of[k])
            cost = float(dist[i, j]) + float(beam_px[k])
            for c, (m, dm) in third.items():
                if dm[n] < gate_px:
                    members[c] = int(m[n])
                    cost = max(cost, float(dm[n]))
            nv = sum(1 for key in members if key != "__beam__")
            if nv == 2 and not (allow_pairs and cnt_a[i] == 1 and cnt_b[j] == 1):
                continue
            hyps.append((nv, cost, members))

    # Best first; every spot at most once. Identical triples found from different pairs collapse.
    hyps.sort(key=lambda t: (-t[0], t[1]))
    used: dict[str, set[int]] = {c: set() for c in [*cams, "__beam__"]}
    chosen: list[dict[str, int]] = []
    for _, _, mem in hyps:
        if any(i in used[c] for c, i in mem.items()):
            continue
        for c, i in mem.items():
            used[c].add(i)
        chosen.append({c: i for c, i in mem.items() if c != "__beam__"})
    M = len(chosen)
    pix = {c: np.full((M, 2), np.nan) for c in cams}
    idx = {c: np.full(M, -1, dtype=np.int64) for c in cams}
    for r, mem in enumerate(chosen):
        for c, i in mem.items():
            pix[c][r] = pts[c][i]
            idx[c][r] = i
    if M == 0:
        return LocatedSpots(np.zeros((0, 3)), pix, idx, np.zeros(0, np.int64), np.zeros(0))

    # 3D location by the CSM models, then the reprojection gate with the same models.
    if max(views.rms_px[c] for c in cams) <= linear_tol_px:
        X0 = np.zeros((M, 3))
        # Linear start per set of cameras that saw the matches (batched), then Gauss-Newton with all views.
        seen_mask = np.stack([np.isfinite(pix[c][:, 0]) for c in cams], axis=1)
        for pattern in {tuple(row) for row in seen_mask.tolist()}:
            rows = np.nonzero(np.all(seen_mask == np.array(pattern), axis=1))[0]
            cs = [c for c, on in zip(cams, pattern, strict=True) if on]
            X0[rows] = _triangulate([P[c] for c in cs], [pix[c][rows] for c in cs])
        xyz = _refine_points(P, pix, X0)
        h = {c: _proj(P[c], xyz) for c in cams}
        res = np.zeros(M)
        for c in cams:
            e = np.linalg.norm(h[c] - pix[c], axis=1)
            res = np.fmax(res, np.where(np.isfinite(pix[c][:, 0]), e, 0.0))
        good = np.all(np.isfinite(xyz), axis=1)
        keep = (
            good
            & (res < gate_px)
            & (np.linalg.norm(np.where(good[:, None], xyz, centre) - centre, axis=1) < region_radius_m)
        )
        n_views = sum(np.isfinite(pix[c][:, 0]).astype(np.int64) for c in cams)
        return LocatedSpots(
            xyz=xyz[keep],
            pixels={c: pix[c][keep] for c in cams},
            index={c: idx[c][keep] for c in cams},
            n_views=np.asarray(n_views)[keep],
            residual_px=res[keep],
        )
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
    n_views = sum(np.isfinite(pix[c][:, 0]).astype(np.int64) for c in cams)
    return LocatedSpots(
        xyz=xyz[keep],
        pixels={c: pix[c][keep] for c in cams},
        index={c: idx[c][keep] for c in cams},
        n_views=np.asarray(n_views)[keep],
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

    Raises:
        ValueError: fewer than two cameras, or spot arrays not (N, 2).
    """
    cams = sorted(spots)
    if len(cams) < 2:
        raise ValueError(f"matching needs spots from at least two cameras, got {cams}")
    centre = np.asarray(region_centre_m, float).reshape(3)
    if views is None:
        views = linearise(solver, cams, centre, min(region_radius_m, 0.25))
    kw: dict[str, Any] = {
        "region_centre_m": centre,
        "region_radius_m": region_radius_m,
        "gate_px": gate_px,
        "ambiguity_px": ambiguity_px,
        "views": views,
        "linear_tol_px": linear_tol_px,
    }
    if beams is not None and len(cams) >= 3:
        o, d = (np.asarray(v, float) for v in beams)
        # Pass 1: three-camera matches only, with a loose beam gate, to measure the frame offset.
        first = _match_once(spots, solver, allow_pairs=False, beams=(o, d), beam_tol_m=4 * beam_tol_m, **kw)
        if len(first) >= 3:
            k, _ = _nearest_beam(first.xyz, (o, d), np.inf)
            v = first.xyz - o[k]
            perp = v - np.sum(v * d[k], axis=1, keepdims=True) * d[k]
            shift = np.median(perp, axis=0)
            o = o + shift
        beams = (o, d)
    return _match_once(spots, solver, allow_pairs=allow_pairs, beams=beams, beam_tol_m=beam_tol_m, **kw)
