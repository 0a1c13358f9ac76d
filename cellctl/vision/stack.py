"""Stack geometry from located laser spots (paper 000, section IV): corner, edges, gap.

Frames and names. Points are (N, 3) in the nominal world frame (z up), m. The corner is where the top, front and
side faces of the topmost group meet. `Corner.normals` rows are the outward normals (front, side, top), the same
order as the twin's `GroupTruth.normals`; `Corner.edges` rows are unit directions from the corner along
(front ∩ top: along the front face, away from the side), (side ∩ top: along the side face, into the stack),
(front ∩ side: down).

Gap coordinates (`gap_frame`): origin at the corner, s along the front-top edge, h up along the top normal
(negative below the top), d behind the front plane (into the stack). The recipe's slot, for the topmost group,
is s in [gap_offset, gap_offset + gap_width], h in [-group_height, -group_height + gap_height], d in [0, depth].

How the gap is found and verified (Fig. 14 of the paper). A beam that crosses the front plane inside the slot's
mouth lands on the slot floor (the top of the group below), behind the front plane; a beam that crosses above it
lands on the front face (or on its rounded lip, a little behind it). With the beam's direction (from the
pan/tilt head to the spot) each spot gives the height at which its beam crossed the mouth plane. So:

- gap bottom, way 1: the height of the floor spots (spots behind the front plane, a tight horizontal cluster);
  way 2: the crossing heights of the beams on either side of the bottom edge (floor spots above, lower-face
  spots below) bracket it. Both must agree.
- gap top, way 1: the floor spots' crossing heights bound it from below (their beams passed under the top
  edge); way 2: the lowest spots on the face above (the absence of face spots below it) bound it from above.
  The bracket must be consistent (no face spot below a floor beam) and narrow.
- the slot's sides: the same bracketing along s; the gap's lateral position must match the corner + recipe.
- insertion direction: the normal of the front plane fitted to the face spots around the gap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from cellctl.faults import CornerFitFailed, GapNotFound, GapNotVerified, GapTooSmall

__all__ = [
    "EDGE_PRIOR_FITS",
    "EDGE_RADIUS_VARIATION",
    "FRAME_SIGMA_FACTOR",
    "MIN_FRAME_SIGMA_M",
    "SLOPE_SIGMA_FACTOR",
    "Corner",
    "Gap",
    "GapGeometry",
    "corner_profile_distance",
    "edge_radius_prior",
    "end_boundary_offsets",
    "finger_offset",
    "fit_corner",
    "fit_edge_profile",
    "fit_plane",
    "frame_uncertainty",
    "gap_frame",
    "locate_gap",
    "rough_gap",
    "under_edge_rise",
]

FloatArray = NDArray[np.float64]

# How far one edge's radius may be from the pallet's (`edge_radius_prior`), as a fraction of it: the bags' edges
# are frayed (the twin varies each edge's radius with its bumps, +-30 %).
EDGE_RADIUS_VARIATION = 0.3
# From this many other groups' fits on, the pallet's radius is the ceiling's and the slot ends' (`locate_gap`).
EDGE_PRIOR_FITS = 4

# The frame's part of the gap uncertainty is this many times the CSM's single-observation location sigma at the
# gap (vertical), that sigma taken at least MIN_FRAME_SIGMA_M. Calibrated on the twin: on the vision bench the
# spots near the gap were off together by up to about three such sigmas; in the daemon, where the model of a
# layer after the first is the earlier samples weighted toward the new target plus those taken at the approach,
# the located corner's height was off by up to 3.3 sigmas (2.3 mm at 0.7 mm; the default pallet's layer 1, whose
# claimed clearance then exceeded the judge's by 0.5 mm with the factor at 2 and the terms in quadrature), and by
# 4 sigmas where the sigma was smallest (1.1 mm at 0.28 mm; bench/insert_error_split.py on the pallet bench).
FRAME_SIGMA_FACTOR = 3.5
MIN_FRAME_SIGMA_M = 0.35e-3


def frame_uncertainty(location_sigma_m: float, min_sigma_m: float = MIN_FRAME_SIGMA_M) -> float:
    """How far the located spots near the gap may be off vertically all together, m (`locate_gap`'s
    `frame_uncertainty_m`), from the CSM's location sigma there, taken at least `min_sigma_m` (the daemon's:
    `MIN_FRAME_SIGMA_M`; `bench/gap_rerun.py --min-frame-sigma` tries others)."""
    return FRAME_SIGMA_FACTOR * max(float(location_sigma_m), min_sigma_m)


# The top's part from the floor spots' depth error against the mouth plane: this many CSM location sigmas (the
# vertical one), times the beams' slope. Calibrated on the twin (bench/gap_offline.py, 54 groups of the pallet
# bench's scenarios): with the CSM the slot came out up to 4.2 mm too high (with the true cameras 1.1 mm too
# low); 0.57 would have covered every group, 1.0 leaves the worst 0.6 mm inside its claim.
SLOPE_SIGMA_FACTOR = 1.0
# The least slope (drop per depth) of the beams that enter the slot for its floor to be told from what lies above
# it: at slope k a beam meets a rounded lower edge of the upper group (radius r) only within atan(1/k) of its face,
# r (1 - cos atan(1/k)) behind the mouth (k = 1: 0.29 r, 4.4 mm for the largest edge of the documented range, about
# the face tolerance); the cell's head gives 2.2-3.6 on the pallet bench (0.09 r).
MIN_BEAM_SLOPE = 1.0


class GapGeometry(Protocol):
    """What the gap search needs from a recipe (`cellctl.settings.RecipeSettings` has these fields)."""

    @property
    def group_size_m(self) -> tuple[float, float, float]: ...
    @property
    def gap_height_m(self) -> float: ...
    @property
    def gap_depth_m(self) -> float: ...
    @property
    def gap_width_m(self) -> float: ...
    @property
    def gap_offset_m(self) -> float: ...


@dataclass(frozen=True)
class Recipe:
    """A plain `GapGeometry` (for tests, benches and tools without the settings)."""

    group_size_m: tuple[float, float, float] = (0.90, 0.60, 0.12)
    gap_height_m: float = 0.040
    gap_depth_m: float = 0.10
    gap_width_m: float = 0.30
    gap_offset_m: float = 0.10


@dataclass(frozen=True)
class Corner:
    """The stack corner from three fitted planes.

    Attributes:
        point: corner, (3,), m.
        normals: outward unit normals, rows (front, side, top), (3, 3).
        edges: unit edge directions from the corner, rows (front∩top, side∩top, front∩side downwards), (3, 3).
        perpendicularity_deg: largest deviation of a pair of normals from 90 degrees.
        rms_m: weighted RMS distance of the face points to their planes (all faces).
        face_rms_m: per face (front, side, top).
        counts: points used per face (front, side, top).
        labels: per input point: 0 front, 1 side, 2 top, -1 not used.
    """

    point: FloatArray
    normals: FloatArray
    edges: FloatArray
    perpendicularity_deg: float
    rms_m: float
    face_rms_m: tuple[float, float, float]
    counts: tuple[int, int, int]
    labels: NDArray[np.int8] = field(repr=False)

    def summary(self) -> dict[str, object]:
        """Plain data for decisions and `/vision/scene`."""
        return {
            "point_m": [float(v) for v in self.point],
            "normals": self.normals.round(6).tolist(),
            "perpendicularity_deg": round(self.perpendicularity_deg, 4),
            "rms_mm": round(self.rms_m * 1e3, 3),
            "face_rms_mm": [round(v * 1e3, 3) for v in self.face_rms_m],
            "counts": list(self.counts),
        }


@dataclass(frozen=True)
class Gap:
    """A gap (slot) in the front face: where the finger goes.

    Attributes:
        centre: centre of the slot's mouth on the front plane (the insertion target), (3,), m.
        height_m: measured slot height (top minus bottom), m.
        width_m: measured width along the front face, m (the recipe's when `verified` is False).
        insertion_dir: unit direction into the stack (minus the front plane's normal), (3,).
        verified: True only when every property was found two ways and the two agree.
        bottom_h_m, top_h_m: bottom and top of the slot, height relative to the corner along the top normal, m.
        uncertainty_m: how far either edge (top, bottom) may be from where it was measured, m: the larger of
            the top's bound (half its bracket, the crossing noise, the slope, the edge radius and the frame's
            `frame_uncertainty_m` in quadrature, plus how far misplaced spots reach past it) and the floor's (the
            error of its mean plus the frame's).
        clearance_m: what the finger is sure to have above and below it when inserted at `centre`: (height -
            finger thickness) / 2 - uncertainty_m for a finger centred between the measured edges; more where
            `centre` was moved toward the better-bounded edge (`finger_offset`, `checks["centre_shift_m"]`).
        checks: the numbers behind each verification (for the decision record).
    """

    centre: FloatArray
    height_m: float
    width_m: float
    insertion_dir: FloatArray
    verified: bool
    bottom_h_m: float = float("nan")
    top_h_m: float = float("nan")
    uncertainty_m: float = float("nan")
    clearance_m: float = float("nan")
    checks: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, object]:
        """Plain data for decisions and `/vision/scene`."""
        return {
            "centre_m": [float(v) for v in self.centre],
            "height_mm": round(self.height_m * 1e3, 3),
            "width_mm": round(self.width_m * 1e3, 3),
            "insertion_dir": [round(float(v), 6) for v in self.insertion_dir],
            "verified": self.verified,
            "uncertainty_mm": round(self.uncertainty_m * 1e3, 3),
            "clearance_mm": round(self.clearance_m * 1e3, 3),
            "checks": {k: round(float(v), 6) for k, v in self.checks.items()},
        }


# --- planes ------------------------------------------------------------------------------------------------


def _as_points(points: object) -> FloatArray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or inf")
    return p


def fit_plane(points: FloatArray, weights: FloatArray | None = None) -> tuple[FloatArray, float, float]:
    """Weighted least-squares plane: (unit normal, offset d with n.x = d, weighted RMS distance).

    The normal is the eigenvector of the weighted scatter matrix with the smallest eigenvalue; its sign is
    arbitrary.

    Raises:
        ValueError: fewer than 3 points or zero total weight.
    """
    p = _as_points(points)
    if p.shape[0] < 3:
        raise ValueError(f"a plane needs at least 3 points, got {p.shape[0]}")
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    tw = float(w.sum())
    if tw <= 0:
        raise ValueError("weights sum to zero")
    c = (w[:, None] * p).sum(axis=0) / tw
    q = p - c
    S = (w[:, None] * q).T @ q / tw
    evals, evecs = np.linalg.eigh(S)
    n = evecs[:, 0]
    d = float(n @ c)
    rms = float(np.sqrt(max(evals[0], 0.0)))
    return n, d, rms


def _ransac_plane(
    p: FloatArray,
    rng: np.random.Generator,
    tol: float,
    accept: object,
    iters: int = 300,
    weights: FloatArray | None = None,
) -> tuple[FloatArray, float, NDArray[np.bool_]] | None:
    """Best plane by (weighted) inlier count among random triples whose normal passes `accept(n)`."""
    n_pts = p.shape[0]
    if n_pts < 3:
        return None
    w = np.ones(n_pts) if weights is None else weights
    idx = rng.integers(0, n_pts, size=(iters, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    # Non-degenerate triples only: nearly collinear spots (one row of a grid) define no plane.
    ok = ln > 0.25 * np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - a, axis=1) + 1e-12
    nrm[ok] /= ln[ok, None]
    best: tuple[float, FloatArray, float, NDArray[np.bool_]] | None = None
    assert callable(accept)
    for k in np.nonzero(ok)[0]:
        n = nrm[k]
        if not accept(n):
            continue
        d = float(n @ a[k])
        inl = np.abs(p @ n - d) < tol
        score = float(w[inl].sum())
        if best is None or score > best[0]:
            best = (score, n, d, inl)
    if best is None:
        return None
    return best[1], best[2], best[3]


def _orient(n: FloatArray, want: FloatArray) -> FloatArray:
    return n if float(n @ want) >= 0 else -n


def _intersect3(normals: FloatArray, offsets: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.solve(normals, offsets), dtype=np.float64)


def _perp_deg(normals: FloatArray) -> float:
    worst = 0.0
    for i, j in ((0, 1), (0, 2), (1, 2)):
        ang = np.degrees(np.arccos(np.clip(abs(float(normals[i] @ normals[j])), 0.0, 1.0)))
        worst = max(worst, 90.0 - ang)
    return float(worst)


def _expected_normals(yaw_rad: float) -> FloatArray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[-c, -s, 0.0], [s, -c, 0.0], [0.0, 0.0, 1.0]])


def fit_corner(
    points: FloatArray,
    *,
    weights_toward: FloatArray | None = None,
    yaw_rad: float | None = None,
    corner_sigma_m: float = 0.10,
    face_tol_m: float = 0.006,
    edge_margin_m: float = 0.018,
    max_perpendicularity_deg: float = 5.0,
    max_rms_m: float = 0.006,
    min_points_per_face: int = 6,
    max_depth_m: float | None = None,
    seed: int = 0,
) -> Corner:
    """Three mutually perpendicular planes (front, side, top) fitted to spots near the corner, intersected.

    Faces are found by RANSAC with the prior that the top is near horizontal and front/side near vertical
    (the stack stands on a pallet); front is the vertical face whose normal is nearest the expected front
    normal (yaw 0: -x, facing the robot). Each face is then refitted by weighted least squares with weights
    falling off as a Gaussian of the distance to the current corner estimate (the paper's preference for spots
    near the corner), leaving out spots within `edge_margin_m` of another face (rounded, frayed edges), and
    iterated with the new corner. The perpendicularity of the three normals is the diagnosis of a wrong fit.

    Args:
        points: located spots (N, 3), m.
        weights_toward: a rough corner (e.g. from the ToF survey) to weight toward from the first round.
        yaw_rad: expected stack yaw (rotation about z); None: 0 (layout default, the survey may refine it).
        corner_sigma_m: the Gaussian's sigma for the weights toward the corner.
        face_tol_m: distance from a plane for a spot to count as on that face.
        edge_margin_m: spots closer than this to another face's plane are not used (rounded edges).
        max_perpendicularity_deg: larger deviation from 90 degrees raises `CornerFitFailed`.
        max_rms_m: larger weighted RMS residual of any face raises `CornerFitFailed`.
        min_points_per_face: fewer spots on a face raises `CornerFitFailed`.
        max_depth_m: front and side spots more than this below the top are not used (pass a little less than
            the group height: the groups below lean by a few mm and are other planes).
        seed: RANSAC seed (the fit is deterministic for a given input).

    Raises:
        ValueError: points are not a finite (N, 3) array.
        CornerFitFailed: a face has too few spots, the planes are not perpendicular, or the residual is high.
    """
    p = _as_points(points)
    if p.shape[0] < 3 * min_points_per_face:
        raise CornerFitFailed(
            f"{p.shape[0]} spots; need at least {3 * min_points_per_face} for three faces", spots=p.shape[0]
        )
    rng = np.random.default_rng(seed)
    exp_n = _expected_normals(0.0 if yaw_rad is None else yaw_rad)
    cos_tilt = np.cos(np.radians(25.0))
    w0 = None
    if weights_toward is not None:
        c0 = np.asarray(weights_toward, dtype=float).reshape(3)
        w0 = np.exp(-0.5 * np.sum((p - c0) ** 2, axis=1) / (2.0 * corner_sigma_m) ** 2)

    # 1. Top: near-horizontal planes; of the well-supported ones, the highest (the gap floor is horizontal too).
    cands = []
    taken = np.zeros(p.shape[0], bool)
    for _ in range(6):
        r = _ransac_plane(
            p[~taken], rng, face_tol_m, lambda n: abs(n[2]) > cos_tilt, weights=None if w0 is None else w0[~taken]
        )
        if r is None:
            break
        n, d, inl_sub = r
        inl = np.zeros(p.shape[0], bool)
        inl[np.nonzero(~taken)[0][inl_sub]] = True
        taken |= inl
        n = _orient(n, exp_n[2])
        d = float(n @ p[inl].mean(axis=0))
        cands.append((int(inl.sum()), d, n, inl))
        if inl.sum() < min_points_per_face:
            break
    # The top is the highest surface: (almost) no spot lies above it. That rejects the gap floor and planes
    # through one row of spots on a vertical face.
    cands = [
        c
        for c in cands
        if c[0] >= min_points_per_face and np.sum(p @ c[2] - c[1] > 3 * face_tol_m) <= max(3, 0.02 * p.shape[0])
    ]
    if not cands:
        raise CornerFitFailed("no near-horizontal top face among the spots", spots=p.shape[0])
    top = max(cands, key=lambda c: c[0])
    n_top, d_top = top[2], top[1]
    below = (p @ n_top - d_top) < -face_tol_m * 0.5

    # 2. Vertical faces among the spots below the top: the best, then the best perpendicular to it.
    rest = p[below]
    w_rest = None if w0 is None else w0[below]
    if rest.shape[0] < 2 * min_points_per_face:
        raise CornerFitFailed(f"only {rest.shape[0]} spots below the top face", spots=int(rest.shape[0]))
    r1 = _ransac_plane(rest, rng, face_tol_m, lambda n: abs(n[2]) < 0.42, weights=w_rest)
    if r1 is None:
        raise CornerFitFailed("no vertical face among the spots below the top")
    n1, d1, inl1 = r1
    rest2 = rest[~inl1]
    w_rest2 = None if w_rest is None else w_rest[~inl1]
    r2 = _ransac_plane(
        rest2, rng, face_tol_m, lambda n: abs(n[2]) < 0.42 and abs(float(n @ n1)) < 0.34, weights=w_rest2
    )
    if r2 is None:
        raise CornerFitFailed("only one vertical face among the spots: need front and side")
    n2, d2, _ = r2
    # Which is front: nearest to the expected front normal (up to sign).
    if abs(float(n1 @ exp_n[0])) >= abs(float(n2 @ exp_n[0])):
        nf, df, ns, ds = n1, d1, n2, d2
    else:
        nf, df, ns, ds = n2, d2, n1, d1
    if float(nf @ exp_n[0]) < 0:
        nf, df = -nf, -df
    if float(ns @ exp_n[1]) < 0:
        ns, ds = -ns, -ds
    N = np.array([nf, ns, n_top])
    D = np.array([df, ds, d_top])

    # 3. Weighted refinement about the corner.
    labels = np.full(p.shape[0], -1, dtype=np.int8)
    face_rms = [0.0, 0.0, 0.0]
    counts = [0, 0, 0]
    try:
        corner = _intersect3(N, D)
    except np.linalg.LinAlgError:
        raise CornerFitFailed("the three faces do not meet in a point (parallel planes)") from None
    for _ in range(4):
        dist = p @ N.T - D  # signed, outward positive, (N, 3)
        w = np.exp(-0.5 * np.sum((p - corner) ** 2, axis=1) / corner_sigma_m**2)
        newN, newD = N.copy(), D.copy()
        labels[:] = -1
        for f in range(3):
            others = [g for g in range(3) if g != f]
            on_face = np.abs(dist[:, f]) < face_tol_m
            # Behind the other faces by more than the margin: away from the rounded edges, and on this face.
            inside = np.all(dist[:, others] < -edge_margin_m, axis=1)
            m = on_face & inside
            if max_depth_m is not None and f != 2:
                m &= dist[:, 2] > -max_depth_m
            counts[f] = int(m.sum())
            if counts[f] < min_points_per_face:
                raise CornerFitFailed(
                    f"{['front', 'side', 'top'][f]} face has {counts[f]} spots away from the edges; need "
                    f"{min_points_per_face}",
                    face=["front", "side", "top"][f],
                    spots=counts[f],
                    counts=counts,
                )
            n, d, _ = fit_plane(p[m], w[m])
            n = _orient(n, N[f])
            d = float(n @ (w[m, None] * p[m]).sum(axis=0) / w[m].sum())
            res = p[m] @ n - d
            # One robust pass: drop spots beyond 3 sigma (min 1.5 mm) and refit.
            sig = max(1.5e-3, 3.0 * float(np.sqrt(np.average(res**2, weights=w[m]))))
            keep = np.abs(res) < sig
            if keep.sum() >= min_points_per_face:
                mi = np.nonzero(m)[0][keep]
                n, d, _ = fit_plane(p[mi], w[mi])
                n = _orient(n, N[f])
                d = float(n @ (w[mi, None] * p[mi]).sum(axis=0) / w[mi].sum())
            else:
                mi = np.nonzero(m)[0]
            labels[mi] = f
            counts[f] = int(mi.size)
            res = p[mi] @ n - d
            face_rms[f] = float(np.sqrt(np.average(res**2, weights=w[mi])))
            newN[f], newD[f] = n, d
        N, D = newN, newD
        try:
            new_corner = _intersect3(N, D)
        except np.linalg.LinAlgError:
            raise CornerFitFailed("the three faces do not meet in a point (parallel planes)") from None
        moved = float(np.linalg.norm(new_corner - corner))
        corner = new_corner
        if moved < 1e-5:
            break

    perp = _perp_deg(N)
    rms = float(np.sqrt(np.mean(np.square(face_rms))))
    ctx = {"perpendicularity_deg": perp, "face_rms_m": face_rms, "counts": counts}
    if perp > max_perpendicularity_deg:
        raise CornerFitFailed(f"faces {perp:.2f} deg off perpendicular (limit {max_perpendicularity_deg})", **ctx)
    if max(face_rms) > max_rms_m:
        raise CornerFitFailed(f"plane residual {max(face_rms) * 1e3:.2f} mm above {max_rms_m * 1e3:.2f} mm", **ctx)

    # Edges: cross products of the normals, oriented away from the corner into each face's spots.
    e_ft = np.cross(N[0], N[2])
    e_st = np.cross(N[1], N[2])
    e_fs = np.cross(N[0], N[1])
    edges = []
    for e, f in ((e_ft, 0), (e_st, 1)):
        e = e / np.linalg.norm(e)
        if float((p[labels == f] - corner).mean(axis=0) @ e) < 0:
            e = -e
        edges.append(e)
    e_fs = e_fs / np.linalg.norm(e_fs)
    edges.append(e_fs if float(e_fs @ N[2]) < 0 else -e_fs)
    return Corner(
        point=corner,
        normals=N,
        edges=np.array(edges),
        perpendicularity_deg=perp,
        rms_m=rms,
        face_rms_m=(face_rms[0], face_rms[1], face_rms[2]),
        counts=(counts[0], counts[1], counts[2]),
        labels=labels,
    )


# --- gap ---------------------------------------------------------------------------------------------------


def refit_or_keep(points: FloatArray, before: Corner | None, **fit_kw: Any) -> tuple[Corner, CornerFitFailed | None]:
    """The corner refitted to `points` (`fit_corner`'s keywords), or `before` with the refit's error where it fails.

    `before` is the corner found before a rescan that shot the slot only (None otherwise: a failed fit raises). Such
    a rescan adds spots across the mouth to those the corner was found from; refitted on them all, the corner can
    fail where it had passed (on the pallet bench the slot's 800 extra spots left the RANSAC no side face, and
    every further slot-only rescan added more). The corner found before stands then.

    Raises:
        CornerFitFailed: the fit fails and there is no corner from before.
    """
    try:
        return fit_corner(points, **fit_kw), None
    except CornerFitFailed as exc:
        if before is None:
            raise
        return before, exc


def gap_frame(corner: Corner) -> FloatArray:
    """Rotation (3, 3) whose rows are the gap frame's axes (s along the front edge, h up, d into the stack).

    The axes are made orthonormal about the front normal (d = -front normal exactly; h = top normal made
    perpendicular to it; s = h x d... oriented along the front-top edge).
    """
    d = -corner.normals[0] / np.linalg.norm(corner.normals[0])
    h = corner.normals[2] - (corner.normals[2] @ d) * d
    h /= np.linalg.norm(h)
    s = np.cross(h, d)
    if float(s @ corner.edges[0]) < 0:
        s = -s
    return np.array([s, h, d])


def rough_gap(corner: Corner, recipe: GapGeometry) -> Gap:
    """Where the recipe says the topmost gap is, from the corner alone (paper Step 3; not verified)."""
    R = gap_frame(corner)
    G = float(recipe.group_size_m[2])
    s_mid = recipe.gap_offset_m + recipe.gap_width_m / 2
    h_mid = -G + recipe.gap_height_m / 2
    centre = corner.point + s_mid * R[0] + h_mid * R[1]
    return Gap(
        centre=centre,
        height_m=float(recipe.gap_height_m),
        width_m=float(recipe.gap_width_m),
        insertion_dir=R[2].copy(),
        verified=False,
        bottom_h_m=-G,
        top_h_m=-G + recipe.gap_height_m,
    )


def _densest(values: FloatArray, width: float) -> tuple[float, int]:
    """Centre and count of the densest window of `width` in a 1-D sample."""
    v = np.sort(values)
    j = np.searchsorted(v, v + width, side="right")
    counts = j - np.arange(v.size)
    k = int(np.argmax(counts))
    sel = v[k : j[k]]
    return float(np.median(sel)), int(counts[k])


def _floor_height(values: FloatArray, width: float, share: float = 0.3, min_count: int = 3) -> float:
    """The slot floor's height among the heights of the spots behind the mouth: the highest dense cluster.

    Behind the mouth the beams (descending from the head above the stack at slopes of 1 and more) can only end
    on the lower group: on its top (the floor), on its rounded front edge and, where it stands recessed (lean),
    on its face, all at or below the floor; nothing they can reach there lies above it (the upper group's
    rounded lower edge faces away from them, within a face tolerance of the mouth). A face row can be denser
    in height than the floor's strip (pallet bench: 24 face spots 11.5 mm below a 12-spot strip, 3.1 mm more
    clearance claimed than there was), so the densest cluster, or the one nearest the recipe's floor, is not the
    floor. Every cluster with at least `share` of the densest one's count and `min_count` spots is a candidate;
    a sparser one above the floor is scatter. The two mistakes are not alike: a spurious cluster taken for the
    floor between the true floor and the slot's top shrinks the slot that is claimed (the top is measured on its
    own), and against one at or above the top stand the verification's checks of the floor against the
    recipe's and against the face pattern under it; a face row taken for the floor sends the blade low with a
    self-consistent slot that passes them.
    """
    v = np.sort(values)
    j = np.searchsorted(v, v + width, side="right")
    counts = j - np.arange(v.size)
    need = max(share * counts.max(), min_count)
    dense = np.flatnonzero(counts >= need)
    if dense.size == 0:
        k = int(np.argmax(counts))
        return float(np.median(v[k : j[k]]))
    # The highest candidate's densest window: among the windows that start within one width of the highest
    # dense window's start, the densest (its median is the cluster's centre).
    top = int(dense[-1])
    near = np.flatnonzero((v >= v[top] - width) & (counts >= need))
    k = int(near[np.argmax(counts[near])])
    return float(np.median(v[k : j[k]]))


def locate_gap(
    points: FloatArray,
    corner: Corner,
    recipe: GapGeometry,
    *,
    beam_origins: FloatArray | None = None,
    finger_thickness_m: float = 0.012,
    finger_width_m: float = 0.20,
    min_clearance_m: float = 0.006,
    face_tol_m: float = 0.004,
    floor_tol_m: float = 0.0025,
    lip_margin_m: float = 0.015,
    max_bracket_m: float = 0.006,
    max_bottom_bracket_m: float = 0.020,
    max_lateral_error_m: float = 0.015,
    lateral_margin_m: float = 0.010,
    min_side_spots: int = 2,
    min_wall_spots: int = 3,
    min_floor_spots: int = 3,
    frame_uncertainty_m: float = 0.0,
    floor_bias_m: float = 0.0005,
    lateral_sigma_m: float = 0.002,
    location_sigma_m: float = 0.0,
    edge_radius_max_m: float = 0.03,
    edge_radius_margin_m: float = 0.001,
    top_radius_variation: float = 0.0,
    min_edge_spots: int = 8,
    offset_finger: bool = True,
    edge_radius_fits_m: Sequence[float] = (),
) -> Gap:
    """The topmost gap from the spots on and in the front face, verified two ways (see the module docstring).

    Args:
        points: located spots (N, 3), m (all of them; the ones near the recipe's slot are used).
        corner: the fitted corner of the topmost group.
        recipe: slot geometry (group height, gap offset, width, nominal height, depth).
        beam_origins: where each spot's beam left the pan/tilt head, (N, 3) or (3,), m. Needed for the
            crossing heights; without it the top of the slot can only be bounded by the face spots, and the
            gap is not verified.
        finger_thickness_m: blade thickness, m.
        finger_width_m: blade width (along the face), m: where the mouth must be open when the slot's ends are not
            resolved.
        min_clearance_m: the finger must be sure of this much above and below it.
        face_tol_m: a spot within this of the front plane is on the face.
        floor_tol_m: a spot within this of the floor height is on the floor.
        lip_margin_m: spots closer than this to the slot's sides (along s) are not used for heights.
        max_bracket_m: a bracket on the slot's top wider than this is not a verification (the top is estimated
            from it).
        max_bottom_bracket_m: the same for the bottom's face pattern (the floor spots measure the bottom; the
            pattern only confirms it). The lower group's rounded front edge leaves a bracket about its radius
            wide: the face spots stop a radius below the floor and the nose under the upper group's overhang is
            seen by too few cameras to be located (12 mm brackets on 12.7 mm edges on the pallet bench).
        max_lateral_error_m: how far the slot's centre may be from the corner + recipe's (a side bracket wider
            than twice this does not resolve the side; the open-path check widens the blade's span by it).
        lateral_margin_m: the blade's span must stay this far inside every resolved side and the recipe's slot.
        min_side_spots: a face/entered boundary places a side only with this many spots on either side of it.
        min_wall_spots: an end wall places a side only with this many spots on its plane.
        min_floor_spots: fewer floor spots raises `GapNotFound`.
        frame_uncertainty_m: how far the located spots near the gap may be off vertically all together (the CSM
            location error and the cameras' remaining shake: `frame_uncertainty` of
            `cellctl.csm.CsmSolver.location_sigma_m`), m. It moves both edges alike: it adds to the floor's bound
            in full and to the top's in quadrature with its other, independent terms.
        floor_bias_m: how far the floor's height may be from the floor's plane under the finger (bumps), m; the
            rounded front edge's share is fitted (`fit_edge_profile`) and its spread is in the bound.
        lateral_sigma_m: sigma of the slot's lateral centre from the corner and the recipe alone, m (weighs it
            against the sides measured in the spot pattern).
        location_sigma_m: the CSM's single-spot location sigma near the gap, m. The floor spots (seen through the
            mouth) and the face spots that place the mouth's plane are off against each other in depth by about
            this much, and the beams' slope (2-3 for a head above the stack) multiplies a depth error into the
            crossing heights that bound the top: `SLOPE_SIGMA_FACTOR` times it is added to the top's bound.
        edge_radius_max_m: the largest edge radius of the bags (the scenario key's range), m: the search range of
            the edge fit, and the fallback without spots at the lower group's edge.
        edge_radius_margin_m: added to the fitted radius's spread for the top's bound (`u_round`), m.
        top_radius_variation: the ceiling edge's radius may exceed the range's upper end by this fraction of it in
            the top's bound (the bags' fraying, `EDGE_RADIUS_VARIATION`); 0, the daemon's: the 3 mm minimum
            clearance is the margin (README, known limits session 13: 0.3 holds every saved attempt's bound and
            finds 7 of 236 groups fewer).
        offset_finger: where the middle of the measured slot leaves less than `min_clearance_m`, move the finger
            toward the better-bounded edge (`finger_offset`); False keeps it in the middle (the daemon's first
            attempt of a round: a rescan's extra spots measure the slot better than the move makes room).
        min_edge_spots: fewer spots at the lower group's front edge than this: the radius is not fitted.
        edge_radius_fits_m: the edge-radius fits of the pallet's (or recipe's) other groups, the latest attempt's
            of each (`checks["edge_radius_fit_m"]`), m: their median (`edge_radius_prior`) is the radius of the
            ceiling's and the slot ends' edges from `EDGE_PRIOR_FITS` of them on, and before that where this
            attempt's own fit collapsed (`checks["edge_radius_from_prior"]`). Empty: the own fit alone. (A group's
            own earlier attempts fit the same edge from the same spots: they collapse together.)

    Raises:
        ValueError: malformed points or beam origins, a `top_radius_variation` that is not a fraction >= 0.
        GapNotFound: no floor spots behind the front plane where the recipe puts the slot.
        GapNotVerified: the two ways disagree, or a bracket is too wide to trust.
        GapTooSmall: the verified gap leaves less than `min_clearance_m` above or below the finger.
    """
    p = _as_points(points)
    prior = edge_radius_prior(edge_radius_fits_m)  # (raises on a fit that is not a radius)
    if not (math.isfinite(top_radius_variation) and top_radius_variation >= 0.0):  # below 0 would shrink the bound
        raise ValueError(f"top_radius_variation must be a fraction >= 0, got {top_radius_variation!r}")
    R = gap_frame(corner)
    q = (p - corner.point) @ R.T  # (s, h, d)
    s, h, d = q[:, 0], q[:, 1], q[:, 2]
    G = float(recipe.group_size_m[2])
    s0n, s1n = recipe.gap_offset_m, recipe.gap_offset_m + recipe.gap_width_m
    gh_n = float(recipe.gap_height_m)
    checks: dict[str, float] = {}

    # 1. Front plane near the gap. Its orientation is the corner's front normal made perpendicular to the top
    # (a plane fitted to a band a few cm high tilts by degrees with the bumps; the corner fit is constrained by
    # three faces). Its offset is the median depth of the face spots just above the slot's mouth: that is the
    # plane the beams cross there (the mouth plane), and every crossing height is measured on it.
    n_top = corner.normals[2] / np.linalg.norm(corner.normals[2])
    nf = corner.normals[0] - (corner.normals[0] @ n_top) * n_top
    nf /= np.linalg.norm(nf)
    h_lip_n = -G + gh_n + lip_margin_m
    face_top = (
        (s > s0n - 0.03)
        & (s < s1n + 0.03)
        & (np.abs(d) < face_tol_m * 2)
        & (h > h_lip_n)
        & (h < min(h_lip_n + 0.04, -lip_margin_m))
    )
    insertion_dir = -nf
    checks["front_spots"] = float(face_top.sum())
    origin = corner.point
    if face_top.sum() >= 6:
        dist = p[face_top] @ nf
        d_loc = float(np.median(dist))
        checks["front_offset_m"] = float(nf @ corner.point) - d_loc
        checks["front_rms_m"] = float(np.sqrt(np.mean((dist - d_loc) ** 2)))
        origin = corner.point - (float(nf @ corner.point) - d_loc) * nf
    ax_d = -nf
    ax_h = n_top - (n_top @ ax_d) * ax_d
    ax_h /= np.linalg.norm(ax_h)
    ax_s = np.cross(ax_h, ax_d)
    if float(ax_s @ R[0]) < 0:
        ax_s = -ax_s
    R = np.array([ax_s, ax_h, ax_d])
    q = (p - origin) @ R.T
    s, h, d = q[:, 0], q[:, 1], q[:, 2]

    # Beam directions in the gap frame: the crossing of the mouth plane (d = 0) is spot - d * (dir / dir_d).
    if beam_origins is not None:
        o = np.asarray(beam_origins, dtype=float)
        o = np.broadcast_to(o.reshape(-1, 3), p.shape) if o.size == 3 else o
        if o.shape != p.shape:
            raise ValueError(f"beam_origins must be (3,) or (N, 3) like points, got {np.shape(beam_origins)}")
        b = (p - o) @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            ks = b[:, 0] / b[:, 2]
            kh = b[:, 1] / b[:, 2]
        valid_beam = b[:, 2] > 1e-6  # beam goes into the stack
    else:
        ks = kh = np.zeros(p.shape[0])
        valid_beam = np.zeros(p.shape[0], bool)

    # 2. Floor spots: behind the face, in the slot's s range, in a tight horizontal cluster near -G.
    in_s = (s > s0n + lip_margin_m) & (s < s1n - lip_margin_m)
    deep = in_s & (d > face_tol_m) & (d < recipe.gap_depth_m + 0.01) & (np.abs(h + G) < gh_n)
    if deep.sum() < min_floor_spots:
        raise GapNotFound(
            f"{int(deep.sum())} spots behind the front plane where the recipe puts the slot; need {min_floor_spots}",
            deep_spots=int(deep.sum()),
        )
    h_f0 = _floor_height(h[deep & (d < recipe.gap_depth_m - 0.01)], 2 * floor_tol_m)
    floor = deep & (np.abs(h - h_f0) < floor_tol_m)
    if floor.sum() < min_floor_spots:
        raise GapNotFound(f"no floor: {int(floor.sum())} spots at one height behind the front plane")
    # Way 1 for the bottom: the floor height (mean of the cluster; the floor is flat in the slot).
    h_bot_1 = float(np.mean(h[floor]))
    checks["floor_spots"] = float(floor.sum())
    checks["bottom_floor_h_m"] = h_bot_1
    checks["floor_spread_m"] = float(np.std(h[floor]))

    if not valid_beam[floor].any():
        raise GapNotVerified("no beam origins: the slot's top cannot be bracketed", floor_spots=int(floor.sum()))

    # Crossing heights of every beam at the mouth plane (d = 0) and at the lower face's plane.
    h_cross = h - d * kh
    s_cross = s - d * ks
    # 3. Top, two ways: the beams that went in crossed the mouth below the top (way 1); the face and lip spots
    # above the slot crossed above it, and there are no face spots below it (way 2). The threshold that best
    # separates the two sets is the top; how many fall on the wrong side and how wide the empty bracket around
    # it is tell whether the two ways agree.
    lip_depth = 2.0 * lip_margin_m
    # Spots at the floor's height are floor spots (or on the lower group's rounded front edge) whether or not
    # they fell inside the floor's tolerance: on the lower layers the located spots scatter by 1.5 mm and more,
    # and a fixed 2.5 mm band let the floor's tail (and the floor spots just behind the mouth, d < face_tol)
    # into the face-above set, where their low crossing heights counted as face spots below the top. A face
    # spot cannot lie within a few floor sigmas of the floor unless the slot is closed (then no verification
    # can pass anyway: the bracket on the top widens, and its half-width is in the uncertainty).
    # The floor's noise from a window wider than its tolerance (the std inside +-floor_tol saturates near
    # floor_tol / sqrt(3) when the spots scatter more than that), robustly (the lip spots the edge rounding puts
    # behind the mouth fall in the window too).
    near_floor = deep & (np.abs(h - h_bot_1) < 3.0 * floor_tol_m)
    sig_floor = 1.4826 * float(np.median(np.abs(h[near_floor] - np.median(h[near_floor]))))
    floor_band = max(floor_tol_m, 4.0 * sig_floor)
    checks["floor_band_m"] = floor_band
    upper = (
        in_s
        & valid_beam
        & ~floor
        & (h > h_bot_1 + floor_band)
        & (d < lip_depth)
        & (d > -face_tol_m)
        & (h < -G + 2 * gh_n + 0.02)
    )
    fl = floor & valid_beam
    entered = fl | (
        in_s
        & valid_beam
        & (d >= lip_depth)
        & (d < recipe.gap_depth_m + 0.01)
        & (h > h_bot_1 - floor_tol_m)
        & (h < -G + 2 * gh_n)
    )
    if not upper.any():
        raise GapNotVerified("no spots on the face above the slot: the top is not bounded from above")
    # Noise of a crossing height: the floor's spread, amplified by the beam slope.
    sig_h = max(float(np.std(h[floor])), 2e-4)
    slope = float(np.median(np.abs(kh[fl])))
    sig_cross = sig_h * float(np.sqrt(1.0 + slope**2))
    checks["beam_slope"] = slope
    h_top, top_bracket, top_bad = _boundary(h_cross[entered], h_cross[upper])
    top_span = _wrong_side_span(h_cross[entered], h_cross[upper], h_top)
    checks["top_wrong_span_m"] = top_span
    n_top = int(entered.sum() + upper.sum())
    checks["top_h_m"] = h_top
    checks["top_bracket_m"] = top_bracket
    checks["top_misplaced"] = float(top_bad)
    checks["entered_spots"] = float(entered.sum())
    checks["upper_spots"] = float(upper.sum())
    checks["sigma_cross_m"] = sig_cross

    # 4. Bottom, way 2: beams on the lower group's face (below the floor) crossed its plane below the floor
    # height; floor beams crossed it above. The lower face may stand a few mm proud or recessed (lean).
    lower = in_s & valid_beam & (h < h_bot_1 - floor_tol_m) & (h > h_bot_1 - 0.04) & (np.abs(d) < 0.015)
    far_low = lower & (h < h_bot_1 - lip_margin_m)
    # The floor's lower tail (spots at the floor's height, behind the lower face) is not the lower face: its
    # beams went in, and counted as face spots they put floor crossings on the wrong side of the bottom edge.
    d_face = float(np.median(d[far_low])) if far_low.any() else 0.0
    # Nor are the spots on its rounded front edge (behind the face, below the floor): their beams crossed the
    # face's plane above the floor, and counted as face spots they put the bottom edge up to the radius high.
    lower &= ~((np.abs(h - h_bot_1) < floor_band) & (d > d_face + face_tol_m))
    lower &= ~((d > d_face + face_tol_m) & (h > h_bot_1 - edge_radius_max_m))
    bot_2 = bot_bracket = float("nan")
    bot_bad = 0
    if lower.sum() >= 2:
        d_low = float(np.median(d[far_low])) if far_low.any() else float(np.median(d[lower]))
        hc_low = h - (d - d_low) * kh
        # Floor beams: every spot on the floor plane from the lower face inwards -- where the lower group stands
        # proud of the top group, the strip of its top in front of the mouth counts too.
        fl_b = (
            in_s
            & valid_beam
            & (np.abs(h - h_bot_1) < floor_tol_m)
            & (d > d_low + 0.5 * floor_tol_m)
            & (d < recipe.gap_depth_m + 0.01)
        )
        bot_2, bot_bracket, bot_bad = _boundary(hc_low[lower], hc_low[fl_b | fl])
        checks["lower_face_d_m"] = d_low
    checks["bottom_pattern_h_m"] = bot_2
    checks["bottom_bracket_m"] = bot_bracket
    checks["bottom_misplaced"] = float(bot_bad)

    # 4b. The rounded ceiling edge. Seen from the head the edge over the mouth is concave: beams crossing the mouth
    # up to `under_edge_rise(r, k)` above the upper group's flat underside pass under it into the slot, so the
    # boundary found above is that much high (7-8 mm for r = 10 mm at the bench's slopes of 2-3.6). The radius is
    # not visible up there (the arc faces away from the beams below its tangent point); the lower group's front
    # edge, convex and fully lit, shows it: its spots drop off the floor toward the face along the same arc
    # (the bags' edges are alike). Fitted there, the top comes down by the rise, and what the fit leaves open is
    # in the uncertainty (`u_round`); without spots there the rise for half of `edge_radius_max_m` is taken, give
    # or take that much.
    d_edge = float(checks.get("lower_face_d_m", 0.0))
    near_edge = (
        in_s
        & valid_beam
        & (d - d_edge > -face_tol_m)
        & (d - d_edge < edge_radius_max_m + 0.01)
        & (h - h_bot_1 > -(edge_radius_max_m + 0.005))
        & (h - h_bot_1 < floor_band)
    )
    checks["edge_spots"] = float(near_edge.sum())
    floor_shift = floor_shift_spread = 0.0
    if near_edge.sum() >= min_edge_spots:
        r_edge, floor_shift, r_spread, floor_shift_spread = fit_edge_profile(
            d[near_edge] - d_edge, h[near_edge] - h_bot_1, edge_radius_max_m, 2.0 * floor_tol_m
        )
        checks["edge_radius_fit_m"] = r_edge
    else:
        r_edge, r_spread = 0.5 * edge_radius_max_m, 0.5 * edge_radius_max_m
    # The fit is of this slot's lower edge; the ceiling's and the slot ends' edges are others of the same bags, and
    # the pallet's radius (the median of its other groups' fits) estimates them better once it rests on a few: one
    # fit also fails low, where spots on the arc come out up to 3 mm back along their beams (toward the head) and
    # lie in the air outside the true profile, where a sharper edge fits them -- on whole-pallet dumps 0-2 mm for
    # edges of 6.5-10 mm, the top then 4-7 mm high and the claims 3.9-4.4 mm over the truth (bench/gap_offline.py).
    # Before `EDGE_PRIOR_FITS` fits the pallet's radius stands in only for such a collapse: a fit whose upper end is
    # below the band its edges span (`EDGE_RADIUS_VARIATION`). Either way the range kept covers the fit as well.
    r_other, r_other_lo, r_other_hi = r_edge, r_edge - r_spread, r_edge + r_spread
    if prior is not None and (
        len(edge_radius_fits_m) >= EDGE_PRIOR_FITS
        or r_edge + r_spread + edge_radius_margin_m < (1.0 - EDGE_RADIUS_VARIATION) * prior
    ):
        r_other = prior
        r_other_lo, r_other_hi = min(prior, r_edge) - r_spread, max(prior, r_edge) + r_spread
        checks["edge_radius_from_prior"] = 1.0
    checks["floor_shift_m"] = floor_shift
    checks["floor_shift_spread_m"] = floor_shift_spread
    h_bot_1 += floor_shift
    checks["bottom_floor_h_m"] = h_bot_1
    checks["top_boundary_h_m"] = h_top  # where the beams that went in and the face above meet
    rise = under_edge_rise(r_other, slope)
    # Bottom way 2 on a rounded floor edge: the "face" spots within the face tolerance include the arc's lower
    # part and the floor's spots within its tolerance the arc's upper part, so the pattern's boundary on the face's
    # plane sits above the floor between the two sets' ends on the arc (`_bottom_pattern_offset`), known to the
    # fit's spread.
    bot_offset = _bottom_pattern_offset(r_edge, slope, face_tol_m, floor_tol_m)
    bot_offset_tol = (
        max(
            abs(_bottom_pattern_offset(r_edge + r_spread, slope, face_tol_m, floor_tol_m) - bot_offset),
            abs(_bottom_pattern_offset(max(r_edge - r_spread, 0.0), slope, face_tol_m, floor_tol_m) - bot_offset),
        )
        + 1e-3
    )
    checks["bottom_pattern_offset_m"] = bot_offset
    r_hi = min(r_other_hi * (1.0 + top_radius_variation) + edge_radius_margin_m, edge_radius_max_m)
    u_round = under_edge_rise(r_hi, slope) - rise
    h_top -= rise
    checks["edge_radius_m"] = r_other
    checks["edge_radius_spread_m"] = r_spread
    checks["top_rise_m"] = rise
    checks["top_h_m"] = h_top

    # 5. Sides, along s, among beams that crossed the mouth's height band: entered vs on the face beside.
    band = valid_beam & (h_cross > h_bot_1 + 0.01) & (h_cross < h_top - 0.003)
    # Went in: more than a face tolerance behind the plane (floor, or the slot's end wall for beams travelling
    # toward it). On the end the beams travel away from, the rounded vertical edge is concave seen from the head
    # (as the ceiling's, 4b): beams crossing the face up to `under_edge_rise(r, k)` outside the end (k the beams'
    # lateral slope) pass beside its arc into the slot, so the boundary found there is outside the true end
    # (6-7 mm for r = 10 mm at the bench's slopes of 1.2-1.6) and over-states the blade's room. It is moved in by
    # that (`end_boundary_offsets`, the fitted radius of 4b), and what the fit leaves open widens its bracket.
    near_s = (s > s0n - 0.06) & (s < s1n + 0.06)
    went_in = band & near_s & (d >= face_tol_m) & (d < recipe.gap_depth_m + 0.01) & (h > h_bot_1 - floor_tol_m)
    on_face = band & near_s & (d < face_tol_m) & (d > -2 * face_tol_m)
    # For the boundary that places a side, each set only what can be nothing else. On the side the beams travel
    # away from, a beam that went in near it lands on the floor: a spot behind the face tolerance above the
    # floor's band is the face beside the slot pushed in by its rounded edges (the slot's rounded end, the
    # group's bottom edge beside the slot). And a spot at the floor's height within the face tolerance is on the
    # floor just behind the mouth, not on a face (see `blocking` below). On the saved spots of the pallet bench
    # such spots put sides 24-45 mm off (scenarios 3, 25, 28) and most others 1-2 mm outward.
    face_b = on_face & (h > h_bot_1 + floor_band)
    in_b = went_in & (np.abs(h - h_bot_1) < floor_band)
    sides: list[tuple[str, float, float, int]] = []  # (name, edge, bracket, misplaced), for the centre
    raw_sides: list[tuple[str, float, float, int]] = []  # from the uncut sets: still checked for the blade's room
    side_sigma: list[float] = []  # of each side's lateral centre
    walls_seen: list[str] = []
    wall_sigma: dict[str, float] = {}
    r_lo = max(r_other_lo - edge_radius_margin_m, 0.0)
    r_hi_s = min(r_other_hi + edge_radius_margin_m, edge_radius_max_m)
    for name, want, face_sel, in_sel in (
        ("left", s0n, s_cross < s0n + 0.03, s_cross < s0n + 0.08),
        ("right", s1n, s_cross > s1n - 0.03, s_cross > s1n - 0.08),
    ):
        # The end wall the beams travel toward catches the beams that entered near it: its spots stand on one
        # plane s = side. Where it has spots, that plane is the side (like the floor for the bottom).
        toward = (np.median(ks[fl]) > 0) == (name == "right") if fl.any() else False
        # Spots at the floor's height are not the wall's: on the lower layers the floor's tail (see `upper`)
        # formed a denser cluster than the wall's spots, 12-20 mm inside the true side. Without wall spots above
        # the floor's band the side is not resolved by the wall (ambiguous evidence is no evidence).
        wall = (
            band
            & (d >= face_tol_m)
            & (d < recipe.gap_depth_m)
            & (np.abs(s - want) < 0.03)
            & ~floor
            & (np.abs(h - h_bot_1) > floor_band)
        )
        face_m, in_m = on_face & face_sel, went_in & in_sel
        edge, br, bad = float("nan"), float("inf"), 0
        raw = (edge, br, bad)
        if toward and wall.sum() >= 3:
            walls_seen.append(name)
            s_w, n_w = _densest(s[wall], 2 * floor_tol_m)
            on_wall = wall & (np.abs(s - s_w) < floor_tol_m)
            bad_w = int(wall.sum() - on_wall.sum())
            raw = (s_w, 4.0 * float(np.std(s[on_wall])) + 2 * floor_tol_m, 0 if n_w >= 3 else bad_w)
            # A plane needs several spots: two face spots beside the slot pushed behind the face tolerance made a
            # "wall" 15 mm past the true one with a 0.75 mm sigma (the default scenario, seed 7, group 7).
            if int(on_wall.sum()) >= min_wall_spots:
                edge, br, bad = raw
                wall_sigma[name] = float(np.std(s[on_wall])) / np.sqrt(max(int(on_wall.sum()), 1)) + 5e-4
        elif not toward and face_m.any() and in_m.any():
            # (On the wall side a face/entered boundary is biased: beams entering next to the wall end on it.)
            lo, hi = (s_cross[face_m], s_cross[in_m]) if name == "left" else (s_cross[in_m], s_cross[face_m])
            raw = _boundary(lo, hi)
            fb, ib = face_b & face_sel, in_b & in_sel
            if fb.sum() >= min_side_spots and ib.sum() >= min_side_spots:
                lo, hi = (s_cross[fb], s_cross[ib]) if name == "left" else (s_cross[ib], s_cross[fb])
                edge, br, bad = _boundary(lo, hi)
            # The rounded end: both boundaries lie outside the true end by the arc's offsets (the cut sets' by
            # the middle of the stretch the arc leaves without spots, the uncut sets' by where the arc's spots
            # get deeper than the face tolerance); the radius's range as fitted (4b) widens the brackets.
            k_side = float(np.median(np.abs(ks[face_m | in_m])))
            out_cut, out_raw = end_boundary_offsets(r_other, k_side, face_tol_m)
            ends = [end_boundary_offsets(r_x, k_side, face_tol_m) for r_x in (r_lo, r_hi_s)]
            tol_cut = max(abs(e[0] - out_cut) for e in ends)
            tol_raw = max(abs(e[1] - out_raw) for e in ends)
            inward = 1.0 if name == "left" else -1.0
            edge, br = edge + inward * out_cut, br + 2.0 * tol_cut
            raw = (raw[0] + inward * out_raw, raw[1] + 2.0 * tol_raw, raw[2])
            checks[f"side_{name}_slope"] = k_side
            checks[f"side_{name}_end_offset_m"] = out_cut
            checks[f"side_{name}_end_offset_tol_m"] = tol_cut
        sides.append((name, edge, br, bad))
        raw_sides.append((name, *raw))
        # A face/entered boundary is known to its empty bracket (uniform: bracket / sqrt(12)), an end wall to its
        # spots' spread about their plane.
        side_sigma.append(wall_sigma.get(name, br / np.sqrt(12.0) + 5e-4))
        checks[f"side_{name}_s_m"] = edge
        checks[f"side_{name}_bracket_m"] = br
        checks[f"side_{name}_offset_m"] = edge - want
        checks[f"side_{name}_raw_offset_m"] = raw[0] - want

    # Verification: every property two ways, agreeing.
    def allowed(n: int) -> int:
        return max(2, int(0.05 * n))

    problems: list[str] = []
    if top_bad > allowed(n_top):
        problems.append(f"top: {top_bad} spots on the wrong side of the slot's top (beams in vs face above)")
    if top_bracket > max_bracket_m:
        problems.append(f"top bracket {top_bracket * 1e3:.1f} mm is wider than {max_bracket_m * 1e3:.1f} mm")
    if not np.isfinite(bot_2):
        problems.append("bottom: no spots on the face below the slot to confirm the floor")
    else:
        if bot_bad > allowed(int(lower.sum() + fl.sum())):
            problems.append(f"bottom: {bot_bad} spots on the wrong side of the slot's bottom edge")
        if bot_bracket > max_bottom_bracket_m:
            problems.append(f"bottom bracket {bot_bracket * 1e3:.1f} mm too wide to confirm the floor")
        elif abs(bot_2 - h_bot_1 - bot_offset) > 0.5 * bot_bracket + 3 * sig_cross + 1e-3 + bot_offset_tol:
            problems.append(
                f"bottom: floor at {h_bot_1 * 1e3:.1f} mm, face pattern says {bot_2 * 1e3:.1f} mm "
                f"(bracket {bot_bracket * 1e3:.1f} mm, {bot_offset * 1e3:.1f} mm expected above the floor "
                "for its rounded edge)"
            )
    # The lateral position: the corner + recipe (way 1) and the slot's sides in the spot pattern (way 2). A side
    # the scan did not resolve (beams travelling toward that end wall end on it) is recorded, and the width then
    # falls back on the recipe; with neither resolved, the open path across the blade's span is way 2.
    # A side is evidence only where the centre it implies agrees with the corner + recipe's within four sigmas of
    # their difference (`_side_agrees`): a single side cannot be told wrong by the other, and wrong ones, 20-48 mm
    # off with brackets of 2 mm, pulled the centre 18-23 mm on the saved spots (weighed 3-4 times the corner).
    # On the saved spots of the pallet bench and the default scenario (168 sides) every side agreed within 2.1
    # sigmas or disagreed by 12 and more; four, not three, because the corner alone was off by up to 6.6 mm (3.3
    # of its sigmas) there, and a wall 3.6 sigmas off on the recessed lower group's layer (the tests' saved spots)
    # would otherwise leave that layer without lateral evidence.
    half = recipe.gap_width_m / 2
    c_corner = 0.5 * (s0n + s1n)
    resolved = []
    for (name, e, br, _), sg in zip(sides, side_sigma, strict=True):
        c_side = e - half if name == "right" else e + half
        ok = bool(np.isfinite(e) and br <= 2 * max_lateral_error_m) and _side_agrees(
            c_side, sg, c_corner, lateral_sigma_m
        )
        checks[f"side_{name}_sigma_m"] = sg
        checks[f"side_{name}_used"] = float(ok)
        resolved.append(ok)
    checks["sides_resolved"] = float(sum(resolved))
    if not any(resolved):
        # Neither end of the slot is in the pattern (on crunched slots the band between floor and top is a few
        # mm: few beams cross it beside the slot). The finger does not need the ends, only an open mouth where
        # it goes: the corner + recipe put it there (way 1); way 2 is the pattern across the finger's span,
        # widened by the lateral tolerance: beams went in all along it and none stopped on a face inside it.
        # A spot at the floor's height did not stop on a face: it is on the floor just behind the mouth (d under
        # the face tolerance), its beam crossing the mouth up to face_tol x slope (10-14 mm) above the floor, in
        # the band (`upper` leaves these out for the same reason). On the pallet bench's saved spots they were 7 of
        # the 13 attempts this check refused.
        blocking = on_face & (h > h_bot_1 + floor_band)
        path = _finger_path(s_cross[entered], s_cross[blocking], 0.5 * (s0n + s1n), finger_width_m, max_lateral_error_m)
        checks["path_bins_empty"], checks["path_face_spots"] = float(path[0]), float(path[1])
        if path != (0, 0):
            problems.append(
                "neither side of the slot resolved (no spots on both sides of either end), and the finger's path "
                f"is not shown open ({path[0]} stretches without a beam that went in, {path[1]} face spots in it)"
            )
    # Lateral centre: the corner and the recipe, and every side measured in the spot pattern, weighted by how
    # well each is known. The corner's position along the front rests on the side face, whose bumps move it by
    # a mm or two, and a few tenths of a degree of yaw in the front normal move the slot 0.25 m away by as much
    # (the twin: 2-4 mm lateral error from the corner alone); each side as known (`side_sigma`). Each estimate was
    # verified against the corner's above.
    ests = [(c_corner, lateral_sigma_m)]
    for (name, edge, br, _bad), sg, ok in zip(sides, side_sigma, resolved, strict=True):
        if ok and np.isfinite(br) and br < 0.01:
            ests.append((edge - half if name == "right" else edge + half, sg))
            checks["lateral_from"] = checks.get("lateral_from", 0.0) + (1.0 if name == "right" else -1.0)
    wts = np.array([1.0 / sg**2 for _, sg in ests])
    s_mid = float(np.dot(wts, [v for v, _ in ests]) / wts.sum())
    checks["lateral_sigma_m"] = float(1.0 / np.sqrt(wts.sum()))
    checks["lateral_s_m"] = s_mid
    # Every side measured must leave the finger room, used for the centre or not, and as measured before the
    # sets were cut too (`raw_sides`): a wrong side may narrow what the blade is allowed, never widen it. The
    # blade's span about the lateral centre stays inside the measured side (its bracket's half is where the true
    # side may lie) and inside the recipe's slot, each by `lateral_margin_m`. A side measured off the recipe's by
    # a rounded end or a narrow crunched band (16-24 mm on the pallet bench) is no danger while the blade clears
    # it; the slot is 10 cm wider than the blade.
    half_f = 0.5 * finger_width_m
    raw_only = [r for r, c in zip(raw_sides, sides, strict=True) if np.isfinite(r[1]) and r[1:] != c[1:]]
    for name, edge, br, bad in (*sides, *raw_only):
        ok = bool(np.isfinite(edge) and br <= 2 * max_lateral_error_m)
        want = s0n if name == "left" else s1n
        blade = s_mid - half_f if name == "left" else s_mid + half_f
        to_recipe = blade - want if name == "left" else want - blade
        to_side = (blade - edge if name == "left" else edge - blade) - 0.5 * br if ok else float("inf")
        room = min(to_recipe, to_side)
        checks[f"side_{name}_room_m"] = min(room, checks.get(f"side_{name}_room_m", float("inf")))
        # Spots on the wrong side of a resolved end (a rounded end, a narrow crunched band) make the end fuzzy,
        # not the blade's way: they count only where the room left is within twice the lateral tolerance.
        fuzzy = ok and bad > allowed(int(band.sum()) // 2) and room < lateral_margin_m + 2 * max_lateral_error_m
        if room < lateral_margin_m or fuzzy:
            problems.append(
                f"{name} side at {edge * 1e3:.1f} mm from the corner (recipe {want * 1e3:.1f} mm, {bad} misplaced) "
                f"leaves the blade {room * 1e3:.1f} mm (need {lateral_margin_m * 1e3:.1f})"
            )
    if slope < MIN_BEAM_SLOPE:
        # The floor is the highest dense height behind the mouth (`_floor_height`) only where the beams descend
        # steeply enough not to reach under the upper group's rounded edge or onto the back wall.
        problems.append(
            f"beams descend at slope {slope:.2f} into the slot, under {MIN_BEAM_SLOPE}: the floor is ambiguous"
        )
    if abs(h_bot_1 + G) > 0.5 * gh_n:
        problems.append(f"floor {(h_bot_1 + G) * 1e3:.1f} mm from where the recipe puts it")

    height = h_top - h_bot_1
    s_left, s_right = sides[0][1], sides[1][1]
    width = (s_right - s_left) if all(resolved) else float(recipe.gap_width_m)
    h_mid = 0.5 * (h_top + h_bot_1)
    centre = origin + s_mid * R[0] + h_mid * R[1]
    # How far each edge may be from where it was measured. The finger centred between the measured edges has
    # (measured clearance - top error) above it and (measured clearance + bottom error) below, so the bound is
    # the larger of the two edges' errors -- not their sum.
    # Top: the true edge lies in the empty bracket (half of it either side of the threshold), widened by the
    # crossing noise of the two spots that bound it (2 sigma), the floor spots' depth error times the slope, what
    # the fitted edge radius leaves open (`u_round`) and the frame (how far the located spots may be off all
    # together). These come from different sources -- the spots' scatter, the CSM's depth error, the bags' edge,
    # the CSM's shared offset -- so they add in quadrature. Added up, each at its own bound, they made a median
    # bound of 8.5 mm against a needed 1.4 mm on the honest twin's saved spots (`bench/gap_offline.py`, 68 groups
    # of the pallet bench's scenarios and the default's) and refused 31 mm slots with 1-3 mm of error; in
    # quadrature 5.1 mm, and every attempt's bound still exceeds its error (by 1.2 mm at least).
    # Bottom: the error of the floor spots' mean (3 sigma of the mean; the spread itself is the spots' noise and
    # the bumps, not the floor's error) and of the floor's shift from the edge profile, plus the frame in full:
    # the floor's own terms are small beside it.
    # Spots on the wrong side of the top (allowed in small numbers by the verification) mean the true edge may
    # lie past the threshold by as much as they reach beyond the crossing noise (the noise itself is in the
    # 2 sigma): with perfect spots (the twin's true cameras) two misplaced spots 2.8 mm past it put the top 4 mm
    # off with a 3.4 mm bracket, while on noisy recorded layers (sigma 2-3 mm) a 1.7 mm reach is the noise.
    # Wrong-side spots more than 10 mm past it are gross outliers (another surface), not evidence of the edge.
    n_floor = max(int(floor.sum()), 1)
    reach = max(top_span - sig_cross, 0.0) if top_span < 0.010 else 0.0
    u_frame = max(frame_uncertainty_m, 0.0)
    u_slope = SLOPE_SIGMA_FACTOR * location_sigma_m * slope
    u_top = float(np.hypot.reduce([0.5 * min(top_bracket, 1.0), 2.0 * sig_cross, u_slope, u_round, u_frame])) + reach
    checks["u_slope_m"] = u_slope
    checks["u_round_m"] = u_round
    checks["top_reach_m"] = reach
    u_bot = float(np.hypot(3.0 * sig_h / np.sqrt(n_floor), floor_shift_spread)) + floor_bias_m + u_frame
    uncertainty = max(u_top, u_bot)
    checks["u_top_m"] = u_top
    checks["u_bottom_m"] = u_bot
    checks["u_frame_m"] = u_frame
    need = min_clearance_m if offset_finger else -math.inf  # -inf: the middle is always "enough"
    shift, clearance = finger_offset(0.5 * (height - finger_thickness_m), u_top, u_bot, need)
    checks["centre_shift_m"] = shift
    gap = Gap(
        centre=centre + shift * R[1],
        height_m=float(height),
        width_m=float(width),
        insertion_dir=insertion_dir,
        verified=not problems,
        bottom_h_m=h_bot_1,
        top_h_m=h_top,
        uncertainty_m=uncertainty,
        clearance_m=clearance,
        checks=checks,
    )
    if problems:
        raise GapNotVerified("; ".join(problems), problems=problems, gap=gap.summary())
    if clearance < min_clearance_m:
        raise GapTooSmall(
            f"gap {height * 1e3:.1f} mm leaves {clearance * 1e3:.1f} mm clearance (need {min_clearance_m * 1e3:.1f})",
            gap=gap.summary(),
        )
    return gap


def edge_radius_prior(fits: Sequence[float], min_fits: int = 2) -> float | None:
    """The pallet's edge radius from its other groups' edge-radius fits: their median, once there are `min_fits`;
    None before.

    Raises:
        ValueError: a fit that is not a radius (negative, NaN or inf).
    """
    v = [float(r) for r in fits]
    if not all(math.isfinite(r) and r >= 0.0 for r in v):
        raise ValueError(f"edge_radius_fits_m must be radii >= 0 in m, got {v!r}")
    return float(np.median(v)) if len(v) >= min_fits else None


def finger_offset(half_m: float, u_top_m: float, u_bottom_m: float, min_clearance_m: float) -> tuple[float, float]:
    """How far to move the finger up (+) from the middle of the measured slot, and the clearance it is then sure
    of on both sides, m.

    `half_m` is (measured height - finger thickness) / 2; the finger at the middle is sure of half - u_top above it
    and half - u_bottom below. Where that is enough (or the two bounds are equal) it stays in the middle: the
    middle is the best guess of the slot's centre. Where it is not, it moves toward the better-bounded edge by as
    little as gives `min_clearance_m`, and never past the middle of the sure interval [bottom + u_bottom, top -
    u_top], where both sides have the same sure clearance: in a crunched slot the floor is known to 2-4 mm and the
    rounded top to 5-8 (bench/gap_offline.py on the pallet bench's scenarios), and the finger centred between the
    measured edges gave away half of that difference.
    """
    above, below = half_m - u_top_m, half_m - u_bottom_m
    centred = min(above, below)
    if centred >= min_clearance_m:
        return 0.0, centred
    move = min(min_clearance_m - centred, 0.5 * abs(above - below))
    shift = move if above > below else -move
    return shift, min(above - shift, below + shift)


def _boundary(lo: FloatArray, hi: FloatArray) -> tuple[float, float, int]:
    """Threshold between samples that belong below it (`lo`) and above it (`hi`).

    Minimises the number of samples on the wrong side; among equally good thresholds takes the widest empty
    interval. Returns (threshold at the middle of that interval, its width, samples on the wrong side).
    """
    vals = np.concatenate([lo, hi])
    lab = np.concatenate([np.zeros(lo.size, bool), np.ones(hi.size, bool)])
    order = np.argsort(vals, kind="stable")
    v, lb = vals[order], lab[order]
    n = v.size
    # Threshold between v[k-1] and v[k] (k = 0..n): wrong = lo at or after k + hi before k.
    hi_before = np.concatenate([[0], np.cumsum(lb)])
    lo_before = np.concatenate([[0], np.cumsum(~lb)])
    wrong = (lo.size - lo_before) + hi_before
    best = int(wrong.min())
    ks = np.nonzero(wrong == best)[0]
    lower = np.where(ks > 0, v[np.maximum(ks - 1, 0)], -np.inf)
    upper = np.where(ks < n, v[np.minimum(ks, n - 1)], np.inf)
    widths = upper - lower
    j = int(np.argmax(widths))
    if not np.isfinite(widths[j]):
        edge = float(upper[j]) if np.isfinite(upper[j]) else float(lower[j])
        return edge, float("inf"), best
    return float(0.5 * (lower[j] + upper[j])), float(widths[j]), best


def _side_agrees(c_side: float, sigma_side: float, c_corner: float, sigma_corner: float, n_sigma: float = 4.0) -> bool:
    """Whether the slot's lateral centre implied by one side (its edge -+ half the recipe's width, known to
    `sigma_side`) agrees with the corner + recipe's (known to `sigma_corner`): within `n_sigma` sigmas of their
    difference. NaN never agrees."""
    return bool(abs(c_side - c_corner) <= n_sigma * float(np.hypot(sigma_side, sigma_corner)))


def _finger_path(
    s_in: FloatArray, s_face: FloatArray, s_mid: float, width_m: float, margin_m: float, bin_m: float = 0.04
) -> tuple[int, int]:
    """Whether the slot's mouth is open across the finger's span [s_mid -+ (width / 2 + margin)].

    Returns (stretches of `bin_m` along the span without a beam that went in, face spots inside the span):
    (0, 0) shows the path open.
    """
    half = 0.5 * width_m + margin_m
    n_bins = max(1, int(np.ceil(2 * half / bin_m)))
    edges = np.linspace(s_mid - half, s_mid + half, n_bins + 1)
    counts, _ = np.histogram(s_in, bins=edges)
    face_in = int(np.count_nonzero((s_face > s_mid - half) & (s_face < s_mid + half)))
    return int(np.count_nonzero(counts == 0)), face_in


def _wrong_side_span(lo: FloatArray, hi: FloatArray, t: float) -> float:
    """How far past the threshold the samples on the wrong side reach (0 when none): a bound on its error."""
    w = np.concatenate([lo[lo > t] - t, t - hi[hi < t]])
    return float(w.max()) if w.size else 0.0


def _arc_point_depth(radius_m: float, height_m: float) -> float:
    """Depth behind the face of a convex rounded edge's profile at `height_m` (<= 0) against the top it meets."""
    r = max(float(radius_m), 0.0)
    y = min(max(float(height_m), -r), 0.0)
    return r - float(np.sqrt(max(r * r - (r + y) ** 2, 0.0))) if r > 0 else 0.0


def _bottom_pattern_offset(radius_m: float, slope: float, face_tol_m: float, floor_tol_m: float) -> float:
    """Where the bottom's face pattern puts its boundary, over the floor, on a rounded floor edge (radius r).

    The face set takes the arc's spots more than `floor_tol` below the floor and within `face_tol` of the face; the
    floor set the arc's and the floor's within `floor_tol` of the floor. A beam of slope k crosses the face's plane
    y + k x above the floor, so the face set reaches up to the arc's point at x* = min(face_tol, x(-floor_tol)) and
    the floor set down to the point at y = -floor_tol: the boundary found lies between, at their middle.
    """
    r = max(float(radius_m), 0.0)
    if r <= floor_tol_m:
        return 0.0
    k = max(float(slope), 0.0)
    x_tol = _arc_point_depth(r, -floor_tol_m)
    x_face = min(face_tol_m, x_tol)
    y_face = -r + float(np.sqrt(max(r * r - (r - x_face) ** 2, 0.0)))
    face_top = y_face + k * x_face
    floor_low = -floor_tol_m + k * max(x_tol, 0.5 * floor_tol_m)
    return 0.5 * (face_top + floor_low)


def under_edge_rise(radius_m: float, slope: float) -> float:
    """How far above a slot's ceiling a beam of `slope` (drop per depth) can cross the mouth plane and still pass
    under the ceiling's rounded edge (radius `radius_m`) into the slot: r (1 + k - sqrt(1 + k^2)).

    The edge is concave seen from a head above the stack (the face turns into the upper group's underside, which
    faces down): the beams that went in bound the slot's top from below only this much too high.
    """
    k = max(float(slope), 0.0)
    return max(float(radius_m), 0.0) * (1.0 + k - float(np.sqrt(1.0 + k * k)))


def end_boundary_offsets(radius_m: float, slope: float, face_tol_m: float) -> tuple[float, float]:
    """How far outside a slot's true end the face/entered boundary puts it, on a rounded vertical end edge (radius
    r), for beams of lateral `slope` k (along the face per depth) travelling away from that end.

    In the plane across the edge (x depth behind the face, y along the face from the end, the material at y < 0),
    the arc is y_a(x) = -r + sqrt(r^2 - (r - x)^2); a beam crossing the face at y_c meets it where y_c + k x =
    y_a(x), or passes beside it into the slot where y_c > -under_edge_rise(r, k) (tangent at x_t = r (1 - k /
    sqrt(1 + k^2))). A face spot is a hit less than `face_tol` deep, so the face set ends at the crossing of the
    beam that meets the arc at x = min(face_tol, x_t).

    Returns (the cut sets' boundary: the middle of the empty stretch between the face set's end and the first beam
    that went in; the uncut sets': the face set's end, the deeper arc spots counting as beams in), both >= 0, m.
    """
    r = max(float(radius_m), 0.0)
    k = max(float(slope), 0.0)
    rise = under_edge_rise(r, k)
    if r <= 0:
        return 0.0, 0.0
    x_t = r * (1.0 - k / float(np.sqrt(1.0 + k * k)))
    x_f = min(max(float(face_tol_m), 0.0), x_t)
    face_end = r - float(np.sqrt(max(r * r - (r - x_f) ** 2, 0.0))) + k * x_f  # outside the end, >= rise
    return 0.5 * (face_end + rise), face_end


def corner_profile_distance(x: FloatArray, y: FloatArray, radius_m: float | FloatArray) -> FloatArray:
    """Distance of points (x: depth behind a face, y: height against the top it meets, both m) from the profile of a
    convex edge rounded with `radius_m`: the face (x = 0, y <= -r), the quarter arc about (r, -r), the top (y = 0,
    x >= r). The arguments broadcast (a grid of radii against the points)."""
    r = np.maximum(np.asarray(radius_m, dtype=float), 0.0)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    d_top = np.hypot(np.maximum(r - x, 0.0), y)
    d_face = np.hypot(x, np.maximum(y + r, 0.0))
    # on the arc where the point's direction from the centre lies in the quarter facing out (-x, +y)
    cx, cy = x - r, y + r
    in_quarter = (cx <= 0) & (cy >= 0) & (r > 0)
    d_arc = np.where(in_quarter, np.abs(np.hypot(cx, cy) - r), np.inf)
    return np.minimum(np.minimum(d_top, d_face), d_arc)


def fit_edge_profile(
    x: FloatArray,
    y: FloatArray,
    r_max_m: float,
    dy_max_m: float,
    *,
    step_m: float = 2.5e-4,
    coarse_m: float = 5e-4,
    clip_m: float = 0.002,
) -> tuple[float, float, float, float]:
    """Radius and top height of a rounded convex edge from points near it (x: depth behind the face, y: height
    against a first guess of the top): the profile (`corner_profile_distance`) with the top at y = dy, radius in
    [0, r_max] and dy within +-dy_max, with the least truncated squared distance (each point counts at most
    `clip_m`, so spots of other surfaces do not pull); on a `coarse_m` grid, then at `step_m` within one coarse
    step of its best. A top measured as the mean of the spots at its height is low where many of them lie on the
    arc (a crunched slot's floor is seen only within a few mm of its edge). Returns (radius, dy, their spreads:
    half the range of either within one point's worth of cost of the best)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size == 0:
        return 0.0, 0.0, float(r_max_m), float(dy_max_m)

    def costs(dys: FloatArray, radii: FloatArray) -> FloatArray:  # (dy, radius)
        dist = corner_profile_distance(x[None, None, :], y[None, None, :] - dys[:, None, None], radii[None, :, None])
        return np.sum(np.minimum(dist, clip_m) ** 2, axis=2)

    radii_c = np.arange(0.0, r_max_m + 0.5 * coarse_m, coarse_m)
    dys_c = np.arange(-dy_max_m, dy_max_m + 0.5 * coarse_m, coarse_m)
    cost_c = costs(dys_c, radii_c)
    i, j = np.unravel_index(int(np.argmin(cost_c)), cost_c.shape)
    fine = np.arange(-coarse_m, coarse_m + 0.5 * step_m, step_m)
    radii_f = np.clip(radii_c[j] + fine, 0.0, r_max_m)
    dys_f = np.clip(dys_c[i] + fine, -dy_max_m, dy_max_m)
    cost_f = costs(dys_f, radii_f)
    k, m = np.unravel_index(int(np.argmin(cost_f)), cost_f.shape)
    best = min(float(cost_f[k, m]), float(cost_c[i, j]))
    near_c, near_f = cost_c <= best + clip_m**2, cost_f <= best + clip_m**2
    r_near = np.concatenate([radii_c[near_c.any(axis=0)], radii_f[near_f.any(axis=0)]])
    dy_near = np.concatenate([dys_c[near_c.any(axis=1)], dys_f[near_f.any(axis=1)]])
    return (
        float(radii_f[m]),
        float(dys_f[k]),
        float(0.5 * (r_near.max() - r_near.min())),
        float(0.5 * (dy_near.max() - dy_near.min())),
    )
