"""Matching spots among three cameras: known cameras, known beams, missing and false spots."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cellctl.vision.matching import fit_dlt, linearise, match_spots, region_roi
from cellctl.vision.scan import PtuMount, aim_ptu, grid_beams


def _look_at(C: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = target - C
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)  # camera -> world


class PinholeRig:
    """A solver-like object (locate / project) from three known pinhole cameras, like the layout's."""

    def __init__(self) -> None:
        target = np.array([0.68, -0.15, 0.15])
        self.cams = {}
        for cid, C, f in (
            ("cam0", (-1.00, -0.45, 1.29), 1180.0),
            ("cam1", (-0.62, -1.34, 1.11), 1240.0),
            ("cam2", (0.45, -1.80, 1.35), 1210.0),
        ):
            Cv = np.array(C)
            R = _look_at(Cv, target)
            K = np.array([[f, 0, 639.5], [0, f, 511.5], [0, 0, 1.0]])
            self.cams[cid] = K @ np.c_[R.T, -R.T @ Cv]

    def project(self, xyz: np.ndarray) -> dict[str, np.ndarray]:
        X = np.r_[np.asarray(xyz, float), 1.0]
        return {c: (P @ X)[:2] / (P @ X)[2] for c, P in self.cams.items()}

    def locate(self, targets_px: dict[str, np.ndarray]) -> np.ndarray:
        rows = []
        for c, (x, y) in targets_px.items():
            P = self.cams[c]
            rows += [x * P[2] - P[0], y * P[2] - P[1]]
        _, _, vt = np.linalg.svd(np.array(rows))
        return vt[-1, :3] / vt[-1, 3]


def _front_face_hits(beams: tuple[np.ndarray, np.ndarray], x_face: float = 0.6) -> np.ndarray:
    o, d = beams
    t = (x_face - o[:, 0]) / d[:, 0]
    return o + t[:, None] * d


@pytest.fixture
def rig() -> PinholeRig:
    return PinholeRig()


def test_dlt_recovers_a_projective_camera(rig: PinholeRig) -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform([0.4, -0.4, -0.2], [0.9, 0.1, 0.4], (30, 3))
    x = np.array([rig.project(p)["cam1"] for p in X])
    _, rms = fit_dlt(X, x)
    assert rms < 1e-6
    with pytest.raises(ValueError):
        fit_dlt(X[:4], x[:4])


@settings(max_examples=8, deadline=None)
@given(dz=st.floats(-0.08, 0.08), dy=st.floats(-0.1, 0.1), drop=st.integers(0, 10))
# Found by hypothesis: cam0 missed beam 9 and cam2 beam 27; the ghost pair (cam0: 27, cam2: 9) had a smaller
# epipolar distance than the true pair (cam0: 27, cam1: 27) and lay within the beam tolerance.
@example(dz=-0.033203125, dy=0.0, drop=9)
# Found by hypothesis: a corner beam's spot 0.413 m from the aim, outside match_spots' 0.4 m region (refused by
# its contract, not missed).
@example(dz=-0.0625, dy=0.0625, drop=0)
def test_grid_matched_and_located(dz: float, dy: float, drop: int) -> None:
    rig = PinholeRig()
    mount = PtuMount()
    aim = np.array([0.6, -0.2 + dy, 0.2 + dz])
    pan, tilt = aim_ptu(aim, mount)
    beams = grid_beams(pan, tilt, mount)
    pts = _front_face_hits(beams)
    rng = np.random.default_rng(drop)
    spots = {}
    truth = {}
    for c in rig.cams:
        px = np.array([rig.project(p)[c] for p in pts]) + rng.normal(0, 0.05, (len(pts), 2))
        keep = np.ones(len(pts), bool)
        keep[rng.choice(len(pts), size=drop, replace=False)] = False  # missed in this camera
        perm = rng.permutation(int(keep.sum()))  # each camera reports spots in its own order
        spots[c] = px[keep][perm]
        truth[c] = np.nonzero(keep)[0][perm]
    loc = match_spots(spots, rig, region_centre_m=aim, beams=beams)
    # Every beam seen by at least two cameras inside the region (0.4 m, the default) is located, to well under a
    # millimetre; no false match.
    inside = int((np.linalg.norm(pts - aim, axis=1) < 0.4).sum())
    assert len(loc) >= inside - 3 * drop
    for r in range(len(loc)):
        beam_ids = {int(truth[c][loc.index[c][r]]) for c in rig.cams if loc.index[c][r] >= 0}
        assert len(beam_ids) == 1, "a match combined spots of different beams"
        assert np.linalg.norm(loc.xyz[r] - pts[beam_ids.pop()]) < 1e-3
    assert np.all(loc.n_views >= 2)


def test_spot_seen_by_one_camera_is_not_located(rig: PinholeRig) -> None:
    X = np.array([0.6, -0.2, 0.2])
    spots = {"cam0": np.array([rig.project(X)["cam0"]]), "cam1": np.zeros((0, 2)), "cam2": np.zeros((0, 2))}
    loc = match_spots(spots, rig, region_centre_m=X)
    assert len(loc) == 0


def test_false_spots_do_not_survive(rig: PinholeRig) -> None:
    mount = PtuMount()
    aim = np.array([0.6, -0.2, 0.2])
    beams = grid_beams(*aim_ptu(aim, mount), mount)
    pts = _front_face_hits(beams)
    rng = np.random.default_rng(3)
    spots = {}
    for c in rig.cams:
        px = np.array([rig.project(p)[c] for p in pts])
        lo, hi = px.min(axis=0), px.max(axis=0)
        fake = rng.uniform(lo, hi, (15, 2))  # reflections and texture among the spots
        spots[c] = np.concatenate([px, fake])
    loc = match_spots(spots, rig, region_centre_m=aim, beams=beams)
    for r in range(len(loc)):
        d = np.linalg.norm(pts - loc.xyz[r], axis=1).min()
        assert d < 1e-3, f"a match {d * 1e3:.1f} mm away from every true spot survived"
    assert len(loc) >= len(pts) - 2


def test_wrong_pairs_without_beams_need_the_third_camera(rig: PinholeRig) -> None:
    # Two cameras only and no beam knowledge: ambiguous grid pairs are refused, never guessed.
    mount = PtuMount()
    aim = np.array([0.6, -0.2, 0.2])
    pts = _front_face_hits(grid_beams(*aim_ptu(aim, mount), mount))
    spots = {c: np.array([rig.project(p)[c] for p in pts]) for c in ("cam0", "cam1")}
    loc = match_spots(spots, rig, region_centre_m=aim)
    for r in range(len(loc)):
        assert np.linalg.norm(pts - loc.xyz[r], axis=1).min() < 1e-3


def test_roi_contains_the_region(rig: PinholeRig) -> None:
    aim = np.array([0.6, -0.2, 0.2])
    views = linearise(rig, sorted(rig.cams), aim, 0.15)
    for c in rig.cams:
        roi = region_roi(views, c, 0.1)
        assert roi is not None
        x, y = rig.project(aim + np.array([0.0, 0.05, -0.05]))[c]
        assert roi[0] <= x < roi[2] and roi[1] <= y < roi[3]


def test_bad_input() -> None:
    rig = PinholeRig()
    with pytest.raises(ValueError):
        match_spots({"cam0": np.zeros((3, 2))}, rig, region_centre_m=np.zeros(3))
    with pytest.raises(ValueError):
        match_spots({"cam0": np.zeros((3, 3)), "cam1": np.zeros((3, 2))}, rig, region_centre_m=np.zeros(3))


def test_roi_from_the_beams_holds_their_spots_and_is_smaller(rig: PinholeRig) -> None:
    mount = PtuMount()
    aim = np.array([0.6, -0.2, 0.2])
    beams = grid_beams(*aim_ptu(aim, mount), mount)
    pts = _front_face_hits(beams)
    views = linearise(rig, sorted(rig.cams), aim, 0.15)
    for c in rig.cams:
        cube = region_roi(views, c, 0.14)
        tight = region_roi(views, c, 0.14, beams=beams)
        assert cube is not None and tight is not None
        px = np.array([rig.project(p)[c] for p in pts if np.all(np.abs(p - aim) < 0.14)])
        assert len(px) > 20
        assert np.all((px[:, 0] >= tight[0] + 8) & (px[:, 0] < tight[2] - 8))
        assert np.all((px[:, 1] >= tight[1] + 8) & (px[:, 1] < tight[3] - 8))
        area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
        assert area(tight) < 0.8 * area(cube)
    # Beams that never cross the cube: nothing to search.
    away = (beams[0], -beams[1])
    assert region_roi(views, "cam0", 0.14, beams=away) is None


@settings(max_examples=30, deadline=None)
@given(
    xyz=st.lists(st.tuples(st.floats(0.4, 0.9), st.floats(-0.45, 0.1), st.floats(-0.2, 0.45)), min_size=1, max_size=20),
    two=st.booleans(),
)
def test_linear_triangulation_recovers_exact_points(xyz: list[tuple[float, float, float]], two: bool) -> None:
    from cellctl.vision.matching import _refine_points, _triangulate

    rig = PinholeRig()
    X = np.asarray(xyz, float)
    cams = ["cam0", "cam2"] if two else sorted(rig.cams)
    Ps = [rig.cams[c] / np.linalg.norm(rig.cams[c][2, :3]) for c in cams]
    xs = [np.array([rig.project(p)[c] for p in X]) for c in cams]
    np.testing.assert_allclose(_triangulate(Ps, xs), X, atol=1e-7)
    # Gauss-Newton from a start a few mm off converges to the same points.
    pix = dict(zip(cams, xs, strict=True))
    got = _refine_points(dict(zip(cams, Ps, strict=True)), pix, X + 0.003)
    np.testing.assert_allclose(got, X, atol=1e-7)
