"""laser_scan's boxes per shot and camera: the spots searched and the frame's shake measured over the box of the
aim point's cube, made once per aim point and camera over a pass."""

from __future__ import annotations

import numpy as np

from cellctl.vision.matching import LinearViews, region_roi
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


def test_each_shot_gets_its_aim_points_cube_box_made_once_per_aim_and_camera() -> None:
    plan = scan_plan(_ctx(), CORNER, 0.0, 0)  # type: ignore[arg-type]
    memo: dict = {}
    aims = set()
    for sh in plan.shots:
        views = _views(np.asarray(sh.aim_m))
        aims.add(sh.aim_m)
        for cam in views.P:
            search, shake = shot_rois(views, cam, (1280, 1024), memo)
            assert (search, shake) == shot_rois(views, cam, (1280, 1024))  # the memo changes nothing
            assert search == shake == region_roi(views, cam, ROI_RADIUS_M, (1280, 1024))
            assert search is not None
    assert len(aims) < len(plan.shots)  # shots share aim points: the memo has work to save
    assert len(memo) == 2 * len(aims)
