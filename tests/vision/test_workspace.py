"""Workspace detection (paper 001) on hand-made ray-cast frames with known geometry and on the twin's ToF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cellctl.csm.kinematics import rpy_to_matrix
from cellctl.faults import FrameInvalid, WorkspaceNotFound
from cellctl.vision.workspace import (
    WorkspaceParams,
    detect_workspace,
    detect_workspace_full,
    groups_left,
    survey_stack,
)
from cellctl.vision.workspace_common import deproject_paper, order_vertices, tcp_matrix, unit_rays
from cellctl.vision.workspace_numpy import PAD, grid_components, ray_spacing
from cellctl.vision.workspace_synth import (
    Box,
    Scene,
    TofModel,
    look_at,
    pose_from_matrix,
    render_frame,
    stack_scene,
)

# Full resolution: the paper's filter radii are tuned to this pixel density (at half resolution the radial
# filter rejects most of the cloud).
SMALL = TofModel()
# The shared layout's stack: corner at (0.85, -0.30), top centre at (1.15, 0.15).
TOP_DOWN = look_at([1.15, 0.15, 1.2], [1.15, 0.15, 0.3])
TILTED = look_at([0.60, -0.3, 1.2], [1.10, 0.12, 0.3])


def _frame(scene: Scene, T: np.ndarray, model: TofModel = SMALL) -> tuple[np.ndarray, np.ndarray]:
    return render_frame(scene, T, model)


def _err_mm(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(found - order_vertices(truth), axis=1) * 1e3


@pytest.fixture(scope="module")
def stack8() -> tuple[Scene, Box]:
    return stack_scene(8)


def test_top_down_vertices_within_noise(stack8: tuple[Scene, Box]) -> None:
    scene, stack = stack8
    ir, depth = _frame(scene, TOP_DOWN)
    v = detect_workspace(ir, depth, SMALL.intrinsics, pose_from_matrix(TOP_DOWN))
    truth = order_vertices(stack.top_vertices())
    assert v.shape == (4, 3)
    # xy is set by the edges (sub-centimetre); z by the highest surviving noisy point (range noise 0.5 %).
    assert np.abs(v[:, :2] - truth[:, :2]).max() < 0.008
    assert 0.0 < v[0, 2] - truth[0, 2] < 0.02


def test_tilted_view_with_clutter_behind(stack8: tuple[Scene, Box]) -> None:
    scene, stack = stack8
    ir, depth = _frame(scene, TILTED)
    res = detect_workspace_full(ir, depth, SMALL.intrinsics, pose_from_matrix(TILTED))
    assert _err_mm(res.vertices_base, stack.top_vertices()).max() < 25.0
    assert abs(res.top_z_m - stack.top_vertices()[0, 2]) < 0.006


def test_invalid_pixels_are_ignored(stack8: tuple[Scene, Box]) -> None:
    scene, stack = stack8
    model = TofModel(dropout=0.05, saturated=0.02, flying_pixels=1.0, seed=3)
    ir, depth = _frame(scene, TOP_DOWN, model)
    assert np.count_nonzero(depth == 65535) > 1000 and np.count_nonzero(depth == 0) > 1000
    v = detect_workspace(ir, depth, SMALL.intrinsics, pose_from_matrix(TOP_DOWN))
    assert _err_mm(v, stack.top_vertices()).max() < 25.0


def test_uint16_ir_with_saturation_is_accepted(stack8: tuple[Scene, Box]) -> None:
    scene, stack = stack8
    ir, depth = _frame(scene, TOP_DOWN)
    ir16 = ir.astype(np.uint16) * 200
    ir16[:10, :] = 65535  # the tool in view saturates the IR: not the workspace
    v = detect_workspace(ir16, depth, SMALL.intrinsics, pose_from_matrix(TOP_DOWN))
    assert _err_mm(v, stack.top_vertices()).max() < 25.0


@pytest.mark.parametrize("yaw_deg", [-12.0, 0.0, 8.0])
def test_survey_stack_yaw_corner_height(yaw_deg: float) -> None:
    groups = 5
    scene, stack = stack_scene(groups, yaw_rad=math.radians(yaw_deg), offset_m=(0.02, -0.01))
    T = look_at([1.15, 0.15, 0.95], [1.15, 0.15, 0.0])
    ir, depth = _frame(scene, T)
    s = survey_stack(ir, depth, SMALL.intrinsics, pose_from_matrix(T))
    assert abs(math.degrees(s.yaw_rad) - yaw_deg) < 1.0
    corner_true = np.array([0.85 + 0.02, -0.30 - 0.01])
    assert np.linalg.norm(s.corner_m[:2] - corner_true) < 0.015
    assert abs(s.top_z_m - stack.top_vertices()[0, 2]) < 0.006
    assert s.groups_left == groups
    assert abs(s.footprint_m[0] - 0.90) < 0.02 and abs(s.footprint_m[1] - 0.60) < 0.02


def test_survey_rejects_partial_view(stack8: tuple[Scene, Box]) -> None:
    scene, _ = stack8
    T = look_at([0.85, 0.0, 0.9], [1.0, 0.0, 0.3])  # too close: the far part of the top is out of view
    ir, depth = _frame(scene, T)
    with pytest.raises(WorkspaceNotFound) as exc:
        survey_stack(ir, depth, SMALL.intrinsics, pose_from_matrix(T))
    assert exc.value.context["reason"] == "implausible_box"


def test_no_contour_in_black_ir(stack8: tuple[Scene, Box]) -> None:
    scene, _ = stack8
    _, depth = _frame(scene, TOP_DOWN)
    with pytest.raises(WorkspaceNotFound) as exc:
        detect_workspace(np.zeros_like(depth, dtype=np.uint8), depth, SMALL.intrinsics, pose_from_matrix(TOP_DOWN))
    assert exc.value.context["reason"] == "no_contour"


def test_too_few_points_when_depth_missing_in_mask(stack8: tuple[Scene, Box]) -> None:
    scene, _ = stack8
    ir, depth = _frame(scene, TOP_DOWN)
    depth = depth.copy()
    depth[ir > 60] = 0  # the bright top returns no range
    with pytest.raises(WorkspaceNotFound) as exc:
        detect_workspace(ir, depth, SMALL.intrinsics, pose_from_matrix(TOP_DOWN))
    assert exc.value.context["reason"] == "too_few_points"


def test_implausible_box_too_small() -> None:
    scene = Scene((Box((1.15, 0.15, -0.2), (0.08, 0.10, 1.4), 0.0, 0.9),))
    T = look_at([1.15, 0.15, 0.9], [1.15, 0.15, 0.0])
    ir, depth = _frame(scene, T)
    with pytest.raises(WorkspaceNotFound) as exc:
        detect_workspace(ir, depth, SMALL.intrinsics, pose_from_matrix(T), WorkspaceParams(min_contour_area_px=200))
    assert exc.value.context["reason"] == "implausible_box"


@pytest.mark.parametrize(
    ("ir", "depth"),
    [
        (np.zeros((480, 640), np.uint8), np.zeros((480, 641), np.uint16)),  # shapes differ
        (np.zeros((480, 640), np.uint8), np.ones((480, 640), np.float32)),  # depth not uint16
        (np.zeros((480, 640), np.float64), np.ones((480, 640), np.uint16)),  # ir dtype
        (np.zeros((480, 640, 3), np.uint8), np.ones((480, 640, 3), np.uint16)),  # not 2D
        (np.zeros((480, 640), np.uint8), np.full((480, 640), 65535, np.uint16)),  # no valid depth
    ],
)
def test_bad_frames_raise_frame_invalid(ir: np.ndarray, depth: np.ndarray) -> None:
    with pytest.raises(FrameInvalid):
        detect_workspace(ir, depth, SMALL.intrinsics, (0, 0, 1, 0, 0, 0))


def test_bad_intrinsics_and_pose_raise_frame_invalid(stack8: tuple[Scene, Box]) -> None:
    scene, _ = stack8
    ir, depth = _frame(scene, TOP_DOWN)
    with pytest.raises(FrameInvalid):
        detect_workspace(ir, depth, (0.0, 525.0, 319.5, 239.5), pose_from_matrix(TOP_DOWN))
    with pytest.raises(FrameInvalid):
        detect_workspace(ir, depth, SMALL.intrinsics, (0.0, 0.0, float("nan"), 0.0, 0.0, 0.0))
    with pytest.raises(FrameInvalid):
        detect_workspace(ir, depth, SMALL.intrinsics, (0.0, 0.0, 1.0))  # type: ignore[arg-type]


# Fast vs reference: the fast path's one approximation that moves vertices on these frames is the sampled
# statistical threshold (about 1 % of it): a point near the threshold may flip, moving a vertex by up to ~3 mm.
FAST_VS_REF_TOL_M = 0.003


def test_fast_path_matches_open3d_reference(stack8: tuple[Scene, Box]) -> None:
    from cellctl.vision.workspace_reference import detect_workspace_reference

    scene, _ = stack8
    T = look_at([0.55, -0.4, 1.4], [1.15, 0.15, 0.3])  # far: few points, so the reference stays quick
    ir, depth = _frame(scene, T)
    pose = pose_from_matrix(T)
    fast = detect_workspace(ir, depth, SMALL.intrinsics, pose)
    ref = detect_workspace_reference(ir, depth, SMALL.intrinsics, pose)
    assert np.linalg.norm(fast - ref.vertices_base, axis=1).max() < FAST_VS_REF_TOL_M


@pytest.fixture(scope="module")
def bad_frames(stack8: tuple[Scene, Box]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, WorkspaceParams]]:
    """Frames each detector must refuse, by the reason it must give."""
    ir, depth = _frame(stack8[0], TOP_DOWN)
    no_range = depth.copy()
    no_range[ir > 60] = 0  # the bright top returns no range
    tiny = Scene((Box((1.15, 0.15, -0.2), (0.08, 0.10, 1.4), 0.0, 0.9),))
    T_tiny = look_at([1.15, 0.15, 0.9], [1.15, 0.15, 0.0])
    ir_t, depth_t = _frame(tiny, T_tiny)
    return {
        "no_contour": (np.zeros_like(ir), depth, TOP_DOWN, WorkspaceParams()),
        "too_few_points": (ir, no_range, TOP_DOWN, WorkspaceParams()),
        "implausible_box": (ir_t, depth_t, T_tiny, WorkspaceParams(min_contour_area_px=200)),
    }


@pytest.mark.parametrize("reason", ["no_contour", "too_few_points", "implausible_box"])
def test_fast_and_reference_fail_alike_on_bad_frames(bad_frames: dict, reason: str) -> None:
    from cellctl.vision.workspace_reference import detect_workspace_reference

    ir, depth, T, params = bad_frames[reason]
    reasons = []
    for detector in (detect_workspace_full, detect_workspace_reference):
        with pytest.raises(WorkspaceNotFound) as exc:
            detector(ir, depth, SMALL.intrinsics, pose_from_matrix(T), params)
        reasons.append(exc.value.context["reason"])
    assert reasons == [reason, reason]


@pytest.fixture(scope="module")
def twin_view() -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float], np.ndarray, object]:
    """One twin ToF capture of the whole top, 0.95 m away, with the pose the daemon knows (nominal FK)."""
    tof = pytest.importorskip("cellctl.twin.tof")
    from cellctl.csm.kinematics import forward, inverse, invert
    from cellctl.twin.scenario import Scenario
    from cellctl.twin.world import World

    world = World(Scenario())
    z = world.stack_top_z() - world.pallet_top_z_m
    # Look at the middle of the top from 0.55 m in front of it and 0.78 m above (the whole top in view, clear
    # of the finger blade, which hides the upper image rows).
    top = world.from_stack(np.array([[0.3, 0.45, z]]))[0]
    T_cam = look_at(top + np.array([-0.55, 0.0, 0.78]), top)
    q = inverse(world.nominal_dh, T_cam @ invert(world.T_flange_tof), world.joints())
    world.set_joints(q)
    depth, ir, K, _ = tof.render_tof(world, 0)
    T_nom = forward(world.nominal_dh, q) @ world.T_flange_tof
    return ir, depth, K, T_nom, world


def test_fast_path_matches_open3d_reference_on_twin_frame(twin_view: tuple) -> None:
    from cellctl.vision.workspace_reference import detect_workspace_reference

    ir, depth, K, T_nom, _ = twin_view
    pose = pose_from_matrix(T_nom)
    fast = detect_workspace(ir, depth, K, pose)
    ref = detect_workspace_reference(ir, depth, K, pose)
    assert np.linalg.norm(fast - ref.vertices_base, axis=1).max() < FAST_VS_REF_TOL_M


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.booleans(), min_size=48, max_size=48),
    st.lists(st.booleans(), min_size=42, max_size=42),
    st.lists(st.booleans(), min_size=40, max_size=40),
)
def test_grid_components_match_a_graph_search(nodes: list[bool], rights: list[bool], downs: list[bool]) -> None:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    h, w = 6, 8
    node = np.array(nodes).reshape(h, w)
    right = np.array(rights).reshape(h, w - 1)
    down = np.array(downs).reshape(h - 1, w)
    n_lab, labels = grid_components(node, right, down)
    idx = np.arange(h * w).reshape(h, w)
    er = right & node[:, 1:] & node[:, :-1]
    ed = down & node[1:] & node[:-1]
    src = np.concatenate([idx[:, :-1][er], idx[:-1, :][ed]])
    dst = np.concatenate([idx[:, 1:][er], idx[1:, :][ed]])
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(h * w, h * w))
    _, comp = connected_components(graph, directed=False)
    assert np.all((labels > 0) == node)
    assert n_lab - 1 == len(np.unique(comp[node.ravel()]))
    lab = labels[node]
    ref = comp[node.ravel()]
    # Same partition of the nodes: a one-to-one map between the two labellings.
    assert len(set(zip(lab.tolist(), ref.tolist(), strict=True))) == len(np.unique(ref))


@settings(max_examples=80, deadline=None)
@given(
    u=st.integers(0, 639),
    v=st.integers(0, 479),
    du=st.integers(-11, 11),
    dv=st.integers(-11, 11),
)
def test_ray_spacing_bounds_the_angle_between_window_rays(u: int, v: int, du: int, dv: int) -> None:
    # The window proofs rest on this: rays c pixels apart (Chebyshev, c <= the largest window + 1) are at least
    # c times the pixel's spacing bound apart in angle, so a point at range r is at least r sin(c * ang) from
    # every point outside its (2c - 1)^2 window.
    K = (525.0, 525.0, 319.5, 239.5)
    shape = (480, 640)
    c = max(abs(du), abs(dv))
    assume(c > 0 and 0 <= u + du < 640 and 0 <= v + dv < 480)
    rays = unit_rays(shape, K)
    ang = ray_spacing(shape, K).reshape(480 + 2 * PAD, 640 + 2 * PAD)[v + PAD, u + PAD]
    # The angle from the float32 rays in float64, by atan2: acos of a float32 dot product near 1 is off by
    # several per cent at these angles (hypothesis found 0.2 % below the bound that way).
    a, b = rays[v, u].astype(np.float64), rays[v + dv, u + du].astype(np.float64)
    angle = math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b))
    assert angle >= c * float(ang) * (1 - 1e-4)


@settings(max_examples=60, deadline=None)
@given(
    u=st.floats(0, 639),
    v=st.floats(0, 479),
    r=st.floats(0.2, 4.0),
)
def test_deprojection_round_trip(u: float, v: float, r: float) -> None:
    fx, fy, cx, cy = 525.0, 520.0, 319.5, 239.5
    p = deproject_paper(np.array([u]), np.array([v]), np.array([r]), (fx, fy, cx, cy))[0]
    assert math.isclose(float(np.linalg.norm(p)), r, rel_tol=1e-9)  # depth is radial
    assert math.isclose(fx * p[0] / p[2] + cx, u, abs_tol=1e-6)  # and projects back onto its pixel
    assert math.isclose(fy * p[1] / p[2] + cy, v, abs_tol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_tcp_matrix_is_mz_my_mx(rpy: tuple[float, float, float]) -> None:
    T = tcp_matrix((0.1, 0.2, 0.3, *rpy))
    rx, ry, rz = rpy
    Mx = np.array([[1, 0, 0], [0, math.cos(rx), -math.sin(rx)], [0, math.sin(rx), math.cos(rx)]])
    My = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    Mz = np.array([[math.cos(rz), -math.sin(rz), 0], [math.sin(rz), math.cos(rz), 0], [0, 0, 1]])
    assert np.allclose(T[:3, :3], Mz @ My @ Mx)
    assert np.allclose(T[:3, :3], rpy_to_matrix(*rpy))


def test_groups_left() -> None:
    assert groups_left(0.324) == 8
    assert groups_left(-0.636) == 0
    assert groups_left(-0.516 + 0.004) == 1


def test_twin_frame(twin_view: tuple) -> None:
    ir, depth, K, T_nom, world = twin_view
    z = world.stack_top_z() - world.pallet_top_z_m
    truth = world.from_stack(np.array([[0, 0, z], [0.6, 0, z], [0.6, 0.9, z], [0, 0.9, z]]))
    # The daemon knows only the nominal kinematics: FK(q) @ T_flange_tof.
    s = survey_stack(ir, depth, K, pose_from_matrix(T_nom))
    assert _err_mm(s.vertices_base, truth).max() < 30.0
    assert abs(s.top_z_m - world.stack_top_z()) < 0.01
    assert s.groups_left == world.groups_remaining
    assert abs(s.yaw_rad) < math.radians(1.5)
