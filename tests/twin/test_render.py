"""Camera rendering: spot and cue positions against the true projection, noise, determinism, occlusion."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.twin.render import CameraRig, project_true, render_camera, rig_for, undistort
from cellctl.twin.scenario import Scenario, parse_scenario
from cellctl.twin.world import World

CX = Scenario().cell.corner_m[0]  # front face plane x at yaw 0 (BRIEF layout)
DX = CX - 0.60
CLEAN = {
    "cameras": {"noise_sigma": 0.0, "jitter_deg": 0.0},
    "lighting": {"flicker": 0.0, "texture": "plain"},
    "laser": {"power": 0.25},
}
SMALL = {"resolution": [320, 256], "focal_px": [312.5, 325.0, 300.0]}


def _world(tables: dict, seed: int = 0) -> World:
    data = {k: dict(v) for k, v in tables.items()}
    data.setdefault("scenario", {})["seed"] = seed
    return World(parse_scenario(data))


def _centroid(diff: np.ndarray, px: np.ndarray, r: int = 7) -> np.ndarray:
    x0, y0 = round(px[0]), round(px[1])
    win = np.clip(diff[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1], 0, None)
    ys, xs = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
    return np.array([(win * xs).sum() / win.sum(), (win * ys).sum() / win.sum()])


@pytest.fixture(scope="module")
def clean() -> World:
    return _world(CLEAN)


@pytest.fixture(scope="module")
def jittery() -> World:
    t = {k: dict(v) for k, v in CLEAN.items()}
    t["cameras"] = {
        "noise_sigma": 0.0,
        "jitter_deg": 0.05,
        "distortion_k1": -0.12,
        "resolution": [640, 512],  # half size: the same optics at half the focal length, a quarter of the work
        "focal_px": [625.0, 650.0, 600.0],
    }
    return _world(t)


def _spot_frames(w: World, cam: int, seq: int, bits: int) -> tuple[np.ndarray, np.ndarray]:
    w.set_digital_outputs(0)
    off, _ = render_camera(w, cam, 0.0, seq)
    w.set_digital_outputs(bits)
    on, _ = render_camera(w, cam, 0.0, seq)
    w.set_digital_outputs(0)
    return on.astype(float) - off.astype(float), on


TARGETS = [(CX, 0.35, 0.1), (CX, 0.0, -0.3), (0.8 + DX, -0.3, 0.0), (0.85 + DX, 0.1, 0.324)]


@pytest.mark.parametrize("world_name", ["clean", "jittery"])
def test_single_spot_centroid_matches_true_projection(world_name: str, request: pytest.FixtureRequest) -> None:
    w: World = request.getfixturevalue(world_name)
    rig = rig_for(w)
    checked = 0
    for k, target in enumerate(TARGETS):
        w.set_ptu(*w.aim_ptu(np.array(target)))
        for cam in range(3):
            seq = 10 + k
            w.set_digital_outputs(0b01)
            _, px, vis = rig.laser_spot_truth(cam, seq)
            diff, on = _spot_frames(w, cam, seq, 0b01)
            if not vis[0]:
                continue
            assert on.max() < 255, "spot saturated: the test needs headroom"
            c = _centroid(diff, px[0], r=14)
            assert np.linalg.norm(c - px[0]) < 0.1, (target, cam, c, px[0])
            checked += 1
    assert checked >= 9


def test_grid_spots_match_their_true_projections() -> None:
    t = {k: dict(v) for k, v in CLEAN.items()}
    t["laser"]["pitch_deg"] = 3.0  # spots far enough apart for a plain centroid window
    t["laser"]["grid"] = [5, 5]
    t["cameras"] = {**t["cameras"], "resolution": [640, 512], "focal_px": [625.0, 650.0, 600.0]}
    w = _world(t)
    rig = rig_for(w)
    w.set_ptu(*w.aim_ptu(np.array([CX, 0.0, 0.1]), laser="grid"))
    w.set_digital_outputs(0b10)
    _, px, vis = rig.laser_spot_truth(1, 3)
    diff, _ = _spot_frames(w, 1, 3, 0b10)
    assert vis.sum() >= 15
    errs = [np.linalg.norm(_centroid(diff, p, r=8) - p) for p in px[vis]]
    assert np.median(errs) < 0.1 and max(errs) < 0.2


def test_spot_in_the_gap_is_drawn_only_where_the_camera_sees_it(clean: World) -> None:
    w, rig = clean, rig_for(clean)
    mouth = np.array(w.group_truth(8).gap_centre_m)
    seen = []
    for target in (mouth + np.array([0.0, 0.05, -0.01]), mouth + np.array([0.0, -0.1, 0.0])):
        w.set_ptu(*w.aim_ptu(target))
        for cam in range(3):
            w.set_digital_outputs(0b01)
            pts, px, vis = rig.laser_spot_truth(cam, 0)
            assert pts[0, 0] > CX  # inside the slot, behind the front face
            diff, _ = _spot_frames(w, cam, 0, 0b01)
            x, y = round(px[0, 0]), round(px[0, 1])
            peak = diff[y - 2 : y + 3, x - 2 : x + 3].max()
            if vis[0]:
                assert peak > 10
            else:
                assert np.abs(diff).max() == 0  # nothing drawn anywhere
            seen.append(bool(vis[0]))
    assert not all(seen), "expected at least one camera not to see into the slot"
    # A point on the hidden back face is never visible.
    assert not rig.visible(0, np.array([[1.2 + DX, 0.1, 0.0]]), 0).any()


def test_projection_matches_opencv(jittery: World) -> None:
    rig = rig_for(jittery)
    pts = np.array([[CX, -0.3, 0.324], [0.9 + DX, 0.2, -0.5], [0.3 + DX, -0.6, 0.1], [CX, 0.4, -0.7]])
    for cam in range(3):
        m = rig.models[cam]
        R_wc = rig.R_world_cam_true(cam, 42)
        rvec, _ = cv2.Rodrigues(R_wc.T)
        tvec = -R_wc.T @ m.C
        K = np.array([[m.f_px, 0, m.cx_px], [0, m.f_px, m.cy_px], [0, 0, 1.0]])
        ref, _ = cv2.projectPoints(pts, rvec, tvec, K, np.array([m.k1, 0, 0, 0, 0.0]))
        assert project_true(jittery, cam, pts, 42) == pytest.approx(ref[:, 0, :], abs=1e-6)
        assert not np.allclose(rig.project_true(cam, pts, 43), rig.project_true(cam, pts, 42))


def test_cameras_see_the_corner_region() -> None:
    """BRIEF layout: every camera sees about 0.7 m around the corner, z from -0.70 to 0.40."""
    w = _world({})
    rig = rig_for(w)
    corner = np.array([CX, -0.3])
    for cam in range(3):
        m = rig.models[cam]
        assert m.centre_m[0] < CX and m.centre_m[1] < -0.3 and m.centre_m[2] > 0.324
        assert 1.5 <= np.linalg.norm(np.array(m.centre_m) - [CX, -0.3, 0.324]) <= 2.5
        for z in (-0.7, 0.324):
            pts = np.array([[*corner, z], [CX, 0.4, z], [1.2 + DX, -0.3, z]])
            px = rig.project_true(cam, pts, 0)
            assert (px[:, 0] > 0).all() and (px[:, 0] < 1280).all() and (px[:, 1] > 0).all() and (px[:, 1] < 1024).all()
    dirs = [rig.models[i].R[:, 2] for i in range(3)]
    for i in range(3):
        for j in range(i + 1, 3):
            ang = math.degrees(math.acos(float(dirs[i] @ dirs[j])))
            assert 20.0 <= ang <= 60.0


@pytest.mark.parametrize("sigma", [1.0, 3.0])
def test_image_noise_matches_noise_sigma(sigma: float) -> None:
    w = _world({"cameras": {**SMALL, "noise_sigma": sigma, "jitter_deg": 0.0}, "lighting": {"flicker": 0.0}})
    a, _ = render_camera(w, 0, 0.0, 1)
    b, _ = render_camera(w, 0, 0.0, 2)
    ok = (a > 15) & (a < 240) & (b > 15) & (b < 240)
    measured = (a.astype(float) - b.astype(float))[ok].std() / math.sqrt(2)
    expected = math.sqrt(sigma**2 + 1 / 12)  # plus 8-bit quantisation
    assert measured == pytest.approx(expected, rel=0.05)


def test_same_seed_gives_byte_identical_frames() -> None:
    tables = {"cameras": SMALL}
    w1, w2 = _world(tables, seed=5), _world(tables, seed=5)
    for w in (w1, w2):
        w.set_ptu(*w.aim_ptu(np.array([CX, 0.0, 0.1]), laser="grid"))
        w.set_digital_outputs(0b11)
    for cam in range(3):
        a, ta = render_camera(w1, cam, 1.5, 7)
        b, tb = render_camera(w2, cam, 1.5, 7)
        assert a.dtype == np.uint8 and a.shape == (256, 320)
        assert a.tobytes() == b.tobytes() and ta == tb == 1_500_000_000
    assert render_camera(w1, 0, 0.0, 8)[0].tobytes() != render_camera(w1, 0, 0.0, 7)[0].tobytes()
    w3 = _world(tables, seed=6)
    w3.set_ptu(*w1.ptu())
    w3.set_digital_outputs(0b11)
    assert render_camera(w3, 0, 0.0, 7)[0].tobytes() != render_camera(w1, 0, 0.0, 7)[0].tobytes()


def test_flicker_changes_brightness_between_frames() -> None:
    w = _world({"cameras": {**SMALL, "noise_sigma": 0.0, "jitter_deg": 0.0}, "lighting": {"flicker": 0.2}})
    means = [render_camera(w, 0, 0.0, s)[0].astype(float).mean() for s in range(6)]
    rel = np.array(means) / np.mean(means)
    assert rel.max() - rel.min() > 0.05 and rel.max() < 1.25 and rel.min() > 0.75


def test_bump_moves_one_camera_after_the_configured_group() -> None:
    w = _world({"cameras": {**SMALL, "jitter_deg": 0.0, "bump_deg": 1.0, "bump_after_group": 1, "bump_camera": 2}})
    rig: CameraRig = rig_for(w)
    p = np.array([[CX, -0.3, 0.0]])
    before = [rig.project_true(c, p, 0) for c in range(3)]
    w.remove_top_group()
    after = [rig.project_true(c, p, 0) for c in range(3)]
    assert np.allclose(before[0], after[0]) and np.allclose(before[1], after[1])
    shift = float(np.linalg.norm(after[2] - before[2]))
    f = rig.models[2].f_px
    assert 0.3 * f * math.radians(1.0) < shift < 1.5 * f * math.radians(1.0)


def test_cues_are_drawn_at_their_true_projections_when_lit(clean: World) -> None:
    from cellctl.csm.kinematics import inverse_numeric

    w, rig = clean, rig_for(clean)
    R = np.column_stack([[0, 1, 0], [0, 0, 1], [1, 0, 0]]).astype(float)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array(w.group_truth(8).gap_centre_m) + np.array([0.0, 0.0, 0.06]) - R @ w.tool_juncture_flange
    q = inverse_numeric(w.true_dh, T, np.array([2.11, -1.97, 2.76, -0.79, 0.54, 0.0]))
    w.set_joints(q)
    try:
        lit = 0b111111 << 3
        n_checked = 0
        for cam in range(3):
            _, px, vis = rig.cue_truth(cam, 4)
            diff, _ = _spot_frames(w, cam, 4, lit)
            for k in np.nonzero(vis)[0]:
                c = _centroid(diff, px[k], r=6)
                assert np.linalg.norm(c - px[k]) < 0.3
                n_checked += 1
            for k in np.nonzero(~vis)[0]:
                x, y = round(px[k, 0]), round(px[k, 1])
                if 3 <= x < 1277 and 3 <= y < 1021:
                    assert diff[y - 1 : y + 2, x - 1 : x + 2].max() < 50
        assert n_checked >= 6
        # The tool silhouette is in the image: it changes pixels near the blade.
        img_tool, _ = render_camera(w, 0, 0.0, 4)
    finally:
        w.set_joints(np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]))
    img_away, _ = render_camera(w, 0, 0.0, 4)
    tip = rig.project_true(0, w.cue_positions_true(q)[4:5], 4)[0]
    assert np.isfinite(tip).all()
    assert (img_tool.astype(int) != img_away.astype(int)).sum() > 500


def test_background_recast_after_a_pick() -> None:
    import threading

    w = _world({"cameras": SMALL})
    rig = rig_for(w)
    rig.enable_background_recast()
    before = render_camera(w, 0, 0.0, 1)[0]
    w.remove_top_group()
    for th in [t for t in threading.enumerate() if t.name == "twin-recast"]:
        th.join(30)
    assert all(c.version == w.version for c in rig._caches)
    assert render_camera(w, 0, 0.0, 1)[0].tobytes() != before.tobytes()


@settings(max_examples=50, deadline=None)
@given(
    x=st.floats(0.0, 1279.0),
    y=st.floats(0.0, 1023.0),
    t=st.floats(0.5, 4.0),
    cam=st.integers(0, 2),
    seq=st.integers(0, 10_000),
)
def test_pixel_ray_round_trip(x: float, y: float, t: float, cam: int, seq: int) -> None:
    """A point on the true ray of pixel (x, y) of frame `seq` projects back onto that pixel."""
    rig = _ROUND_TRIP_RIG
    m = rig.models[cam]
    xn, yn = undistort(np.array([(x - m.cx_px) / m.f_px]), np.array([(y - m.cy_px) / m.f_px]), m.k1)
    d_cam = np.array([xn[0], yn[0], 1.0])
    p = m.C + t * rig.R_world_cam_true(cam, seq) @ d_cam
    assert rig.project_true(cam, p[None], seq)[0] == pytest.approx([x, y], abs=1e-6)


_ROUND_TRIP_RIG = CameraRig(_world({"cameras": {"jitter_deg": 0.1, "distortion_k1": -0.12}}))
