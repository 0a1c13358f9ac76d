"""Corner and gap on point sets with known geometry: the twin's exact ray casts plus noise."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from saved_spots import load_saved

from cellctl.faults import CornerFitFailed, GapNotFound, GapNotVerified, GapTooSmall
from cellctl.twin.scenario import parse_scenario
from cellctl.twin.world import World
from cellctl.vision.scan import PtuMount, beam_origin, plan_scan
from cellctl.vision.stack import (
    EDGE_PRIOR_FITS,
    EDGE_RADIUS_VARIATION,
    FRAME_SIGMA_FACTOR,
    MIN_FRAME_SIGMA_M,
    SLOPE_SIGMA_FACTOR,
    Corner,
    Gap,
    Recipe,
    _boundary,
    _finger_path,
    _floor_height,
    corner_profile_distance,
    edge_radius_prior,
    end_boundary_offsets,
    finger_offset,
    fit_corner,
    fit_edge_profile,
    frame_uncertainty,
    gap_frame,
    locate_gap,
    refit_or_keep,
    under_edge_rise,
)


def _scan_points(world: World, noise_m: float, seed: int, gap_columns: int = 3) -> tuple[np.ndarray, np.ndarray]:
    gt = world.group_truth(world.top_group)
    st_ = world.scenario.stack
    plan = plan_scan(np.array(gt.corner_m), math.radians(st_.yaw_deg), Recipe(), PtuMount(), gap_columns=gap_columns)
    world.set_digital_outputs(1 << 1)
    P, O = [], []
    for shot in plan.shots:
        world.set_ptu(shot.pan_rad, shot.tilt_rad)
        hits = world.laser_hits()
        ok = np.isfinite(hits.distance_m)
        P.append(hits.points[ok])
        O.append(np.repeat(beam_origin(shot.pan_rad, shot.tilt_rad)[None], int(ok.sum()), axis=0))
    rng = np.random.default_rng(seed)
    P_ = np.concatenate(P)
    return P_ + rng.normal(0, noise_m, P_.shape), np.concatenate(O)


def _box_corner(rng: np.random.Generator, n: int, R: np.ndarray, c: np.ndarray, noise: float) -> np.ndarray:
    """Spots on three faces of a box corner at c with axes R (columns: into-stack u, along-front v, up w)."""
    a = rng.uniform(0.02, 0.15, (n, 2))
    front = np.c_[np.zeros(n), a[:, 0], -a[:, 1]]
    side = np.c_[a[:, 0], np.zeros(n), -a[:, 1]]
    top = np.c_[a[:, 0], a[:, 1], np.zeros(n)]
    pts = np.concatenate([front, side, top]) @ R.T + c
    return pts + rng.normal(0, noise, pts.shape)


@settings(max_examples=15, deadline=None)
@given(yaw=st.floats(-0.25, 0.25), x=st.floats(0.5, 0.8), y=st.floats(-0.4, -0.2), z=st.floats(-0.4, 0.4))
def test_corner_of_a_box_under_rigid_motion(yaw: float, x: float, y: float, z: float) -> None:
    rng = np.random.default_rng(0)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]])
    c = np.array([x, y, z])
    corner = fit_corner(_box_corner(rng, 40, R, c, 0.0005), yaw_rad=yaw)
    assert np.linalg.norm(corner.point - c) < 1.5e-3
    assert corner.perpendicularity_deg < 1.0
    np.testing.assert_allclose(corner.normals[0], -R[:, 0], atol=0.02)
    np.testing.assert_allclose(corner.normals[2], [0, 0, 1], atol=0.02)
    np.testing.assert_allclose(corner.edges[0], R[:, 1], atol=0.02)


def test_non_perpendicular_faces_are_rejected() -> None:
    rng = np.random.default_rng(1)
    pts = _box_corner(rng, 40, np.eye(3), np.array([0.6, -0.3, 0.3]), 0.0003)
    # Shear the side face by 10 degrees about the vertical edge.
    side = slice(40, 80)
    q = pts[side] - [0.6, -0.3, 0.3]
    q[:, 1] += q[:, 0] * math.tan(math.radians(10))
    pts[side] = q + np.array([0.6, -0.3, 0.3])
    with pytest.raises(CornerFitFailed, match="perpendicular"):
        fit_corner(pts)


def test_too_few_points_and_bad_input() -> None:
    with pytest.raises(CornerFitFailed):
        fit_corner(np.zeros((5, 3)))
    with pytest.raises(ValueError):
        fit_corner(np.zeros((30, 2)))
    with pytest.raises(ValueError):
        fit_corner(np.full((30, 3), np.nan))


def test_a_failed_refit_keeps_the_corner_from_before_only_when_there_is_one() -> None:
    rng = np.random.default_rng(2)
    c = np.array([0.6, -0.3, 0.3])
    before = fit_corner(_box_corner(rng, 40, np.eye(3), c, 0.0005))
    # A refit that passes is the new corner, not the one from before.
    moved = c + np.array([0.002, 0.0, 0.0])
    again, err = refit_or_keep(_box_corner(rng, 40, np.eye(3), moved, 0.0005), before)
    assert err is None and again is not before and np.linalg.norm(again.point - moved) < 1.5e-3
    # Spots of the front face alone (what a slot-only rescan shoots) cannot give a corner.
    front_only = np.c_[np.full(200, c[0]), rng.uniform(-0.3, 0.0, 200), rng.uniform(0.1, 0.3, 200)]
    kept, err = refit_or_keep(front_only, before)
    assert kept is before and isinstance(err, CornerFitFailed)
    with pytest.raises(CornerFitFailed):
        refit_or_keep(front_only, None)


@pytest.mark.parametrize("seed", [0, 1, 3, 4])
def test_corner_and_gap_on_twin_geometry(seed: int) -> None:
    world = World(parse_scenario({"scenario": {"seed": seed}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, seed)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m) + 0.01, max_depth_m=0.11)
    # The faces are bumpy (2 mm) and the truth is the sharp box: the corner is good to a few mm.
    assert np.linalg.norm(corner.point - np.array(gt.corner_m)) < 3e-3
    gap = locate_gap(P, corner, Recipe(), beam_origins=O)
    assert gap.verified
    assert np.linalg.norm(gap.centre - np.array(gt.gap_centre_m)) < 2e-3
    assert abs(gap.height_m - gt.gap_height_m) < 3e-3
    assert gap.insertion_dir @ np.array(gt.insertion_dir) > math.cos(math.radians(2))


def _crunched_bottom() -> tuple:
    """The bottom group of a 3-group stack crunched by half (a 20 mm slot), its scan's spots and corner."""
    world = World(parse_scenario({"scenario": {"seed": 2, "groups": 3}, "stack": {"crunch": 0.5}}))
    while world.top_group != 1:
        world.remove_top_group()
    gt = world.group_truth(1)
    # The lowest group is the farthest from the PTU: a denser plan along the slot.
    P, O = _scan_points(world, 0.0002, 2, gap_columns=6)
    return gt, P, O, fit_corner(P, weights_toward=np.array(gt.corner_m))


def test_crunched_bottom_gap() -> None:
    gt, P, O, corner = _crunched_bottom()
    assert gt.gap_height_m == pytest.approx(0.02)
    # The 20 mm slot's edges are rounded (10 mm): the beams that went in reach 8 mm over its ceiling, and the
    # radius is only known to a mm or two from the floor's front edge; the geometry, not the go/no-go, is tested.
    gap = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=-1.0)
    assert abs(gap.height_m - gt.gap_height_m) < 3e-3
    assert gap.checks["edge_radius_m"] == pytest.approx(0.01, abs=3e-3)
    assert gap.height_m - 2 * gap.uncertainty_m < gt.gap_height_m  # the claimed band fits in the true slot


@settings(max_examples=300, deadline=None)
@given(
    half=st.floats(0.0, 0.03),
    u_top=st.floats(0.0, 0.012),
    u_bottom=st.floats(0.0, 0.012),
    need=st.floats(0.0, 0.008),
)
def test_finger_offset_moves_the_least_and_never_loses_clearance(
    half: float, u_top: float, u_bottom: float, need: float
) -> None:
    shift, clearance = finger_offset(half, u_top, u_bottom, need)
    above, below = half - u_top, half - u_bottom
    # What it claims is what the finger at the moved centre is sure of on both sides.
    assert clearance == pytest.approx(min(above - shift, below + shift), abs=1e-12)
    assert clearance >= min(above, below) - 1e-12  # never worse than the middle
    assert abs(shift) <= 0.5 * abs(above - below) + 1e-12  # never past the middle of the sure interval
    if min(above, below) >= need:
        assert shift == 0.0  # enough in the middle: the middle, the best guess of the slot's centre
    elif clearance < need - 1e-12:
        assert clearance == pytest.approx(0.5 * (above + below), abs=1e-12)  # all it can: the sure middle
    else:
        assert clearance == pytest.approx(need, abs=1e-12)  # enough, with the least move
    if shift != 0.0:
        assert (shift > 0) == (u_top < u_bottom)  # toward the better-bounded edge


def test_a_crunched_slot_moves_the_finger_toward_its_better_known_floor() -> None:
    # A 20 mm slot with 10 mm rounded edges: the floor is known to a few mm, the top (under the rounded ceiling
    # edge) less well. Asked for more clearance than the middle gives, the finger moves down toward the floor
    # by as little as gives it, and the claim still holds against the truth on both sides.
    gt, P, O, corner = _crunched_bottom()
    free = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=-1.0)
    u_top, u_bot = free.checks["u_top_m"], free.checks["u_bottom_m"]
    assert u_top > u_bot + 1e-3 and free.checks["centre_shift_m"] == 0.0
    need = free.clearance_m + 0.25 * (u_top - u_bot)  # more than the middle gives, less than the sure middle
    gap = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=need)
    shift = gap.checks["centre_shift_m"]
    assert shift == pytest.approx(-0.25 * (u_top - u_bot))
    assert gap.clearance_m == pytest.approx(need)
    moved = gap.centre - free.centre  # along the slot's height axis (the top normal, within the corner's degree)
    assert np.linalg.norm(moved) == pytest.approx(abs(shift), abs=1e-9)
    assert moved @ gap_frame(corner)[1] == pytest.approx(shift, rel=1e-3)
    # The finger at the moved centre against the true slot: each side at least the claim.
    t_f = 0.012
    z_top, z_bot = gt.gap_centre_m[2] + gt.gap_height_m / 2, gt.gap_centre_m[2] - gt.gap_height_m / 2
    assert z_top - (gap.centre[2] + t_f / 2) >= gap.clearance_m
    assert (gap.centre[2] - t_f / 2) - z_bot >= gap.clearance_m
    with pytest.raises(GapTooSmall):  # beyond the sure middle: refused
        locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=free.clearance_m + 0.6 * (u_top - u_bot))
    with pytest.raises(GapTooSmall):  # the daemon's earlier attempts keep the middle: refused, rescanned
        locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=need, offset_finger=False)


def test_missing_gap_spots_are_not_a_gap() -> None:
    world = World(parse_scenario({"scenario": {"seed": 1}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, 1)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m))
    # Remove every spot behind the front face (as if the slot were closed): no gap may be reported.
    d = (P - corner.point) @ (-corner.normals[0])
    keep = d < 0.003
    with pytest.raises((GapNotFound, GapNotVerified)):
        locate_gap(P[keep], corner, Recipe(), beam_origins=O[keep])
    # Without beam origins the top cannot be bracketed: never verified.
    with pytest.raises(GapNotVerified):
        locate_gap(P, corner, Recipe())


def _recorded_layer5() -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The spots of the daemon's layer-5 scans (twin group 3, crunched 31.4 mm slot) from a recorded sim run.

    xyz in the nominal world frame (stored as int16 in 0.05 mm about `ref_m`), the PTU angles of each shot and
    each spot's shot (assigned by the nearest beam), the survey's corner and yaw, the twin's truth for the group.
    The first `first_scan` spots are the first scan; the rest the first rescan's (the daemon accumulates them).
    """
    path = Path(__file__).parent / "data" / "layer5_gap_spots.npz"
    z = dict(np.load(path))
    pts = z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"]
    origins = np.array([beam_origin(float(p), float(t), PtuMount()) for p, t in z["ptu_rad"]])[z["shot"]]
    return pts, origins, z


@pytest.mark.parametrize("scans", [1, 2])
def test_recorded_crunched_layer_is_verified_and_conservative(scans: int) -> None:
    # Regression: these spots failed with "top: 11 spots on the wrong side of the slot's top" (1 scan) and
    # "bottom: 8 spots on the wrong side of the slot's bottom edge" (2 scans): the floor's tail (spots 2.5-4 mm
    # from the floor height, location noise 1.4 mm on the lower layers) was counted as face above the slot and
    # as the lower group's face, and formed a false end wall 12-20 mm inside the right side.
    pts, origins, z = _recorded_layer5()
    n = int(z["first_scan"]) if scans == 1 else len(pts)
    pts, origins = pts[:n], origins[:n]
    corner = fit_corner(pts, weights_toward=z["survey_corner_m"], yaw_rad=float(z["survey_yaw_rad"]), max_depth_m=0.11)
    # (recorded before the twin rounded the slot's floor edge: no radius to fit, so the top's bound carries the
    # fit's margin; the verification and the bound are tested, not the go/no-go)
    gap = locate_gap(pts, corner, Recipe(), beam_origins=origins, finger_thickness_m=0.012, min_clearance_m=0.0)
    assert gap.verified
    assert gap.checks["top_misplaced"] <= 2 and gap.checks["bottom_misplaced"] <= 2
    true_h = float(z["truth_gap_height_m"])
    # The claimed band is conservative: the measured slot, shrunk by the uncertainty on both edges, fits in the
    # true one, and the finger with the claimed clearance fits in the true slot.
    assert gap.height_m - 2 * gap.uncertainty_m < true_h
    assert 0.012 + 2 * (gap.clearance_m + gap.uncertainty_m) == pytest.approx(gap.height_m)
    # Against the twin's truth (the nominal world differs from it by the CSM's few mm; the judge measured
    # 8.3 mm clearance on this layer in a sim run with this code): centre within 5 mm vertically, 6 mm along.
    err = gap.centre - z["truth_gap_centre_m"]
    assert abs(err[2]) < 5e-3 and abs(err[1]) < 6e-3
    assert abs(gap.height_m - true_h) < 4e-3
    # The slot's lateral sides: each resolved side within the lateral tolerance of the recipe's.
    for side, want in (("left", 0.10), ("right", 0.40)):
        if gap.checks[f"side_{side}_bracket_m"] <= 0.03:
            assert abs(gap.checks[f"side_{side}_s_m"] - want) < 0.01


def test_frame_uncertainty_moves_both_edges_and_can_refuse_the_gap() -> None:
    # The frame's uncertainty (the CSM's location error near the gap, common to every spot) adds to the floor's
    # bound one for one and to the top's in quadrature with its other terms (independent sources); when it eats
    # the clearance the gap is refused as too small, never reported found.
    world = World(parse_scenario({"scenario": {"seed": 0}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, 0)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m) + 0.01, max_depth_m=0.11)
    g0 = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=0.003)
    g1 = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=0.003, frame_uncertainty_m=0.002)
    assert g1.checks["u_bottom_m"] == pytest.approx(g0.checks["u_bottom_m"] + 0.002)
    reach = g0.checks["top_reach_m"]
    assert g1.checks["u_top_m"] == pytest.approx(np.hypot(g0.checks["u_top_m"] - reach, 0.002) + reach)
    for g in (g0, g1):
        assert g.uncertainty_m == pytest.approx(max(g.checks["u_top_m"], g.checks["u_bottom_m"]))
    assert g1.uncertainty_m > g0.uncertainty_m
    assert g1.clearance_m == pytest.approx(g0.clearance_m - (g1.uncertainty_m - g0.uncertainty_m))
    # Noise-free spots: the bound holds against the truth (the edges' errors are within the uncertainty).
    err_top = (g0.top_h_m - g0.bottom_h_m) - gt.gap_height_m
    assert abs(err_top) < 2 * g0.uncertainty_m
    with pytest.raises(GapTooSmall):
        locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=0.003, frame_uncertainty_m=0.012)


def test_a_depth_error_of_the_floor_spots_moves_the_top_by_the_beam_slope_and_the_bound_covers_it() -> None:
    # The floor spots (seen through the mouth) off in depth against the face that places the mouth's plane: the
    # crossing heights that bound the top move by the beams' slope times that error (2-3 mm per mm for a head
    # above the stack). The top's bound grows by SLOPE_SIGMA_FACTOR x location sigma x slope, and with the CSM's
    # sigma as large as the error it still holds.
    world = World(parse_scenario({"scenario": {"seed": 0}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, 0)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m) + 0.01, max_depth_m=0.11)
    _s, h, d = _slot_coords(P, corner)
    shift_m = 0.001
    inside = (d > 0.006) & (h < -0.12 + 0.045)  # floor and deep spots, not the face or its lip
    P2 = P + np.where(inside[:, None], shift_m * gap_frame(corner)[2], 0.0)  # 1 mm deeper
    g0 = locate_gap(P, corner, Recipe(), beam_origins=O, min_clearance_m=0.0)
    g1 = locate_gap(P2, corner, Recipe(), beam_origins=O, min_clearance_m=0.0)
    slope = g1.checks["beam_slope"]
    assert slope > 1.0
    # The boundary moves up by at most the slope times the error (by less where the face spots above pin it).
    moved = g1.checks["top_boundary_h_m"] - g0.checks["top_boundary_h_m"]
    assert -0.5e-3 < moved < slope * shift_m + 0.5e-3
    g2 = locate_gap(P2, corner, Recipe(), beam_origins=O, min_clearance_m=0.0, location_sigma_m=shift_m)
    assert g2.checks["u_slope_m"] == pytest.approx(SLOPE_SIGMA_FACTOR * shift_m * slope)
    assert g2.top_h_m - g2.checks["u_top_m"] < g0.top_h_m + 0.5e-3  # the bound reaches back to the unbiased top


def _slot_coords(P: np.ndarray, corner: Corner) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = (P - corner.point) @ gap_frame(corner).T
    return q[:, 0], q[:, 1], q[:, 2]


def test_a_slot_whose_ends_are_not_seen_is_verified_by_the_open_path_and_refused_when_it_is_blocked() -> None:
    world = World(parse_scenario({"scenario": {"seed": 1}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, 1)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m), max_depth_m=0.11)
    rec = Recipe()
    s, h, d = _slot_coords(P, corner)
    s0, s1 = rec.gap_offset_m, rec.gap_offset_m + rec.gap_width_m
    # No spots within 4 cm of either end (as on a crunched slot seen from far): the ends cannot be resolved.
    far_from_ends = (np.abs(s - s0) > 0.04) & (np.abs(s - s1) > 0.04)
    gap = locate_gap(P[far_from_ends], corner, rec, beam_origins=O[far_from_ends])
    assert gap.verified and gap.checks["sides_resolved"] == 0
    assert gap.checks["path_bins_empty"] == 0 and gap.checks["path_face_spots"] == 0
    assert abs(gap.centre @ gap_frame(corner)[0] - np.array(gt.gap_centre_m) @ gap_frame(corner)[0]) < 3e-3
    # The same scan with 5 cm of the mouth under the finger closed (a bag bulging into it): the beams that went
    # in there stop on the mouth's plane instead.
    mid = 0.5 * (s0 + s1)
    shut = far_from_ends & (np.abs(s - (mid + 0.05)) < 0.025) & (d > 0.004) & (h > -0.125) & (h < -0.06)
    R = gap_frame(corner)
    beam = P - O
    t = ((P - corner.point) @ R[2]) / (beam @ R[2])  # back along each beam to d = 0
    Q = np.where(shut[:, None], P - t[:, None] * beam, P)
    with pytest.raises(GapNotVerified, match="finger's path is not shown open"):
        locate_gap(Q[far_from_ends], corner, rec, beam_origins=O[far_from_ends])


@settings(max_examples=60, deadline=None)
@given(
    mid=st.floats(0.1, 0.5),
    width=st.floats(0.05, 0.3),
    margin=st.floats(0.0, 0.03),
    hole=st.floats(0.02, 0.98),
    face=st.booleans(),
)
def test_the_finger_path_is_open_only_with_beams_in_all_along_and_no_face_in_it(
    mid: float, width: float, margin: float, hole: float, face: bool
) -> None:
    half = width / 2 + margin
    s_in = np.linspace(mid - half - 0.01, mid + half + 0.01, 400)  # beams in every 1 mm
    assert _finger_path(s_in, np.array([mid - half - 0.02, mid + half + 0.02]), mid, width, margin) == (0, 0)
    # A 9 cm stretch without beams that went in always empties at least one 4 cm bin.
    at = mid - half + hole * 2 * half
    gap_in = s_in[np.abs(s_in - at) > 0.045]
    assert _finger_path(gap_in, np.array([]), mid, width, margin)[0] >= 1
    if face:
        assert _finger_path(s_in, np.array([at]), mid, width, margin)[1] == 1


def test_a_face_row_of_a_recessed_lower_group_is_not_taken_for_the_floor() -> None:
    # Spots of the pallet bench's scenario 14 (seed 2026; lean 4.9 mm, the lower group 13 mm behind the mouth):
    # the beams fly past the floor's edge onto the lower face, and one grid row there, 13 mm below the floor, was
    # as dense in height as the floor's narrow strip. Taken for the floor it made a self-consistent slot 12 mm
    # too low whose blade would have touched the floor (claimed 3.95 mm clearance, true -0.06 mm).
    z = np.load(Path(__file__).parent / "data" / "recessed_lower_group.npz")
    pts = z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"]
    origins = z["origins"].astype(float)
    corner = fit_corner(pts, weights_toward=z["rough"], yaw_rad=float(z["yaw"]), max_depth_m=0.11)
    sigma = float(z["frame_sigma_m"])
    gap = locate_gap(
        pts,
        corner,
        Recipe(gap_height_m=0.035229),
        beam_origins=origins,
        min_clearance_m=0.003,
        frame_uncertainty_m=2 * sigma,
        location_sigma_m=sigma,
    )
    assert abs(gap.bottom_h_m + 0.12) < 4e-3
    true_c, half = z["gap_centre_nominal"], float(z["gap_height"]) / 2
    c = float(gap.centre[2])
    true_clearance = min(true_c[2] + half - (c + 0.006), (c - 0.006) - (true_c[2] - half))
    assert gap.clearance_m <= true_clearance


def _saved_gap(name: str, **params: object) -> tuple[np.lib.npyio.NpzFile, Corner, Gap]:
    """Saved spots (tests/vision/data/NAME.npz, from `bench/vision_accuracy.py --dump`) through the corner and gap
    fits as the bench calls them (the frame term at 2 location sigmas, as when they were saved; `params` override
    `locate_gap`'s keywords)."""
    saved = load_saved(name)
    z, pts, recipe, corner = saved.z, saved.points, saved.recipe, saved.corner()
    sigma = float(z["frame_sigma_m"])
    gap = locate_gap(
        pts,
        corner,
        recipe,
        beam_origins=saved.origins,
        finger_thickness_m=float(z["finger"]),
        finger_width_m=float(z["finger_width"]),
        min_clearance_m=0.003,
        **{"frame_uncertainty_m": 2 * sigma, "location_sigma_m": sigma, **params},  # type: ignore[arg-type]
    )
    return z, corner, gap


def _true_clearance(z: np.lib.npyio.NpzFile, gap: Gap) -> float:
    true_c, half, f = z["gap_centre_nominal"], float(z["gap_height"]) / 2, float(z["finger"]) / 2
    c = float(gap.centre[2])
    return min(true_c[2] + half - (c + f), (c - f) - (true_c[2] - half))


def test_an_edge_fit_collapsed_by_arc_spots_gives_way_to_the_pallets_radius() -> None:
    # Saved spots of a whole 8-group pallet's group 7 (random scenario, edge radius 7.6 mm; bench/vision_accuracy.py
    # --dump, bench/gap_offline.py): spots on the lower group's arc came out up to 3 mm back along their beams, the
    # edge fit gave 0 mm (the true spots give 6.5), the top rose by no under-edge rise at all and the claimed
    # clearance exceeded the true one by 4.4 mm. The pallet's earlier groups had fitted 6.5-10 mm.
    saved = np.load(Path(__file__).parent / "data" / "edge_fit_collapsed_by_arc_spots.npz")
    frame = {"frame_uncertainty_m": frame_uncertainty(float(saved["frame_sigma_m"]))}  # as bench/gap_offline.py
    fits = [float(v) for v in saved["edge_fits_before_m"]]
    z, _c, alone = _saved_gap("edge_fit_collapsed_by_arc_spots", **frame)
    assert alone.checks["edge_radius_fit_m"] < 0.002 and "edge_radius_from_prior" not in alone.checks
    assert alone.clearance_m > _true_clearance(z, alone) + 0.003  # the failure this fixture holds
    assert len(fits) >= EDGE_PRIOR_FITS
    z, _c, gap = _saved_gap("edge_fit_collapsed_by_arc_spots", edge_radius_fits_m=fits, **frame)
    assert gap.checks["edge_radius_from_prior"] == 1.0
    assert gap.checks["edge_radius_m"] == pytest.approx(float(np.median(fits)))
    assert gap.checks["edge_radius_fit_m"] == alone.checks["edge_radius_fit_m"]  # kept for the next attempts
    assert gap.top_h_m < alone.top_h_m - 0.003  # the top came down by the rise
    assert gap.clearance_m <= _true_clearance(z, gap)
    # Fewer fits than EDGE_PRIOR_FITS: their median stands in for a collapsed fit only (this one)...
    _z, _c, early = _saved_gap("edge_fit_collapsed_by_arc_spots", edge_radius_fits_m=fits[:2], **frame)
    assert early.checks["edge_radius_from_prior"] == 1.0 and early.clearance_m <= _true_clearance(z, early)
    # ... and a fit whose upper end reaches the band below the pallet's radius is taken as it is.
    upper = alone.checks["edge_radius_fit_m"] + alone.checks["edge_radius_spread_m"] + 0.001
    near = upper / (1.0 - EDGE_RADIUS_VARIATION) - 1e-6
    _z, _c, same = _saved_gap("edge_fit_collapsed_by_arc_spots", edge_radius_fits_m=[near, near], **frame)
    assert "edge_radius_from_prior" not in same.checks
    assert same.top_h_m == alone.top_h_m and same.clearance_m == alone.clearance_m
    for bad in (float("nan"), -0.001):
        with pytest.raises(ValueError, match="edge_radius_fits_m"):
            _saved_gap("edge_fit_collapsed_by_arc_spots", edge_radius_fits_m=[0.009, bad])


@given(fits=st.lists(st.floats(0.0, 0.03), min_size=2, max_size=16), bad=st.floats(0.0, 0.03))
def test_the_pallets_edge_radius_is_the_median_of_its_fits_and_one_collapse_barely_moves_it(
    fits: list[float], bad: float
) -> None:
    prior = edge_radius_prior(fits)
    assert prior is not None and min(fits) <= prior <= max(fits)
    # one more fit, however wrong, moves the median at most to a neighbouring fit
    moved = edge_radius_prior([*fits, bad])
    srt, n = sorted(fits), len(fits)
    assert moved is not None and srt[n // 2 - 1] - 1e-12 <= moved <= srt[n // 2 + n % 2] + 1e-12


def test_floor_spots_just_behind_the_mouth_do_not_block_the_blades_path() -> None:
    # Saved spots of the pallet bench's scenario 5 (seed 2026), top layer (bench/vision_accuracy.py --dump): neither
    # slot end resolved, so way 2 is the open mouth across the blade's span. Floor spots less than the face
    # tolerance behind the mouth, whose beams crossed it 10-14 mm above the floor, counted as face spots in the
    # path and refused the gap; they are on the floor, not on a face.
    z, _corner, gap = _saved_gap("floor_spots_behind_the_mouth")
    assert gap.checks["sides_resolved"] == 0 and gap.checks["path_face_spots"] == 0
    true_c, half, f = z["gap_centre_nominal"], float(z["gap_height"]) / 2, float(z["finger"]) / 2
    c = float(gap.centre[2])
    assert gap.clearance_m <= min(true_c[2] + half - (c + f), (c - f) - (true_c[2] - half))


def test_shallow_beams_leave_the_floor_unverified() -> None:
    # The floor is the highest dense height behind the mouth only for beams steep enough not to reach under the
    # upper group; the same spots seen by beams from a head 2 m out and 0.5 m up (slope 0.22 in the gap frame)
    # are not a gap.
    z = np.load(Path(__file__).parent / "data" / "recessed_lower_group.npz")
    pts = z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"]
    corner = fit_corner(pts, weights_toward=z["rough"], yaw_rad=float(z["yaw"]), max_depth_m=0.11)
    into = -corner.normals[0] / np.linalg.norm(corner.normals[0])
    origins = pts - 2.0 * into + np.array([0.0, 0.0, 0.5])
    with pytest.raises(GapNotVerified, match=r"beams descend at slope 0\.2\d into the slot"):
        locate_gap(pts, corner, Recipe(gap_height_m=0.035229), beam_origins=origins, min_clearance_m=0.003)


def test_a_face_row_denser_than_the_floor_strip_is_not_taken_for_the_floor() -> None:
    # The daemon's recorded locate_gap inputs on the pallet bench's scenario 14 (seed 2026, top layer; lean 4.9 mm,
    # edge rounding 13.8 mm): the lower group stands ~10 mm recessed, a face row 11.5 mm below the floor's strip
    # held more spots than the strip, and the old rule (the dense height nearest the recipe's floor) took the
    # row for the floor: claimed clearance 3.4 mm, the blade went in 11 mm low with 0.5 mm to spare.
    from cellctl.recording.checks import corner_from

    z = np.load(Path(__file__).parent / "data" / "recessed_face_row_denser.npz")
    pts = z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"]
    origins = z["origins"][z["origin_index"]]
    corner = corner_from(json.loads(str(z["corner_json"])))
    params = json.loads(str(z["params_json"]))
    try:
        recipe = Recipe(gap_height_m=float(z["recipe_gap_height_m"]))
        gap = locate_gap(pts, corner, recipe, beam_origins=origins, **params)
        summary = gap.summary()
    except (GapNotVerified, GapTooSmall) as exc:  # a refusal is fine; the gap it refused must not be the row's
        summary = exc.context["gap"]
    centre = np.array(summary["centre_m"])
    floor_h = summary["checks"]["bottom_floor_h_m"]
    true_c, half = z["true_gap_centre_m"], float(z["true_gap_height_m"]) / 2
    true_floor_h = true_c[2] - half - corner.point[2]
    assert abs(floor_h - true_floor_h) < 5e-3  # the strip (the row is 8.7 mm below the true floor)
    true_clearance = min(true_c[2] + half - (centre[2] + 0.006), (centre[2] - 0.006) - (true_c[2] - half))
    assert summary["clearance_mm"] * 1e-3 <= true_clearance


@settings(max_examples=80, deadline=None)
@given(
    floor=st.floats(-0.13, -0.11),
    below=st.floats(0.008, 0.03),
    n_floor=st.integers(8, 30),
    row_density=st.floats(0.0, 2.5),
    sigma=st.floats(2e-4, 1.2e-3),
    seed=st.integers(0, 2**16),
)
@example(floor=-0.12, below=0.0115, n_floor=12, row_density=2.0, sigma=4e-4, seed=14)  # the pallet bench's case
def test_the_floor_is_the_highest_dense_height(
    floor: float, below: float, n_floor: int, row_density: float, sigma: float, seed: int
) -> None:
    # Behind the mouth the beams end on the lower group: its top (the floor) and, recessed, its face below it,
    # where a grid row can be denser in height than the floor's strip; above the floor only scatter.
    rng = np.random.default_rng(seed)
    floor_h = floor + rng.normal(0, sigma, n_floor)
    row_h = floor - below + rng.normal(0, 4e-4, round(row_density * n_floor))
    scatter = floor + rng.uniform(0.008, 0.03, int(0.2 * n_floor))  # a fifth of the floor's count
    h = _floor_height(np.concatenate([floor_h, row_h, scatter]), 0.005)
    assert abs(h - floor) < max(2e-3, 2.5 * sigma / math.sqrt(n_floor) + 1e-3)


def test_a_dense_cluster_above_the_floor_is_taken_for_it() -> None:
    # The safe side of the rule: a cluster above the true floor (taken for it) shrinks the slot that is claimed.
    rng = np.random.default_rng(3)
    h = _floor_height(np.concatenate([-0.12 + rng.normal(0, 4e-4, 20), -0.11 + rng.normal(0, 4e-4, 8)]), 0.005)
    assert abs(h + 0.11) < 1e-3


@given(r=st.floats(0.0, 0.05), k=st.floats(0.0, 10.0), dk=st.floats(0.0, 2.0), dr=st.floats(0.0, 0.01))
def test_the_rise_under_a_rounded_ceiling_edge_grows_with_radius_and_slope_and_stays_below_the_radius(
    r: float, k: float, dk: float, dr: float
) -> None:
    rise = under_edge_rise(r, k)
    assert 0.0 <= rise <= r + 1e-15
    assert under_edge_rise(r + dr, k) >= rise - 1e-15 and under_edge_rise(r, k + dk) >= rise - 1e-15
    # the tangent from the beam's side: a line of slope k this high over the ceiling touches the arc
    if r > 1e-4:
        h0 = rise
        assert abs(abs(k * r + r - h0) / math.sqrt(1 + k * k) - r) < 1e-9


@given(r=st.floats(0.002, 0.03), theta=st.floats(math.pi / 2, math.pi), depth=st.floats(0.0, 0.05))
def test_the_corner_profile_is_zero_on_the_face_the_arc_and_the_top(r: float, theta: float, depth: float) -> None:
    on_arc = corner_profile_distance(np.array([r + r * math.cos(theta)]), np.array([-r + r * math.sin(theta)]), r)
    on_top = corner_profile_distance(np.array([r + depth]), np.array([0.0]), r)
    on_face = corner_profile_distance(np.array([0.0]), np.array([-r - depth]), r)
    assert max(on_arc[0], on_top[0], on_face[0]) < 1e-12
    # a point above the top at depth r + x is its height away; a point in front of the face is its distance
    assert corner_profile_distance(np.array([r + depth]), np.array([0.003]), r)[0] == pytest.approx(0.003)
    assert corner_profile_distance(np.array([-0.002]), np.array([-r - depth]), r)[0] == pytest.approx(0.002)


@settings(max_examples=25, deadline=None)
@given(
    r=st.floats(0.004, 0.03),
    dy=st.floats(-0.004, 0.004),
    flat_m=st.floats(0.002, 0.05),
    seed=st.integers(0, 10_000),
)
def test_the_edge_radius_and_the_top_are_found_from_noisy_spots_on_the_face_the_arc_and_the_top(
    r: float, dy: float, flat_m: float, seed: int
) -> None:
    # The top stands dy above the first guess (a floor measured from spots that partly lie on the arc), and its
    # flat part may be seen over only a few mm (a crunched slot): radius and top come out together.
    rng = np.random.default_rng(seed)
    th = rng.uniform(math.pi / 2, math.pi, 50)
    x = np.concatenate([r + r * np.cos(th), rng.uniform(r, r + flat_m, 40), np.zeros(20)])
    y = np.concatenate([-r + r * np.sin(th), np.zeros(40), -r - rng.uniform(0, 0.01, 20)]) + dy
    x, y = x + rng.normal(0, 4e-4, x.size), y + rng.normal(0, 4e-4, y.size)
    # spots of other surfaces (the upper group's lip, stray) do not pull it
    x, y = np.concatenate([x, rng.uniform(0, 0.03, 8)]), np.concatenate([y, rng.uniform(0.007, 0.03, 8)])
    got_r, got_dy, r_spread, dy_spread = fit_edge_profile(x, y, 0.035, 0.005)
    assert abs(got_r - r) < 1.5e-3 + 0.1 * r
    assert abs(got_dy - dy) < 1e-3
    assert 0.0 <= r_spread < 0.01 and 0.0 <= dy_spread < 0.003
    assert fit_edge_profile(np.array([]), np.array([]), 0.03, 0.005) == (0.0, 0.0, 0.03, 0.005)


def _stray_wall_scan(seed: int, stray_s_m: float) -> tuple[np.ndarray, np.ndarray, Corner, np.ndarray]:
    """The twin's scan with one spot left on the slot's right end wall and two face spots put `stray_s_m` from
    the recipe's right end, 5-6 mm behind the face (a rounded edge, a bump), on the beams of that wall's shot:
    the default scenario's seed 7 group 7 (the truth's gap centre is returned)."""
    world = World(parse_scenario({"scenario": {"seed": seed}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, seed)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m) + 0.01, max_depth_m=0.11)
    rec = Recipe()
    s1 = rec.gap_offset_m + rec.gap_width_m
    s, h, d = _slot_coords(P, corner)
    wall = (np.abs(s - s1) < 0.03) & (d > 0.004) & (d < rec.gap_depth_m) & (h > -0.117) & (h < -0.083)
    assert wall.sum() >= 3  # the beams travel toward the right end: its wall places that side
    keep = ~wall
    keep[np.flatnonzero(wall)[0]] = True
    o = O[np.flatnonzero(wall)[0]]
    R = gap_frame(corner)
    X = corner.point + np.array([[s1 + stray_s_m, -0.097, 0.0054], [s1 + stray_s_m + 0.001, -0.113, 0.0061]]) @ R
    return np.concatenate([P[keep], X]), np.concatenate([O[keep], [o, o]]), corner, np.array(gt.gap_centre_m)


@pytest.mark.parametrize("seed", [0, 1])
def test_two_face_spots_past_the_slot_end_do_not_place_that_side(seed: int) -> None:
    # Two face spots 22 mm past the right end and 5-6 mm behind the face, beside one spot on the end wall: the
    # wall's densest cluster was the two face spots, a side 22 mm off with a 0.75 mm sigma, and the lateral centre
    # followed it by 16-18 mm. Two spots are not a wall; the side is still measured for the blade's room.
    P, O, corner, true_centre = _stray_wall_scan(seed, 0.022)
    gap = locate_gap(P, corner, Recipe(), beam_origins=O)
    assert gap.verified
    assert abs((gap.centre - true_centre) @ gap_frame(corner)[0]) < 3e-3
    assert gap.checks["side_right_used"] == 0.0
    assert gap.checks["side_right_raw_offset_m"] == pytest.approx(0.022, abs=2e-3)


def test_a_side_left_out_of_the_centre_still_bounds_the_blade() -> None:
    # The same two spots 20 mm inside the right end: not a wall for the centre, but the blade must clear what they
    # would put there by the margin (here 30 mm: the blade's end is 50 mm from the recipe's end, 30 from them).
    P, O, corner, _ = _stray_wall_scan(0, -0.020)
    gap = locate_gap(P, corner, Recipe(), beam_origins=O, lateral_margin_m=0.02)
    assert gap.checks["side_right_used"] == 0.0
    with pytest.raises(GapNotVerified, match=r"right side at 38\d\.\d mm"):
        locate_gap(P, corner, Recipe(), beam_origins=O, lateral_margin_m=0.03)


@pytest.mark.parametrize(
    "name",
    [
        # the default scenario seed 7 group 7 (old twin, /tmp/sp7/dump_b14): two face spots 15 mm past the right
        # end wall made it (0.75 mm sigma): centre 18.6 mm off
        "stray_wall_spots",
        # pallet bench scenario 16 top layer (old twin): face spots beside the slot at the floor's height, pushed
        # 5 mm in by the rounded edges below them, counted as beams that went in: left side 30 mm out, centre
        # 23 mm off
        "groove_spots_beside_the_slot",
        # pallet bench scenario 3 layer 2 (old twin): a floor spot 3.8 mm behind the mouth counted as a face spot:
        # left side 21 mm in, centre 18 mm off
        "floor_spot_taken_for_the_face",
    ],
)
def test_one_sides_stray_spots_do_not_move_the_lateral_centre(name: str) -> None:
    # Saved spots (bench/vision_accuracy.py --dump) where one side's boundary or wall was resolved far off with a
    # narrow bracket and pulled the centre.
    z, corner, gap = _saved_gap(name)
    true_c, half, f = z["gap_centre_nominal"], float(z["gap_height"]) / 2, float(z["finger"]) / 2
    assert abs((gap.centre - true_c) @ gap_frame(corner)[0]) < 4e-3
    c = float(gap.centre[2])
    assert gap.clearance_m <= min(true_c[2] + half - (c + f), (c - f) - (true_c[2] - half))


@given(
    c_side=st.floats(-0.1, 0.1),
    c_corner=st.floats(-0.1, 0.1),
    s_side=st.floats(1e-5, 0.02),
    s_corner=st.floats(1e-5, 0.02),
    grow=st.floats(1.0, 10.0),
)
def test_a_side_agrees_within_four_sigmas_of_the_difference(
    c_side: float, c_corner: float, s_side: float, s_corner: float, grow: float
) -> None:
    from cellctl.vision.stack import _side_agrees

    agree = _side_agrees(c_side, s_side, c_corner, s_corner)
    assert agree == (abs(c_side - c_corner) <= 4.0 * math.hypot(s_side, s_corner))
    assert agree == _side_agrees(c_corner, s_corner, c_side, s_side)  # symmetric
    assert _side_agrees(c_side, s_side, c_side, s_corner)  # the same centre always agrees
    if agree:  # a less certain side (or corner) agrees with whatever a more certain one agreed with
        assert _side_agrees(c_side, s_side * grow, c_corner, s_corner)
        assert _side_agrees(c_side, s_side, c_corner, s_corner * grow)
    assert not _side_agrees(float("nan"), s_side, c_corner, s_corner)


@given(sigma=st.floats(0.0, 0.01), more=st.floats(0.0, 0.01))
def test_the_frame_uncertainty_grows_with_the_location_sigma_and_has_a_floor(sigma: float, more: float) -> None:
    u = frame_uncertainty(sigma)
    assert u >= FRAME_SIGMA_FACTOR * MIN_FRAME_SIGMA_M > 0
    assert frame_uncertainty(sigma + more) >= u
    if sigma >= MIN_FRAME_SIGMA_M:
        assert u == pytest.approx(FRAME_SIGMA_FACTOR * sigma)


def _march_end(r: float, k: float, tol: float, y_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 2D ray march of beams crossing the face at y_c (along the face from a rounded slot end, the material at
    y < 0) travelling away from the end at slope k: each beam's depth where it meets the material (inf: none)."""
    x = np.linspace(0.0, r, 4001)
    arc = -r + np.sqrt(np.maximum(r * r - (r - x) ** 2, 0.0))
    inside = y_c[:, None] + k * x[None, :] <= arc[None, :]
    first = np.where(inside.any(axis=1), x[np.argmax(inside, axis=1)], np.inf)
    return np.where(y_c <= -r, 0.0, first), first


@settings(max_examples=30, deadline=None)
@given(r=st.floats(0.003, 0.03), k=st.floats(0.3, 3.0))
def test_the_rounded_slot_ends_boundaries_lie_where_a_ray_march_puts_them(r: float, k: float) -> None:
    # Face spots: hits less than the face tolerance deep; the cut sets' beams in: no hit (on into the slot), the
    # uncut sets' also the deeper hits on the arc. Beams every 0.05 mm: each boundary within a beam of its offset.
    tol = 0.004
    y_c = np.arange(-0.06, 0.02, 5e-5)
    depth, _ = _march_end(r, k, tol, y_c)
    face, went, deep = y_c[depth < tol], y_c[~np.isfinite(depth)], y_c[np.isfinite(depth) & (depth >= tol)]
    out_cut, out_raw = end_boundary_offsets(r, k, tol)
    cut, _, bad_cut = _boundary(face, went)
    raw, _, bad_raw = _boundary(face, np.concatenate([went, deep]))
    assert bad_cut == 0 and bad_raw == 0
    assert abs(-cut - out_cut) < 2e-4 and abs(-raw - out_raw) < 2e-4
    # outside the end by at least the rise under the edge (the beams that passed beside it), at most the radius
    # and the slope's reach at the face tolerance
    assert under_edge_rise(r, k) - 1e-12 <= out_cut <= out_raw + 1e-12 <= r + k * tol + 2e-12
    assert end_boundary_offsets(0.0, k, tol) == (0.0, 0.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_side_the_beams_travel_away_from_is_corrected_for_the_rounded_end(seed: int) -> None:
    # The twin's slot ends are exact arcs (r = 10 mm): beams crossing the face up to 7 mm outside the left end
    # pass beside the arc into the slot, and the face/entered boundary sat 8-9 mm outside the true end
    # (uncorrected). Moved in by the arc's offset for the fitted radius, it is within its bracket's half of the
    # true end; the right side, placed by its end wall's plane, needs no correction.
    world = World(parse_scenario({"scenario": {"seed": seed}}))
    gt = world.group_truth(world.top_group)
    P, O = _scan_points(world, 0.0002, seed)
    corner = fit_corner(P, weights_toward=np.array(gt.corner_m) + 0.01, max_depth_m=0.11)
    gap = locate_gap(P, corner, Recipe(), beam_origins=O)
    c, R0 = gap.checks, gap_frame(corner)[0]
    along, mouth = world.R_world_stack[:, 1], np.array(gt.gap_centre_m)
    for name, sign in (("left", -1.0), ("right", 1.0)):
        true_s = c["lateral_s_m"] + float((mouth + sign * gt.gap_width_m / 2 * along - gap.centre) @ R0)
        outside = sign * (c[f"side_{name}_s_m"] - true_s)
        assert c[f"side_{name}_used"] == 1.0
        if name == "left":
            assert c["side_left_end_offset_m"] > 0.006
            assert abs(outside) < min(2.5e-3, 0.5 * c["side_left_bracket_m"])
        else:
            assert "side_right_end_offset_m" not in c
            assert abs(outside) < 1e-3


@pytest.mark.parametrize("name", ["edge_fit_collapsed_by_arc_spots", "floor_spots_behind_the_mouth"])
def test_the_bags_fraying_in_the_tops_radius_range_widens_its_bound_only(name: str) -> None:
    # `top_radius_variation` (bench/gap_offline.py --top-radius-variation): the ceiling edge's radius may be that
    # fraction above the range's upper end. It widens the top's bound by the under-edge rise of the extra radius
    # and moves nothing that was measured: the claim can only fall (README, known limits session 13).
    _z, _c, plain = _saved_gap(name)
    _z, _c, frayed = _saved_gap(name, top_radius_variation=0.3)
    assert frayed.top_h_m == plain.top_h_m and frayed.bottom_h_m == plain.bottom_h_m
    assert frayed.checks["u_round_m"] > plain.checks["u_round_m"]
    assert frayed.checks["u_top_m"] >= plain.checks["u_top_m"]
    assert frayed.clearance_m <= plain.clearance_m
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="top_radius_variation"):
            _saved_gap(name, top_radius_variation=bad)
