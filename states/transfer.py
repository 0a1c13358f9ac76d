"""Does the held group stay clear of the stack on its way to the outfeed? Pure geometry.

After `lift` the group hangs on the blade just above the remaining stack (the recipe's lift height) and mostly
over it (the blade is drawn back by the insertion depth only, the group is 0.6 m deep). A joint move straight to
the place pose turns the wrist on the way, and the group, which reaches 0.8 m along the flange's z axis, swings
down through the stack: 0.2-0.3 m below its top with the old default place pose, from the joint angles recorded
in pallet-bench runs (the twin removes a lifted group from its world, so its judge never sees this). `place`
therefore carries the group in three moves:

1. straight up (the tool keeps its orientation) until the load's lowest point is `clearance_m` above the
   remaining stack;
2. the base joint alone turns to the place pose's: every point of the arm and the load keeps its height, so the
   group stays level and above the stack all the way;
3. the joint move to the place pose, away from the stack.

Each move is checked against the remaining stack's box (grown by a margin) before the arm moves; a path that
enters it is refused (`PlacePathBlocked`), never driven. The load is the flange-frame box of `states.occlusion`
(the group on the blade with the tool), sampled on a lattice; the stack's box comes from the survey's corner and
yaw and the recipe's footprint, from its remaining top down (the pallet and the floor are below it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import DhParams, forward
from cellctl.poses import face_axes
from states.occlusion import LoadBox

FloatArray = NDArray[np.float64]

LATTICE_M = 0.05  # spacing of the load's sample points: below the margin, so the box cannot slip past a corner
PATH_STEP_RAD = 0.02  # largest joint step between checked poses (0.02 rad moves a point 1.3 m out by 2.6 cm)


@dataclass(frozen=True)
class StackBox:
    """The remaining stack as a box: the front-left corner at its top, yaw about z, footprint (along the front
    face, depth into the stack); it extends down from the top without end (pallet and floor are below)."""

    corner_m: tuple[float, float, float]
    yaw_rad: float
    footprint_m: tuple[float, float]

    def entry_m(self, pts_world: FloatArray, margin_m: float) -> float:
        """Deepest entry of the points into the box grown by margin_m (m); 0 when none is inside."""
        u, v, z = self._local(pts_world)
        depth = np.minimum.reduce(
            [u + margin_m, self.footprint_m[0] + margin_m - u, v + margin_m, self.footprint_m[1] + margin_m - v,
             margin_m - z]
        )  # fmt: skip
        return float(max(depth.max(initial=0.0), 0.0))

    def height_needed_m(self, pts_world: FloatArray, clearance_m: float) -> float:
        """How far up the points must go for those over the footprint grown by clearance_m to be clearance_m
        above the top (m); 0 when they are."""
        u, v, z = self._local(pts_world)
        over = (u > -clearance_m) & (u < self.footprint_m[0] + clearance_m)
        over &= (v > -clearance_m) & (v < self.footprint_m[1] + clearance_m)
        return float(max((clearance_m - z[over]).max(initial=0.0), 0.0))

    def _local(self, pts_world: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Stack frame (`cellctl.poses.face_axes`): u along the front face, v into the stack, z up from the top."""
        along, into = face_axes(self.yaw_rad)
        d = np.asarray(pts_world, dtype=float) - np.asarray(self.corner_m)
        return d @ along, d @ into, d[:, 2]


def load_points(load: LoadBox, spacing_m: float = LATTICE_M) -> FloatArray:
    """Points (N, 3) of a lattice over the load box (flange frame), its faces included."""
    axes = [
        np.linspace(lo, hi, max(2, math.ceil((hi - lo) / spacing_m) + 1))
        for lo, hi in zip(load.lo_m, load.hi_m, strict=True)
    ]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def world_points(dh: DhParams, q: FloatArray, pts_flange: FloatArray) -> FloatArray:
    """The flange-frame points in the base frame with the arm at q (nominal kinematics)."""
    T = forward(dh, np.asarray(q, dtype=float))
    return np.asarray(pts_flange @ T[:3, :3].T + T[:3, 3])


def path_entry_m(
    dh: DhParams, q0: FloatArray, q1: FloatArray, pts_flange: FloatArray, stack: StackBox, margin_m: float
) -> float:
    """Deepest entry of the load into the stack's box along the straight joint path q0 -> q1 (a movej)."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    n = max(2, math.ceil(float(np.abs(q1 - q0).max()) / PATH_STEP_RAD) + 1)
    return max(stack.entry_m(world_points(dh, q0 + s * (q1 - q0), pts_flange), margin_m) for s in np.linspace(0, 1, n))


def rise_needed_m(dh: DhParams, q: FloatArray, pts_flange: FloatArray, stack: StackBox, clearance_m: float) -> float:
    """How far straight up the load must go for each of its points over the stack's footprint (grown by
    clearance_m) to be clearance_m above its top (0 when they already are)."""
    return stack.height_needed_m(world_points(dh, q, pts_flange), clearance_m)


def base_turn(q_from: FloatArray, q_place: FloatArray) -> FloatArray:
    """q_from with the base joint of q_place: the move to it keeps every point's height."""
    q = np.array(q_from, dtype=float)
    q[0] = float(q_place[0])
    return q
