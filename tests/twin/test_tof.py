"""Wrist ToF: depth accuracy on a flat face, noise, invalid pixels, flying pixels, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.csm.kinematics import inverse_all, inverse_numeric
from cellctl.twin.scenario import Scenario, parse_scenario
from cellctl.twin.tof import INVALID_NO_RETURN, INVALID_SATURATED, render_tof, tof_pose_true, tof_rays
from cellctl.twin.world import World

CX = Scenario().cell.corner_m[0]  # front face plane x at yaw 0 (BRIEF layout)
ABOVE = [CX + 0.15, 0.1, 0.8]  # flange above the stack top, within the UR10e's reach
DOWN = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # flange z down, x along world x
UP = np.column_stack([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])


SMALL = {"resolution": [160, 120], "focal_px": 131.25}  # the default camera at a quarter of the pixels


def _world(**tof: object) -> World:
    tof = {"dropout": 0.0, **SMALL, **tof}
    return World(parse_scenario({"stack": {"lean_m": 0.0, "roughness_m": 0.0, "edge_round_m": 0.0}, "tof": tof}))


def _pose(w: World, R: np.ndarray, p: list[float]) -> None:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    q0 = inverse_all(w.nominal_dh, T)[0]
    w.set_joints(inverse_numeric(w.true_dh, T, q0))


def test_format_and_intrinsics() -> None:
    w = _world(resolution=[640, 480], focal_px=525.0)
    _pose(w, DOWN, ABOVE)
    depth, ir, intr, t_ns = render_tof(w, 0, t_s=2.0)
    assert depth.shape == ir.shape == (480, 640) and depth.dtype == ir.dtype == np.uint16
    assert intr == (525.0, 525.0, 319.5, 239.5) and t_ns == 2_000_000_000


@pytest.mark.parametrize("noise_rel", [0.0, 0.005, 0.02])
def test_depth_on_the_flat_top_face(noise_rel: float) -> None:
    """Radial depth against the analytic distance to the plane z = top, with the configured noise."""
    w = _world(noise_rel=noise_rel, flying_pixels=0.0)
    _pose(w, DOWN, ABOVE)
    depth, _, _, _ = render_tof(w, 3)
    T = tof_pose_true(w)
    d = tof_rays(w) @ T[:3, :3].T
    r_true = (w.stack_top_z() - T[2, 3]) / d[..., 2]
    patch = (slice(50, 70), slice(65, 95))  # image centre: top face of the stack
    got = depth[patch].astype(float) / 1000.0
    assert (depth[patch] > 0).all() and (depth[patch] < 65535).all()
    rel = (got - r_true[patch]) / r_true[patch]
    err = got - r_true[patch]
    assert abs(err.mean()) < 0.0005 + 4 * noise_rel * r_true[patch].mean() / np.sqrt(err.size)  # unbiased
    if noise_rel == 0.0:
        assert np.abs(got - r_true[patch]).max() <= 0.0005 + 1e-9  # mm rounding only
    else:
        assert rel.std() == pytest.approx(noise_rel, rel=0.1)


def test_invalid_pixels_no_return_and_saturated() -> None:
    w = _world()
    _pose(w, UP, [0.5, 0.0, 0.8])  # looking at the ceiling: nothing to return light
    depth, ir, _, _ = render_tof(w, 0)
    # The blade, 10-25 cm in front of the sensor, is in the upper image rows and saturates the sensor.
    sat = depth == INVALID_SATURATED
    assert sat[:15].mean() > 0.5 and (ir[sat] == 65535).all()
    # Nothing at all in the lower half (the press board is outside the field of view).
    assert (depth[75:] == INVALID_NO_RETURN).all() and (ir[75:] == 0).all()
    assert (depth == INVALID_NO_RETURN).mean() > 0.7


def test_flying_pixels_on_depth_edges() -> None:
    counts = []
    for fp in (0.0, 0.5):
        w = _world(flying_pixels=fp, noise_rel=0.0)
        _pose(w, DOWN, [CX + 0.02, -0.28, 0.8])  # above the corner: top face next to the floor far below
        depth, _, _, _ = render_tof(w, 1)
        dm = depth.astype(float) / 1000.0
        top = 0.78 - w.stack_top_z()
        valid = (depth > 0) & (depth < 65535)
        # Flying pixels float in the air: well behind the top, well in front of the pallet and floor.
        between = valid & (dm > top + 0.1) & (dm < top + 0.8)
        counts.append(int(between.sum()))
    assert counts[1] > counts[0] + 10  # (side faces seen at a grazing angle are in between too)


def test_same_seq_same_frame() -> None:
    w = _world()
    _pose(w, DOWN, ABOVE)
    a = render_tof(w, 5)
    b = render_tof(w, 5)
    c = render_tof(w, 6)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    assert a[0].tobytes() != c[0].tobytes()
