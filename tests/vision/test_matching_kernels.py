"""The compiled matching against its numpy reference: the same matches and points on random synthetic shots."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from test_matching import PinholeRig, _front_face_hits

from cellctl.vision.matching import LocatedSpots, linearise, match_spots
from cellctl.vision.scan import PtuMount, aim_ptu, grid_beams


def _same(a: LocatedSpots, b: LocatedSpots) -> None:
    assert len(a) == len(b)
    for c in a.index:
        np.testing.assert_array_equal(a.index[c], b.index[c])
    np.testing.assert_array_equal(a.n_views, b.n_views)
    np.testing.assert_allclose(b.xyz, a.xyz, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.residual_px, a.residual_px, rtol=0, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    dz=st.floats(-0.08, 0.08),
    dy=st.floats(-0.1, 0.1),
    drop=st.integers(0, 15),
    fakes=st.integers(0, 25),
    # Detector noise or more: with exact pixels every true candidate's cost is rounding noise (~1e-13 px) and
    # the order among equals depends on the order of the additions (compared as sets below).
    noise=st.floats(0.02, 1.5),
    use_beams=st.booleans(),
    allow_pairs=st.booleans(),
    two_cams=st.booleans(),
    gate=st.floats(1.0, 4.0),
)
def test_compiled_matching_is_the_reference(
    seed: int,
    dz: float,
    dy: float,
    drop: int,
    fakes: int,
    noise: float,
    use_beams: bool,
    allow_pairs: bool,
    two_cams: bool,
    gate: float,
) -> None:
    rig = PinholeRig()
    mount = PtuMount()
    aim = np.array([0.6, -0.2 + dy, 0.2 + dz])
    beams = grid_beams(*aim_ptu(aim, mount), mount)
    pts = _front_face_hits(beams)
    rng = np.random.default_rng(seed)
    spots = {}
    for c in list(rig.cams)[: 2 if two_cams else 3]:
        px = np.array([rig.project(p)[c] for p in pts]) + rng.normal(0, noise, (len(pts), 2))
        keep = np.ones(len(pts), bool)
        keep[rng.choice(len(pts), size=drop, replace=False)] = False  # missed in this camera
        lo, hi = px.min(axis=0), px.max(axis=0)
        fake = rng.uniform(lo, hi, (fakes, 2))  # reflections and texture among the spots
        spots[c] = rng.permutation(np.concatenate([px[keep], fake]))
    views = linearise(rig, sorted(spots), aim, 0.15)
    # The linear path (the views fit the pinholes exactly) and the solver path (tolerance below the fit's RMS).
    for tol in (0.05, -1.0):
        kw = dict(
            region_centre_m=aim,
            region_radius_m=0.25,
            beams=beams if use_beams else None,
            views=views,
            gate_px=gate,
            allow_pairs=allow_pairs,
            linear_tol_px=tol,
        )
        _same(match_spots(spots, rig, compiled=False, **kw), match_spots(spots, rig, **kw))  # type: ignore[arg-type]


def test_empty_cameras() -> None:
    rig = PinholeRig()
    X = np.array([0.6, -0.2, 0.2])
    spots = {"cam0": np.array([rig.project(X)["cam0"]]), "cam1": np.zeros((0, 2)), "cam2": np.zeros((0, 2))}
    for beams in (None, grid_beams(*aim_ptu(X, PtuMount()), PtuMount())):
        _same(
            match_spots(spots, rig, region_centre_m=X, beams=beams, compiled=False),
            match_spots(spots, rig, region_centre_m=X, beams=beams),
        )


def test_exact_pixels_give_the_same_set_of_matches() -> None:
    rig = PinholeRig()
    mount = PtuMount()
    aim = np.array([0.6, -0.2, 0.2])
    beams = grid_beams(*aim_ptu(aim, mount), mount)
    pts = _front_face_hits(beams)
    spots = {c: np.array([rig.project(p)[c] for p in pts]) for c in rig.cams}
    for bm in (None, beams):
        a = match_spots(spots, rig, region_centre_m=aim, beams=bm, compiled=False)
        b = match_spots(spots, rig, region_centre_m=aim, beams=bm)
        rows = [sorted(zip(*(m.index[c].tolist() for c in sorted(m.index)), strict=True)) for m in (a, b)]
        assert rows[0] == rows[1]
        assert len(a) == len(pts)


def _beam_box_numpy(
    P: np.ndarray, centre: np.ndarray, radius: float, o: np.ndarray, d: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """`region_roi`'s beam extent as numpy computed it before the kernel: slab test, ends, 9 points each."""
    lo, hi = centre - radius, centre + radius
    dd = np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1, t2 = (lo - o) / dd, (hi - o) / dd
    t0 = np.maximum(np.max(np.minimum(t1, t2), axis=1), 0.0)
    t3 = np.min(np.maximum(t1, t2), axis=1)
    hit = t3 > t0
    if not hit.any():
        return None
    ends = np.concatenate([o[hit] + t0[hit, None] * d[hit], o[hit] + t3[hit, None] * d[hit]])
    corners = np.array([[i, j, k] for i in (-1.0, 1.0) for j in (-1.0, 1.0) for k in (-1.0, 1.0)])
    pts = (ends[:, None, :] + np.r_[np.zeros((1, 3)), corners][None] * margin).reshape(-1, 3)
    h = pts @ P[:, :3].T + P[:, 3]
    px = h[:, :2] / h[:, 2:3]
    if not np.all(np.isfinite(px)):
        return None
    return px.min(axis=0), px.max(axis=0)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 60),
    radius=st.floats(0.02, 0.4),
    spread_deg=st.floats(0.0, 30.0),
    axis_parallel=st.booleans(),
)
def test_beam_box_kernel_is_the_numpy_computation(
    seed: int, n: int, radius: float, spread_deg: float, axis_parallel: bool
) -> None:
    from cellctl.vision.matching import _k_beam_box

    rng = np.random.default_rng(seed)
    rig = PinholeRig()
    P = rig.cams[str(rng.choice(list(rig.cams)))]
    centre = np.array([0.68, -0.15, 0.15]) + rng.normal(0.0, 0.1, 3)
    o = np.tile(centre + np.array([0.0, -1.5, 0.6]), (n, 1)) + rng.normal(0, 0.01, (n, 3))
    d = (centre - o) / np.linalg.norm(centre - o, axis=1)[:, None]
    d = d + rng.normal(0.0, np.radians(spread_deg), (n, 3))
    if axis_parallel:  # beams along an axis: the slab test's tiny divisor
        d[: n // 2] = [0.0, 1.0, 0.0]
    d /= np.linalg.norm(d, axis=1)[:, None]
    got = _k_beam_box(P, centre, radius, o, d, 0.01)
    want = _beam_box_numpy(P, centre, radius, o, d, 0.01)
    if want is None:
        assert got[4] == 0.0
    else:
        assert got[4] == 1.0
        np.testing.assert_allclose(got[:2], want[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[2:4], want[1], rtol=0, atol=1e-9)
