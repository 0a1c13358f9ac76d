"""World geometry: ray casts against analytic planes, crunch, lean, picking, lasers."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cellctl.twin.scenario import Scenario, parse_scenario
from cellctl.twin.world import (
    SURF_FLOOR,
    SURF_FRONT,
    SURF_PALLET,
    SURF_SIDE,
    SURF_SLOT,
    SURF_TOP,
    World,
    ray_boxes,
)

CX = Scenario().cell.corner_m[0]  # front face plane x at yaw 0 (BRIEF layout)
DX = CX - 0.60  # the layout moved the cell by DX in x
FLAT = {"stack": {"lean_m": 0.0, "roughness_m": 0.0, "edge_round_m": 0.0}}


def _world(**tables: dict) -> World:
    data: dict = {k: dict(v) for k, v in FLAT.items()}
    for k, v in tables.items():
        data.setdefault(k, {}).update(v)
    return World(parse_scenario(data))


def test_layout_numbers_of_the_brief() -> None:
    w = _world()
    assert w.stack_top_z() == pytest.approx(-0.756 + 0.12 * 9)
    t = w.group_truth(8)
    assert t.corner_m == pytest.approx((0.85, -0.30, 0.324))
    assert t.normals == ((-1.0, -0.0, -0.0), (0.0, -1.0, -0.0), (0.0, 0.0, 1.0))
    assert t.gap_centre_m == pytest.approx((0.85, -0.30 + 0.10 + 0.15, 0.204 + 0.02))
    assert t.insertion_dir == pytest.approx((1.0, 0.0, 0.0))


def test_ray_boxes_slab_test() -> None:
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    o = np.array([[-1.0, 0.5, 0.5], [0.5, 0.5, 3.0], [2.0, 2.0, 2.0], [0.5, 0.5, 0.5]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t, box, n = ray_boxes(o, d, lo, hi)
    assert t[:2] == pytest.approx([1.0, 2.0])
    assert math.isinf(t[2]) and box[2] == -1
    assert t[3] == 0.0  # origin inside
    assert n[0] == pytest.approx([-1, 0, 0]) and n[1] == pytest.approx([0, 0, 1])


@settings(max_examples=60, deadline=None)
@given(
    y=st.floats(-0.28, 0.58),
    z_frac=st.floats(0.05, 0.95),
    group=st.integers(0, 8),
    dy=st.floats(-0.3, 0.3),
    dz=st.floats(-0.3, 0.3),
)
def test_rays_hit_the_front_face_plane(y: float, z_frac: float, group: int, dy: float, dz: float) -> None:
    """A ray from in front of the stack aimed at a front-face point hits the front face plane there."""
    w = _WORLD
    z = -0.756 + 0.12 * (group + z_frac)
    gap_top = -0.756 + 0.12 * group + (w.gap_height_m[group] if group else 0.0)
    in_slot_v = -0.2 <= y <= 0.1
    if group > 0 and in_slot_v and z <= gap_top + 1e-3:
        return  # that point is the slot mouth
    target = np.array([CX, y, z])
    origin = target + np.array([-1.0, dy, dz])
    if origin[2] < -0.7:
        return  # the pallet would be in the way
    hits = w.raycast(origin[None], (target - origin)[None])
    assert hits.distance_m[0] == pytest.approx(np.linalg.norm(target - origin), abs=1e-9)
    assert hits.points[0] == pytest.approx(target, abs=1e-9)
    assert hits.normals[0] == pytest.approx([-1.0, 0.0, 0.0])


_WORLD = _world()


def test_top_side_slot_pallet_and_floor() -> None:
    w = _WORLD
    o = np.array(
        [
            [0.9 + DX, 0.1, 2.0],  # down onto the top
            [0.9 + DX, -1.0, 0.0],  # +y onto the side face
            [DX, -0.05, 0.224],  # +x into the top group's slot: back wall 0.7 m ahead
            [0.55 + DX, 0.1, 0.0],  # down in front of the stack: pallet top
            [0.0, 0.0, 0.0],  # down near the robot: floor
        ]
    )
    d = np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0], [0, 0, -1.0]])
    r = w.raycast_detailed(o, d)
    assert r.distance_m == pytest.approx([2.0 - 0.324, 0.7, 0.7, 0.756, 0.9], abs=1e-9)
    assert list(r.surface) == [SURF_TOP, SURF_SIDE, SURF_SLOT, SURF_PALLET, SURF_FLOOR]
    assert r.normals[1] == pytest.approx([0, -1, 0]) and r.normals[2] == pytest.approx([-1, 0, 0])


@pytest.mark.parametrize("yaw_deg", [-12.0, 5.0, 15.0])
def test_yaw_and_offset_rotate_the_faces_about_the_corner(yaw_deg: float) -> None:
    w = _world(stack={"yaw_deg": yaw_deg, "offset_m": [0.05, -0.04]})
    a = math.radians(yaw_deg)
    corner = np.array([CX + 0.05, -0.34, 0.324])
    assert w.group_truth(8).corner_m == pytest.approx(tuple(corner))
    n_front = np.array([-math.cos(a), -math.sin(a), 0.0])
    along = np.array([-math.sin(a), math.cos(a), 0.0])
    target = corner + 0.6 * along + np.array([0, 0, -0.06])  # beyond the slot, middle of the top group
    origin = target + 0.8 * n_front + np.array([0.0, -0.1, 0.2])
    hits = w.raycast(origin[None], (target - origin)[None])
    assert hits.points[0] == pytest.approx(target, abs=1e-9)
    assert hits.normals[0] == pytest.approx(n_front)


@pytest.mark.parametrize("crunch", [0.0, 0.3, 0.8])
def test_crunch_gives_the_configured_gap_heights(crunch: float) -> None:
    """Measured by casting up and down from inside each slot."""
    w = _world(stack={"crunch": crunch, "gap_height_m": 0.05})
    n = w.n_groups
    measured = []
    for g in range(1, n + 1):
        inside = np.array(w.group_truth(g).gap_centre_inside_m)
        o = np.array([inside, inside])
        r = w.raycast(o, np.array([[0, 0, 1.0], [0, 0, -1.0]]))
        measured.append(r.distance_m.sum())
    expected = [0.05 * (1 - crunch * (n - g) / (n - 1)) for g in range(1, n + 1)]
    assert measured == pytest.approx(expected, abs=1e-9)
    assert measured[-1] == pytest.approx(0.05) and measured[0] == pytest.approx(0.05 * (1 - crunch))


def test_lean_shifts_groups_with_the_configured_sigma() -> None:
    w = World(parse_scenario({"scenario": {"groups": 20, "seed": 3}, "stack": {"lean_m": 0.01}}))
    shifts = np.array([w.group_truth(g).lean_m for g in range(1, 21)])
    assert 0.005 < shifts.std() < 0.016
    # The front face of a leaning group is where its truth says.
    t = w.group_truth(10)
    p = np.array(t.corner_m) + np.array([0.0, 0.7, -0.06])
    hits = w.raycast(np.array([[-0.5, p[1], p[2]]]), np.array([[1.0, 0, 0]]))
    assert hits.points[0, 0] == pytest.approx(t.corner_m[0], abs=2.5 * 0.002 + 1e-6)  # up to the bumps


def test_roughness_and_rounded_edges_perturb_but_stay_bounded() -> None:
    w = World(parse_scenario({"stack": {"lean_m": 0.0, "roughness_m": 0.003, "edge_round_m": 0.01}}))
    ys = np.linspace(-0.25, 0.55, 400)
    z = 0.324 - 0.06
    o = np.stack([np.full_like(ys, -0.5), ys, np.full_like(ys, z)], axis=1)
    r = w.raycast_detailed(o, np.tile([1.0, 0, 0], (len(ys), 1)))
    dev = r.points[:, 0] - CX
    assert np.abs(dev).max() <= 0.003 + 1e-9 and dev.std() > 0.0005
    tilt = np.degrees(np.arccos(np.clip(-r.normals[:, 0], -1, 1)))
    assert tilt.max() > 1.0
    # At the group's top edge, the rounding recedes the surface.
    o2 = np.array([[-0.5, 0.3, 0.324 - 0.002]])
    r2 = w.raycast(o2, np.array([[1.0, 0, 0]]))
    assert r2.points[0, 0] > CX + 0.003


def test_remove_top_group_lowers_the_stack() -> None:
    w = _world(scenario={"groups": 2})
    events: list[str] = []
    w.add_listener(events.append)
    v0 = w.version
    assert w.remove_top_group() == 2 and w.top_group == 1 and w.version == v0 + 1
    assert w.stack_top_z() == pytest.approx(-0.756 + 0.12 * 2)
    r = w.raycast(np.array([[0.9 + DX, 0.1, 2.0]]), np.array([[0, 0, -1.0]]))
    assert r.points[0, 2] == pytest.approx(-0.756 + 0.24)
    assert w.remove_top_group() == 1 and w.top_group is None
    with pytest.raises(ValueError, match="no pickable group"):
        w.remove_top_group()
    assert events == ["group_removed", "group_removed"]
    assert w.group_truth(2).index == 2  # truth outlives the group


def test_group_box_is_the_slab_its_boxes_fill_and_outlives_the_group() -> None:
    """The judge carries a lifted group as this box: the union of the group's solid boxes and its slot."""
    w = World(parse_scenario({"stack": {"lean_m": 0.004}, "scenario": {"seed": 3}}))
    lo, hi, grp = w.stack_boxes_local()
    for g in (0, 1, 8):
        b_lo, b_hi = w.group_box_local(g)
        assert b_lo == pytest.approx(lo[grp == g].min(axis=0)) and b_hi == pytest.approx(hi[grp == g].max(axis=0))
        assert b_hi - b_lo == pytest.approx([w.group_d_m, w.group_w_m, w.group_h_m])
    t8 = w.group_truth(8)
    before = w.group_box_local(8)
    w.remove_top_group()
    assert w.group_box_local(8)[0] == pytest.approx(before[0])
    assert w.from_stack(before[1][None])[0, 2] == pytest.approx(t8.top_z_m)
    with pytest.raises(ValueError, match=r"outside 0\.\.8"):
        w.group_box_local(9)


def _aim(w: World, target: np.ndarray) -> tuple[float, float]:
    return w.aim_ptu(target)


def test_lasers_follow_do_bits_and_pan_tilt() -> None:
    w = _WORLD
    pan, tilt = _aim(w, np.array([CX, 0.3, 0.1]))
    w.set_ptu(pan, tilt)
    w.set_digital_outputs(0)
    assert w.laser_beams()[0].shape == (0, 3)
    w.set_digital_output(0, True)
    o, d = w.laser_beams()
    assert o.shape == (1, 3)
    hits = w.laser_hits()
    assert hits.surface[0] == SURF_FRONT and hits.points[0, 0] == pytest.approx(CX)
    assert hits.points[0] == pytest.approx([CX, 0.3, 0.1], abs=1e-9)
    w.set_digital_outputs(0b10)
    o, d = w.laser_beams()
    assert o.shape == (49, 3)
    ang = np.degrees(np.arccos(np.clip(d @ d[24], -1, 1)))
    assert ang[25] == pytest.approx(1.0) and ang[31] == pytest.approx(1.0)
    w.set_digital_outputs(0)


def test_spots_in_the_gap_land_deeper() -> None:
    w = _WORLD
    mouth = np.array(w.group_truth(8).gap_centre_m)
    w.set_ptu(*_aim(w, mouth))
    hits = w.laser_hits(which="single")
    d = w.laser_beams(which="single")[1][0]
    assert d[2] < 0  # from above
    # The beam goes down into the slot: it lands on its floor or back wall, behind the front face.
    assert hits.surface[0] == SURF_SLOT and hits.points[0, 0] > CX + 0.005


def test_state_is_thread_safe_and_snapshots_are_consistent() -> None:
    w = _world()
    stop = threading.Event()

    def writer() -> None:
        k = 0
        while not stop.is_set():
            w.set_joints(np.full(6, float(k)))
            w.set_ptu(float(k), float(k))
            k += 1

    th = threading.Thread(target=writer)
    th.start()
    try:
        for _ in range(2000):
            s = w.snapshot()
            assert len(set(s.q)) == 1
    finally:
        stop.set()
        th.join(5)


def test_true_kinematics_differ_from_nominal_by_the_sigmas() -> None:
    w = _world(robot={"length_error_m": 0.001, "angle_error_deg": 0.05})
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.2])
    dp = np.linalg.norm(w.T_base_flange_true(q)[:3, 3] - w.T_base_flange_nominal(q)[:3, 3])
    assert 1e-4 < dp < 0.02
    w0 = _world(robot={"length_error_m": 0.0, "angle_error_deg": 0.0})
    assert np.allclose(w0.T_base_flange_true(q), w0.T_base_flange_nominal(q))


def test_truth_dict_is_json() -> None:
    import json

    d = json.loads(json.dumps(_WORLD.truth_dict()))
    assert len(d["group_truth"]) == 8 and d["group_truth"][0]["gap_height_m"] == pytest.approx(0.04 * 0.7)


@settings(max_examples=30, deadline=None)
@given(
    yaw=st.floats(-15.0, 15.0),
    ox=st.floats(-0.1, 0.1),
    oy=st.floats(-0.1, 0.1),
    u=st.floats(0.05, 0.55),
    z=st.floats(-0.6, 0.3),
    el=st.floats(-0.5, 0.5),
)
def test_ray_casts_are_invariant_under_the_stack_pose(
    yaw: float, ox: float, oy: float, u: float, z: float, el: float
) -> None:
    """A ray fixed to the stack frame hits the same stack point whatever the stack's yaw and offset."""
    ref = _WORLD
    w = _world(stack={"yaw_deg": yaw, "offset_m": [ox, oy]})
    # From beside the side face, aimed at it (side face: v = 0 in the stack frame).
    o_s = np.array([[u, -0.8, z + 0.756]])
    d_s = np.array([[0.0, math.cos(el), math.sin(el) * 0.3]])
    hw = w.raycast(w.from_stack(o_s), d_s @ w.R_world_stack.T)
    hr = ref.raycast(ref.from_stack(o_s), d_s @ ref.R_world_stack.T)
    assert hw.distance_m[0] == pytest.approx(hr.distance_m[0], abs=1e-9)
    assert w.to_stack(hw.points) == pytest.approx(ref.to_stack(hr.points), abs=1e-9, nan_ok=True)  # both miss


@pytest.mark.parametrize("yaw_deg", [0.0, 9.0, -15.0])
def test_layout_insertion_pose_puts_the_tip_on_the_target(yaw_deg: float) -> None:
    from cellctl.twin import layout

    w = _world(stack={"yaw_deg": yaw_deg})
    t = w.group_truth(8)
    tip = np.array(t.gap_centre_m)
    T = layout.flange_pose_for_tip(tip, math.radians(yaw_deg))
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert R[:, 2] == pytest.approx(t.insertion_dir) and R[:, 1] == pytest.approx([0, 0, 1])
    assert T[:3, :3] @ w.tool_juncture_flange + T[:3, 3] == pytest.approx(tip)
    assert w.scenario.cell.corner_m == layout.CORNER_XY_M and layout.DO_CUE0 == 3


@settings(max_examples=40, deadline=None)
@given(
    r=st.floats(0.004, 0.03),
    slope=st.floats(0.8, 3.5),
    above=st.floats(0.0002, 0.99),  # where the beam crosses the face, as a fraction of r above the ceiling
)
def test_the_slot_ceiling_edge_is_an_exact_arc(r: float, slope: float, above: float) -> None:
    """A beam descending onto the rounded edge over a slot's mouth enters the slot exactly when it passes under
    the arc (crossing the face less than r (1 + k - sqrt(1 + k^2)) above the ceiling), else it ends on the arc."""
    w = _world(stack={"edge_round_m": r})
    g = w.group_truth(w.top_group)
    mouth = np.array(g.gap_centre_m)
    ceiling = mouth[2] + g.gap_height_m / 2
    inward = np.array(g.insertion_dir)
    cross = mouth + np.array([0.0, 0.0, g.gap_height_m / 2 + above * r])  # on the face plane
    d = inward - np.array([0.0, 0.0, slope])
    d /= np.linalg.norm(d)
    hit = w.raycast_detailed((cross - 0.5 * d)[None], d[None])
    p = hit.points[0]
    depth, height = float((p - mouth) @ inward), float(p[2] - ceiling)
    if above * r < r * (1 + slope - math.sqrt(1 + slope * slope)) - 1e-6:
        assert hit.surface[0] == SURF_SLOT and height < -0.01  # on the slot's floor, under the ceiling
    elif above * r > r * (1 + slope - math.sqrt(1 + slope * slope)) + 1e-6:
        assert hit.surface[0] == SURF_FRONT
        # on the arc: r from its centre (r deep, r above the ceiling), between the face and the underside
        assert math.hypot(depth - r, height - r) == pytest.approx(r, abs=1e-7)
        assert -1e-9 <= depth <= r and -1e-9 <= height <= r
        n = hit.normals[0]
        assert float(n @ d) < 0  # it faces the beam


@settings(max_examples=40, deadline=None)
@given(
    r=st.floats(0.004, 0.03),
    slope=st.floats(0.8, 3.5),
    cross=st.floats(-0.98, 0.98),  # where the beam crosses the face plane: below the floor (fraction of r), or
    # above it (fraction of r times the slope: it reaches the floor's height less than r behind the face)
)
def test_the_slot_floor_front_edge_is_an_exact_arc(r: float, slope: float, cross: float) -> None:
    """A beam descending into the slot within r of the floor's front edge, or onto the lower group's face within
    r of its top, ends on the edge's arc: r from its centre (r behind the face, r below the floor)."""
    w = _world(stack={"edge_round_m": r, "lean_m": 0.0})
    g = w.group_truth(w.top_group)
    mouth = np.array(g.gap_centre_m)
    floor = mouth[2] - g.gap_height_m / 2
    inward = np.array(g.insertion_dir)
    c = cross * r * (slope if cross > 0 else 1.0)
    # The beam crosses the face plane inside the slot's mouth: higher up it lands on the upper group's face (a
    # random draw, r = 23 mm at slope 3, crossed 62 mm above the 40 mm slot's floor).
    assume(c < g.gap_height_m - 1e-4)
    on_face = mouth + np.array([0.0, 0.0, -g.gap_height_m / 2 + c])
    d = inward - np.array([0.0, 0.0, slope])
    d /= np.linalg.norm(d)
    hit = w.raycast_detailed((on_face - 0.5 * d)[None], d[None])
    p = hit.points[0]
    depth, height = float((p - mouth) @ inward), float(p[2] - floor)
    assert math.hypot(depth - r, height + r) == pytest.approx(r, abs=1e-7)
    assert -1e-9 <= depth <= r + 1e-9 and -r - 1e-9 <= height <= 1e-9
    assert float(hit.normals[0] @ d) < 0  # it faces the beam


@settings(max_examples=60, deadline=None)
@given(
    r=st.floats(0.004, 0.03),
    slope=st.floats(0.3, 3.0),  # the beam's lateral slope: along the face per depth
    cross=st.floats(0.0002, 0.99),  # where it crosses the face plane, as a fraction of r outside the slot's end
    right=st.booleans(),
    away=st.booleans(),  # travelling away from the material beside that end (toward the slot's other end)
)
def test_the_slot_end_edges_are_exact_arcs(r: float, slope: float, cross: float, right: bool, away: bool) -> None:
    """A beam crossing the face within r outside one of the slot's two vertical end edges: travelling toward the
    slot's other end it enters the slot exactly when it passes beside the arc (crossing less than
    r (1 + k - sqrt(1 + k^2)) outside the end), else it ends on the arc; travelling toward the material it ends on
    the arc. A beam entering the mouth that meets an end wall within r of the face ends on the arc too."""
    w = _world(stack={"edge_round_m": r})
    g = w.group_truth(w.top_group)
    mouth = np.array(g.gap_centre_m)
    inward = np.array(g.insertion_dir)
    along = w.R_world_stack[:, 1]
    side = 1.0 if right else -1.0  # the material beside this end is on this side of it (along v)
    end = mouth + side * (g.gap_width_m / 2) * along
    lateral = -side if away else side
    d = inward + lateral * slope * along - np.array([0.0, 0.0, 0.05])  # a little down: stays in the slot's band
    d /= np.linalg.norm(d)

    def on_arc(p: np.ndarray) -> None:
        depth, out = float((p - end) @ inward), float(side * ((p - end) @ along))
        assert math.hypot(depth - r, out - r) == pytest.approx(r, abs=1e-7)
        assert -1e-9 <= depth <= r + 1e-9 and -1e-9 <= out <= r + 1e-9

    start = end + side * cross * r * along  # on the face plane
    hit = w.raycast_detailed((start - 0.5 * d)[None], d[None])
    p = hit.points[0]
    rise = r * (1 + slope - math.sqrt(1 + slope * slope))
    if away and cross * r < rise - 1e-6:
        assert hit.surface[0] == SURF_SLOT and float((p - end) @ inward) > r  # on into the slot
    elif not away or cross * r > rise + 1e-6:
        assert hit.surface[0] == SURF_FRONT
        on_arc(p)
        assert float(hit.normals[0] @ d) < 0  # it faces the beam
    if not away:
        # entering the mouth just inside this end, toward its wall: where it meets the wall's plane less than r
        # behind the face, it is on the arc instead
        depth_at_wall = cross * r
        start = end - side * depth_at_wall * slope * along
        hit = w.raycast_detailed((start - 0.5 * d)[None], d[None])
        assert hit.surface[0] == SURF_SLOT
        on_arc(hit.points[0])
        assert float(hit.normals[0] @ d) < 0
