"""Scan plan: aiming, beams, coverage of the faces and the slot, rescan shifts."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.twin.scenario import parse_scenario
from cellctl.twin.world import SURF_FRONT, SURF_SIDE, SURF_SLOT, SURF_TOP, World
from cellctl.vision.scan import PtuMount, aim_ptu, beam_origin, grid_beams, plan_scan, rescan_plan
from cellctl.vision.stack import Recipe


@settings(max_examples=30, deadline=None)
@given(x=st.floats(0.4, 1.2), y=st.floats(-0.5, 0.6), z=st.floats(-0.6, 0.5))
def test_central_beam_hits_the_aim(x: float, y: float, z: float) -> None:
    mount = PtuMount()
    target = np.array([x, y, z])
    pan, tilt = aim_ptu(target, mount)
    o, d = grid_beams(pan, tilt, mount, grid=(1, 1))
    v = target - o[0]
    miss = np.linalg.norm(v - (v @ d[0]) * d[0])
    assert miss < 1e-6
    np.testing.assert_allclose(o[0], beam_origin(pan, tilt, mount))


def test_beams_match_the_twin() -> None:
    world = World(parse_scenario({}))
    mount = PtuMount(position_m=tuple(world.scenario.cell.ptu_mount_m))  # type: ignore[arg-type]
    for pan, tilt in ((0.5, -0.4), (0.9, -0.7)):
        world.set_ptu(pan, tilt)
        o_t, d_t = world.laser_beams(which="grid")
        o, d = grid_beams(pan, tilt, mount, tuple(world.scenario.laser.grid), world.scenario.laser.pitch_deg)
        np.testing.assert_allclose(o, o_t, atol=1e-9)
        np.testing.assert_allclose(d, d_t, atol=1e-9)


def test_plan_covers_three_faces_and_the_slot() -> None:
    world = World(parse_scenario({"stack": {"yaw_deg": 5.0}}))
    gt = world.group_truth(world.top_group)
    plan = plan_scan(np.array(gt.corner_m), math.radians(5.0), Recipe())
    world.set_digital_outputs(1 << 1)
    seen: Counter[int] = Counter()
    for shot in plan.shots:
        world.set_ptu(shot.pan_rad, shot.tilt_rad)
        seen.update(world.laser_hits().surface.tolist())
    for surf in (SURF_TOP, SURF_FRONT, SURF_SIDE, SURF_SLOT):
        assert seen[surf] >= 20, f"surface {surf} got {seen[surf]} spots"


def test_rescan_moves_every_shot_and_never_repeats() -> None:
    plan = plan_scan(np.array([0.6, -0.3, 0.324]), 0.0, Recipe())
    seen = {(round(s.pan_rad, 9), round(s.tilt_rad, 9)) for s in plan.shots}
    cur = plan
    for k in range(1, 4):
        cur = rescan_plan(cur)
        assert cur.attempt == k and len(cur) == len(plan)
        new = {(round(s.pan_rad, 9), round(s.tilt_rad, 9)) for s in cur.shots}
        assert not (new & seen)
        seen |= new


def test_out_of_travel_and_bad_counts() -> None:
    mount = PtuMount(tilt_limits_rad=(-0.1, 0.1))
    with pytest.raises(ValueError, match="travel"):
        aim_ptu(np.array([0.6, -0.3, -0.8]), mount)
    with pytest.raises(ValueError):
        plan_scan(np.array([0.6, -0.3, 0.3]), 0.0, Recipe(), gap_columns=1)
