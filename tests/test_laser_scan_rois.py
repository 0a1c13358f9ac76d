"""laser_scan's two boxes per shot and camera: the spots searched along the shot's beams, the frame's shake
measured over the aim point's cube (made once per aim point and camera over a pass)."""

from __future__ import annotations

import numpy as np

from cellctl.vision.matching import LinearViews, region_roi
from cellctl.vision.scan import PtuMount, grid_beams
from states.laser_scan import ROI_RADIUS_M, scan_plan, shot_rois
from tests.test_laser_scan_passes import CORNER, _ctx


def _views(aim: np.ndarray) -> LinearViews:
    """Two pinhole cameras 2 m from the stack looking at it (f = 1500 px), linearised about `aim`."""
    P = {}
    for cam, eye in (("cam0", np.array([-1.2, -1.4, 1.6])), ("cam1", np.array([-1.4, 0.6, 1.5]))):
        z = (CORNER - eye) / np.linalg.norm(CORNER - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = np.array([[1500.0, 0, 640], [0, 1500.0, 512], [0, 0, 1]])
        P[cam] = K @ np.c_[R, -R @ eye]
    return LinearViews(centre_m=aim, P=P, rms_px={c: 0.0 for c in P})


def test_the_search_box_follows_the_beams_and_the_shake_box_is_the_cubes_made_once_per_aim() -> None:
    ctx = _ctx()
    las = ctx.settings.laser
    plan = scan_plan(ctx, CORNER, 0.0, 0)  # type: ignore[arg-type]
    memo: dict = {}
    aims = set()
    for sh in plan.shots:
        views = _views(np.asarray(sh.aim_m))
        beams = grid_beams(sh.pan_rad, sh.tilt_rad, PtuMount(), grid=las.grid, pitch_deg=las.pitch_deg)
        aims.add(sh.aim_m)
        for cam in views.P:
            search, shake = shot_rois(views, cam, beams, (1280, 1024), memo)
            assert (search, shake) == shot_rois(views, cam, beams, (1280, 1024))  # the memo changes nothing
            assert search == region_roi(views, cam, ROI_RADIUS_M, (1280, 1024), beams=beams)
            assert shake == region_roi(views, cam, ROI_RADIUS_M, (1280, 1024))
            assert search is not None and shake is not None
            area = (search[2] - search[0]) * (search[3] - search[1])
            assert area < (shake[2] - shake[0]) * (shake[3] - shake[1])  # the beams cover less than the cube
    assert len(memo) == 2 * len(aims)
