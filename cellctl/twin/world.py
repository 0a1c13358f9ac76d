"""The twin's simulated world: pallet, bag stack with gap slots, true robot and tool, lasers, device state.

Geometry (BRIEF layout). The stack frame S has its origin at the stack corner on the pallet top
(x = cell.corner_m[0] + offset_x (0.85), y = cell.corner_m[1] + offset_y (-0.30), z = pallet top), axes u (into
the stack, +x world at yaw 0), v (along the front face, +y world at yaw 0), w (up); yaw rotates S about the
vertical through the corner.
Group i (0 = base group, never picked; 1..N pickable) is the slab u in [du_i, du_i + depth],
v in [dv_i, dv_i + width], w in [i h, (i + 1) h], where (du_i, dv_i) is its random lean shift. Each pickable
group has a slot at its bottom on the front face: u in [du_i, du_i + gap_depth], v in
[dv_i + gap_offset, dv_i + gap_offset + gap_width], w in [i h, i h + gap_height_i]. Crunch: gap_height_i falls
linearly from the uncompressed height at the top group to (1 - crunch) times it at group 1.

A slotted group is the union of four boxes (above the slot, behind it, left and right of it), so ray casts are
slab tests against axis-aligned boxes in S: exact for rays that start outside the stack. Surface bumps
(roughness) and rounded edges are applied to the hit as a displacement along the face normal (one
first-order step along the ray), with the normal tilted accordingly; the judge uses the sharp boxes.

All device state (joint angles, digital outputs, pan/tilt, press) is behind one lock; servers in threads set it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import DhParams, dh_for, forward, perturbed
from cellctl.twin import layout
from cellctl.twin.scenario import Scenario

FloatArray = NDArray[np.float64]

# Surface codes returned by `World.raycast_detailed`.
SURF_NONE = 0
SURF_FLOOR = 1
SURF_PALLET = 2
SURF_FRONT = 3
SURF_SIDE = 4
SURF_TOP = 5
SURF_SLOT = 6
SURF_BACK = 7
SURF_TOOL = 8

# Digital outputs (BRIEF robot I/O map), re-exported from the layout.
DO_LASER_SINGLE = layout.DO_LASER_SINGLE
DO_LASER_GRID = layout.DO_LASER_GRID
DO_PRESS = layout.DO_PRESS
DO_CUE0 = layout.DO_CUE0

_FAR = 1e9


def mul3(x: FloatArray, M: FloatArray) -> FloatArray:
    """x (N, 3) @ M (3, 3), or x (N, 3) @ v (3,), without BLAS for large N.

    OpenBLAS spreads such thin products over threads; on a loaded machine that is 50x slower than a plain loop.
    """
    x = np.asarray(x, dtype=float)
    if x.shape[0] < 1024:
        return x @ M
    return np.einsum("ij,j->i", x, M) if M.ndim == 1 else np.einsum("ij,jk->ik", x, M)


class RayHits(NamedTuple):
    """Result of `World.raycast`: distance along each unit ray (inf on a miss), hit points, unit normals."""

    distance_m: FloatArray
    points: FloatArray
    normals: FloatArray


class RayHitsDetailed(NamedTuple):
    """`RayHits` plus what was hit: surface code, group index (-1 if none), face coordinates (s, t) in m."""

    distance_m: FloatArray
    points: FloatArray
    normals: FloatArray
    surface: NDArray[np.int8]
    group: NDArray[np.int16]
    face_st: FloatArray


def _circle_entry(
    cx: FloatArray, cy: FloatArray, dx: FloatArray, dy: FloatArray, r: float
) -> tuple[FloatArray, FloatArray]:
    """Rays (x, y) = (cx, cy) + lam (dx, dy) in the plane across a rounded edge, from points relative to the arc's
    centre, against the circle of radius r: the smaller root lam (the discriminant clamped at 0, so a ray that
    misses gets its closest approach) and the discriminant (negative where the ray misses)."""
    a = np.maximum(dx**2 + dy**2, 1e-12)
    b = 2.0 * (dx * cx + dy * cy)
    c = cx**2 + cy**2 - r * r
    disc = b * b - 4.0 * a * c
    return (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), disc


@dataclass(frozen=True)
class WorldState:
    """A consistent snapshot of the device state the other servers set."""

    q: tuple[float, ...]
    digital_outputs: int
    pan_rad: float
    tilt_rad: float
    press_position: float
    picked: int
    version: int

    def do(self, index: int) -> bool:
        """Digital output `index` on?"""
        return bool((self.digital_outputs >> index) & 1)


@dataclass(frozen=True)
class GroupTruth:
    """Ground truth of one pickable group (world frame, m)."""

    index: int
    corner_m: tuple[float, float, float]
    normals: tuple[tuple[float, float, float], ...]  # front, side, top (outward)
    gap_centre_m: tuple[float, float, float]  # centre of the slot's mouth on the front face
    gap_centre_inside_m: tuple[float, float, float]  # centre of the slot volume
    gap_height_m: float
    gap_width_m: float
    gap_depth_m: float
    insertion_dir: tuple[float, float, float]  # unit, into the stack (horizontal)
    lean_m: tuple[float, float]  # (du, dv) shift in the stack frame
    top_z_m: float

    def as_dict(self) -> dict[str, object]:
        """JSON-able form."""
        return {
            "index": self.index,
            "corner_m": list(self.corner_m),
            "normals": [list(n) for n in self.normals],
            "gap_centre_m": list(self.gap_centre_m),
            "gap_centre_inside_m": list(self.gap_centre_inside_m),
            "gap_height_m": self.gap_height_m,
            "gap_width_m": self.gap_width_m,
            "gap_depth_m": self.gap_depth_m,
            "insertion_dir": list(self.insertion_dir),
            "lean_m": list(self.lean_m),
            "top_z_m": self.top_z_m,
        }


def _v3(v: FloatArray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _rz(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ray_boxes(
    o: FloatArray, d: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, NDArray[np.intp], FloatArray]:
    """Nearest entry of rays into a set of axis-aligned boxes (slab test), vectorised over rays.

    Args:
        o: ray origins (N, 3). d: unit directions (N, 3). lo, hi: box corners (M, 3).

    Returns:
        t (N,) entry distance (inf on a miss; 0 when the origin is inside a box), box index (N,) (-1 on a miss),
        entry normals (N, 3).
    """
    n = o.shape[0]
    best_t = np.full(n, np.inf)
    best_box = np.full(n, -1, dtype=np.intp)
    if n == 0 or lo.shape[0] == 0:
        return best_t, best_box, np.zeros((n, 3))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / np.where(d == 0.0, 1e-300, d)
    if n * lo.shape[0] <= 4096:
        # Few rays (lasers, visibility checks): all boxes at once, Python overhead dominates otherwise.
        t1 = (lo[None] - o[:, None]) * inv[:, None]
        t2 = (hi[None] - o[:, None]) * inv[:, None]
        tmin = np.minimum(t1, t2)
        tn_all = np.maximum(tmin.max(axis=2), 0.0)
        tf_all = np.maximum(t1, t2).min(axis=2)
        ok = (tf_all >= tn_all) & (tf_all > 0.0)
        tn_all = np.where(ok, tn_all, np.inf)
        best_box = np.argmin(tn_all, axis=1)
        best_t = tn_all[np.arange(n), best_box]
        best_box = np.where(np.isfinite(best_t), best_box, -1)
        normals = np.zeros((n, 3))
        idx = np.nonzero(best_box >= 0)[0]
        if idx.size:
            axis = np.argmax(tmin[idx, best_box[idx]], axis=1)
            normals[idx, axis] = -np.sign(d[idx, axis])
        return best_t, best_box, normals
    # Per-axis 1-D arrays: reductions over a length-3 axis are slow in numpy.
    oc = [np.ascontiguousarray(o[:, k]) for k in range(3)]
    ic = [np.ascontiguousarray(inv[:, k]) for k in range(3)]
    for m in range(lo.shape[0]):
        tn = None
        tf = None
        for k in range(3):
            t1 = (lo[m, k] - oc[k]) * ic[k]
            t2 = (hi[m, k] - oc[k]) * ic[k]
            a = np.minimum(t1, t2)
            b = np.maximum(t1, t2, out=t1)
            tn = a if tn is None else np.maximum(tn, a, out=tn)
            tf = b if tf is None else np.minimum(tf, b, out=tf)
        assert tn is not None and tf is not None
        np.maximum(tn, 0.0, out=tn)
        better = tf >= tn
        better &= tf > 0.0
        better &= tn < best_t
        # copyto with a mask is several times faster than boolean-index assignment.
        np.copyto(best_t, tn, where=better)
        np.copyto(best_box, m, where=better)
    normals = np.zeros((n, 3))
    idx = np.nonzero(best_box >= 0)[0]
    if idx.size:
        # Entry axis of the winning box: the one whose near slab distance is the largest.
        b = best_box[idx]
        t1 = (lo[b] - o[idx]) * inv[idx]
        t2 = (hi[b] - o[idx]) * inv[idx]
        axis = np.argmax(np.minimum(t1, t2), axis=1)
        normals[idx, axis] = -np.sign(d[idx, axis])
    return best_t, best_box, normals


def _slab_interval(o: FloatArray, d: FloatArray, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Entry and exit distances (N,) of rays through one axis-aligned box (tf < tn: miss), clipped at 0."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / np.where(d == 0.0, 1e-300, d)
    tn = np.zeros(o.shape[0])
    tf = np.full(o.shape[0], np.inf)
    for k in range(3):  # per axis: reductions over a length-3 axis are slow in numpy
        t1 = (lo[k] - o[:, k]) * inv[:, k]
        t2 = (hi[k] - o[:, k]) * inv[:, k]
        np.maximum(tn, np.minimum(t1, t2), out=tn)
        np.minimum(tf, np.maximum(t1, t2), out=tf)
    return tn, tf


class World:
    """The simulated cell: stack, pallet, true robot and tool, lasers, and the devices' state.

    Args:
        scenario: the validated scenario.
        clock: cell time source in seconds (the twin passes its speed-scaled clock).
    """

    def __init__(self, scenario: Scenario, clock: Callable[[], float] = time.time) -> None:
        self.scenario = scenario
        self.seed = scenario.scenario.seed
        self.clock = clock
        self._lock = threading.RLock()
        sc = scenario
        st = sc.stack
        self.n_groups = sc.scenario.groups
        self.group_w_m, self.group_d_m, self.group_h_m = (float(v) for v in st.group_size_m)
        self.gap_depth_m = st.gap_depth_m
        self.gap_width_m = st.gap_width_m
        self.gap_offset_m = st.gap_offset_m
        self.yaw_rad = math.radians(st.yaw_deg)
        cell = sc.cell
        self.floor_z_m = cell.floor_z_m
        self.pallet_top_z_m = cell.floor_z_m + cell.pallet_size_m[2]
        px, py = cell.pallet_center_m
        sx, sy, _sz = cell.pallet_size_m
        self.pallet_lo = np.array([px - sx / 2, py - sy / 2, cell.floor_z_m])
        self.pallet_hi = np.array([px + sx / 2, py + sy / 2, self.pallet_top_z_m])
        self.R_world_stack = _rz(self.yaw_rad)
        self.origin_stack = np.array(
            [cell.corner_m[0] + st.offset_m[0], cell.corner_m[1] + st.offset_m[1], self.pallet_top_z_m]
        )

        # Independent random streams, so adding a feature to one never changes another.
        ss = np.random.SeedSequence(self.seed)
        rng_lean, rng_kin, rng_bump, rng_tex = (np.random.default_rng(s) for s in ss.spawn(4))
        self.texture_seed = int(rng_tex.integers(0, 2**31 - 1))
        n = self.n_groups
        lean = rng_lean.normal(0.0, st.lean_m, size=(n + 1, 2)) if st.lean_m > 0 else np.zeros((n + 1, 2))
        lean[0] = 0.0
        self.lean_uv = lean
        gh = st.gap_height_m
        self.gap_height_m = np.zeros(n + 1)
        for i in range(1, n + 1):
            frac = (n - i) / (n - 1) if n > 1 else 0.0
            self.gap_height_m[i] = gh * (1.0 - st.crunch * frac)
        # Bump field: per group, per face kind (front, side, top), K sinusoids with wavelengths 4..30 cm.
        K = 5
        self.roughness_m = st.roughness_m
        self.edge_round_m = st.edge_round_m
        wl = rng_bump.uniform(0.04, 0.30, size=(n + 1, 3, K))
        ang = rng_bump.uniform(0, 2 * math.pi, size=(n + 1, 3, K))
        self._bump_k = np.stack([np.cos(ang) / wl, np.sin(ang) / wl], axis=-1) * 2 * math.pi  # rad/m
        self._bump_phase = rng_bump.uniform(0, 2 * math.pi, size=(n + 1, 3, K))
        w = rng_bump.uniform(0.5, 1.0, size=(n + 1, 3, K))
        self._bump_w = w / w.sum(axis=-1, keepdims=True)

        # Robot: nominal table for the controller, perturbed for the truth.
        self.nominal_dh: DhParams = dh_for(sc.robot.model)
        self.true_dh: DhParams = perturbed(
            self.nominal_dh, rng_kin, sc.robot.length_error_m, math.radians(sc.robot.angle_error_deg)
        )
        tool = sc.tool
        self.cue_positions_flange = np.array(tool.cue_positions_m, dtype=float)
        self.T_flange_tof = np.eye(4)
        self.T_flange_tof[:3, 3] = sc.tof.translation_m
        self.tool_juncture_flange = np.array([0.0, 0.0, tool.finger_root_z_m + tool.finger_length_m])

        # Device state.
        self._q = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
        self._do = 0
        self._pan = 0.0
        self._tilt = 0.0
        self._press = 0.0
        self._picked = 0
        self._version = 0
        self._listeners: list[Callable[[str], None]] = []
        self._rebuild()

    # --- state ------------------------------------------------------------------------------------------------

    def snapshot(self) -> WorldState:
        """A consistent copy of the device state."""
        with self._lock:
            return WorldState(
                tuple(float(v) for v in self._q),
                self._do,
                self._pan,
                self._tilt,
                self._press,
                self._picked,
                self._version,
            )

    def set_joints(self, q: FloatArray) -> None:
        """Actual joint angles of the arm, rad (set by the UR emulator)."""
        qa = np.asarray(q, dtype=float)
        if qa.shape != (6,):
            raise ValueError(f"q must have 6 joint angles, got shape {qa.shape}")
        with self._lock:
            self._q = qa.copy()

    def joints(self) -> FloatArray:
        """Current joint angles, rad."""
        with self._lock:
            return self._q.copy()

    def set_digital_outputs(self, bits: int) -> None:
        """All robot digital outputs as a bit mask (DO0 single laser, DO1 grid, DO2 press, DO3..8 cues)."""
        with self._lock:
            self._do = int(bits) & 0xFFFF

    def set_digital_output(self, index: int, value: bool) -> None:
        """One robot digital output."""
        if not 0 <= index < 16:
            raise ValueError(f"digital output {index} out of range 0..15")
        with self._lock:
            self._do = (self._do | (1 << index)) if value else (self._do & ~(1 << index))

    def digital_outputs(self) -> int:
        """All digital outputs as a bit mask."""
        with self._lock:
            return self._do

    def set_ptu(self, pan_rad: float, tilt_rad: float) -> None:
        """Pan/tilt angles of the laser head, rad (set by the PTU server)."""
        with self._lock:
            self._pan, self._tilt = float(pan_rad), float(tilt_rad)

    def ptu(self) -> tuple[float, float]:
        """(pan_rad, tilt_rad)."""
        with self._lock:
            return self._pan, self._tilt

    def set_press_position(self, fraction: float) -> None:
        """Press board travel, 0 retracted .. 1 extended (the robot emulator animates it from DO2)."""
        with self._lock:
            self._press = min(1.0, max(0.0, float(fraction)))

    def press_position(self) -> float:
        """Press board travel, 0..1."""
        with self._lock:
            return self._press

    def add_listener(self, fn: Callable[[str], None]) -> None:
        """Call `fn(event)` on world events ("group_removed")."""
        with self._lock:
            self._listeners.append(fn)

    # --- stack ------------------------------------------------------------------------------------------------

    @property
    def picked(self) -> int:
        """Groups lifted off so far."""
        with self._lock:
            return self._picked

    @property
    def groups_remaining(self) -> int:
        """Pickable groups still on the pallet."""
        with self._lock:
            return self.n_groups - self._picked

    @property
    def top_group(self) -> int | None:
        """Index of the topmost pickable group (1..N), None when only the base group is left."""
        with self._lock:
            top = self.n_groups - self._picked
            return top if top >= 1 else None

    @property
    def version(self) -> int:
        """Changes whenever the stack geometry changes (renderers cache on it)."""
        with self._lock:
            return self._version

    def remove_top_group(self) -> int:
        """Lift the top group off the stack.

        Raises:
            ValueError: only the base group is left.
        """
        with self._lock:
            top = self.n_groups - self._picked
            if top < 1:
                raise ValueError("no pickable group left on the pallet")
            self._picked += 1
            self._version += 1
            self._rebuild()
            listeners = list(self._listeners)
        for fn in listeners:
            fn("group_removed")
        return top

    def _rebuild(self) -> None:
        """Boxes of the remaining stack in the stack frame, with per-box metadata."""
        top = self.n_groups - self._picked
        h, D, W = self.group_h_m, self.group_d_m, self.group_w_m
        gd, gw, go = self.gap_depth_m, self.gap_width_m, self.gap_offset_m
        lo: list[list[float]] = []
        hi: list[list[float]] = []
        grp: list[int] = []
        for i in range(top + 1):
            du, dv = self.lean_uv[i]
            z0, z1 = i * h, (i + 1) * h
            if i == 0:
                lo.append([du, dv, z0])
                hi.append([du + D, dv + W, z1])
                grp.append(i)
                continue
            zg = z0 + self.gap_height_m[i]
            for b_lo, b_hi in (
                ([du, dv, zg], [du + D, dv + W, z1]),  # above the slot
                ([du + gd, dv, z0], [du + D, dv + W, zg]),  # behind it
                ([du, dv, z0], [du + gd, dv + go, zg]),  # left of it (corner side)
                ([du, dv + go + gw, z0], [du + gd, dv + W, zg]),  # right of it
            ):
                if b_hi[1] - b_lo[1] > 1e-9:
                    lo.append(b_lo)
                    hi.append(b_hi)
                    grp.append(i)
        self._box_lo = np.array(lo)
        self._box_hi = np.array(hi)
        self._box_group = np.array(grp, dtype=np.int16)
        self._stack_top_local = (top + 1) * h
        self._n_levels = top + 1
        # Group bounding boxes, for a cheap first test.
        glo, ghi = [], []
        for i in range(top + 1):
            du, dv = self.lean_uv[i]
            glo.append([du, dv, i * h])
            ghi.append([du + D, dv + W, (i + 1) * h])
        self._grp_lo = np.array(glo)
        self._grp_hi = np.array(ghi)

    def stack_boxes_local(self) -> tuple[FloatArray, FloatArray, NDArray[np.int16]]:
        """(lo (M, 3), hi (M, 3), group (M,)) of the solid boxes in the stack frame (copies)."""
        with self._lock:
            return self._box_lo.copy(), self._box_hi.copy(), self._box_group.copy()

    def group_box_local(self, index: int) -> tuple[FloatArray, FloatArray]:
        """(lo (3,), hi (3,)): the whole slab of group `index` (0..N, with its lean) in the stack frame, slot
        included, whether or not it is still on the stack.

        Raises:
            ValueError: index outside 0..N.
        """
        if not 0 <= index <= self.n_groups:
            raise ValueError(f"group index {index} outside 0..{self.n_groups}")
        du, dv = self.lean_uv[index]
        h = self.group_h_m
        return (
            np.array([du, dv, index * h]),
            np.array([du + self.group_d_m, dv + self.group_w_m, (index + 1) * h]),
        )

    def to_stack(self, pts_world: FloatArray) -> FloatArray:
        """World points (N, 3) in the stack frame."""
        return mul3(np.asarray(pts_world, dtype=float) - self.origin_stack, self.R_world_stack)

    def from_stack(self, pts_stack: FloatArray) -> FloatArray:
        """Stack-frame points (N, 3) in the world frame."""
        return mul3(np.asarray(pts_stack, dtype=float), self.R_world_stack.T) + self.origin_stack

    def stack_top_z(self) -> float:
        """World z of the current stack top (flat; without bumps)."""
        with self._lock:
            return self.pallet_top_z_m + self._stack_top_local

    # --- truth ------------------------------------------------------------------------------------------------

    def group_truth(self, index: int) -> GroupTruth:
        """Ground truth of pickable group `index` (1..N), whether or not it is still on the stack.

        Raises:
            ValueError: index outside 1..N.
        """
        if not 1 <= index <= self.n_groups:
            raise ValueError(f"group index {index} outside 1..{self.n_groups}")
        h = self.group_h_m
        du, dv = self.lean_uv[index]
        gh = float(self.gap_height_m[index])
        z0 = index * h
        R = self.R_world_stack
        corner = self.from_stack(np.array([[du, dv, (index + 1) * h]]))[0]
        mouth = self.from_stack(np.array([[du, dv + self.gap_offset_m + self.gap_width_m / 2, z0 + gh / 2]]))[0]
        inside = self.from_stack(
            np.array([[du + self.gap_depth_m / 2, dv + self.gap_offset_m + self.gap_width_m / 2, z0 + gh / 2]])
        )[0]
        return GroupTruth(
            index=index,
            corner_m=_v3(corner),
            normals=(_v3(-R[:, 0]), _v3(-R[:, 1]), (0.0, 0.0, 1.0)),
            gap_centre_m=_v3(mouth),
            gap_centre_inside_m=_v3(inside),
            gap_height_m=gh,
            gap_width_m=self.gap_width_m,
            gap_depth_m=self.gap_depth_m,
            insertion_dir=_v3(R[:, 0]),
            lean_m=(float(du), float(dv)),
            top_z_m=float(self.pallet_top_z_m + (index + 1) * h),
        )  # type: ignore[arg-type]

    def truth_dict(self) -> dict[str, object]:
        """JSON-able ground truth of the whole cell (for `/sim/truth` and report.json)."""
        with self._lock:
            picked = self._picked
            q = self._q.copy()
        T = self.T_base_flange_true(q)
        return {
            "seed": self.seed,
            "scenario": self.scenario.scenario.name,
            "groups": self.n_groups,
            "picked": picked,
            "top_group": self.top_group,
            "stack_yaw_rad": self.yaw_rad,
            "stack_origin_m": self.origin_stack.tolist(),
            "stack_top_z_m": self.stack_top_z(),
            "group_truth": [self.group_truth(i).as_dict() for i in range(1, self.n_groups + 1)],
            "robot": {
                "model": self.nominal_dh.model,
                "true_dh": {
                    "a_m": list(self.true_dh.a_m),
                    "d_m": list(self.true_dh.d_m),
                    "alpha_rad": list(self.true_dh.alpha_rad),
                    "theta_offset_rad": list(self.true_dh.theta_offset_rad),
                },
                "q_rad": q.tolist(),
                "T_base_flange_true": T.tolist(),
                "juncture_true_m": (T[:3, :3] @ self.tool_juncture_flange + T[:3, 3]).tolist(),
            },
        }

    # --- robot and tool ---------------------------------------------------------------------------------------

    def T_base_flange_true(self, q: FloatArray | None = None) -> FloatArray:
        """True flange pose for joint angles q (default: current), 4x4."""
        return forward(self.true_dh, self.joints() if q is None else np.asarray(q, dtype=float))

    def T_base_flange_nominal(self, q: FloatArray | None = None) -> FloatArray:
        """Flange pose the controller reports (nominal DH) for q, 4x4."""
        return forward(self.nominal_dh, self.joints() if q is None else np.asarray(q, dtype=float))

    def cue_positions_true(self, q: FloatArray | None = None) -> FloatArray:
        """True world positions of the tool cues (C, 3) for q (default: current)."""
        T = self.T_base_flange_true(q)
        return self.cue_positions_flange @ T[:3, :3].T + T[:3, 3]

    def tool_boxes_flange(self, press_position: float | None = None) -> list[tuple[str, FloatArray, FloatArray]]:
        """Tool parts as boxes in the flange frame: (name, lo (3,), hi (3,)): bracket, blade, press board."""
        tool = self.scenario.tool
        p = self.press_position() if press_position is None else press_position
        z0 = tool.finger_root_z_m
        half_w, half_t = tool.finger_width_m / 2, tool.finger_thickness_m / 2
        y_board = tool.press_retracted_y_m + p * (tool.press_extended_y_m - tool.press_retracted_y_m)
        return [
            ("bracket", np.array([-0.10, -0.05, 0.0]), np.array([0.10, 0.05, z0])),
            ("blade", np.array([-half_w, -half_t, z0]), np.array([half_w, half_t, z0 + tool.finger_length_m])),
            ("column_l", np.array([-0.10, 0.05, z0]), np.array([-0.085, tool.press_retracted_y_m + 0.01, z0 + 0.03])),
            ("column_r", np.array([0.085, 0.05, z0]), np.array([0.10, tool.press_retracted_y_m + 0.01, z0 + 0.03])),
            ("press", np.array([-0.10, y_board, z0]), np.array([0.10, y_board + 0.01, z0 + tool.finger_length_m])),
        ]

    def raycast_tool(
        self, origins: FloatArray, dirs: FloatArray, q: FloatArray | None = None, press_position: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Rays against the tool's boxes (true pose): distance (N,) (inf on a miss), world normals (N, 3)."""
        T = self.T_base_flange_true(q)
        R, t = T[:3, :3], T[:3, 3]
        o_f = mul3(np.asarray(origins, dtype=float) - t, R)
        d_f = mul3(np.asarray(dirs, dtype=float), R)
        parts = self.tool_boxes_flange(press_position)
        lo = np.array([p[1] for p in parts])
        hi = np.array([p[2] for p in parts])
        # Cull with the tool's bounding sphere first: most rays of a camera image never come near it.
        c = (lo.min(axis=0) + hi.max(axis=0)) / 2
        r = float(np.linalg.norm(hi.max(axis=0) - lo.min(axis=0))) / 2
        dn = d_f / np.linalg.norm(d_f, axis=1, keepdims=True)
        w = c - o_f
        tc = np.einsum("ij,ij->i", w, dn)
        miss2 = np.einsum("ij,ij->i", w, w) - tc * tc
        cand = np.nonzero((miss2 <= r * r) & (tc >= -r))[0]
        dist = np.full(o_f.shape[0], np.inf)
        normals = np.zeros((o_f.shape[0], 3))
        if cand.size:
            dc, _, nc = ray_boxes(o_f[cand], d_f[cand], lo, hi)
            dist[cand] = dc
            normals[cand] = mul3(nc, R.T)
        return dist, normals

    # --- lasers -----------------------------------------------------------------------------------------------

    def laser_head(self, pan_rad: float | None = None, tilt_rad: float | None = None) -> FloatArray:
        """T_world_head (4x4): at the tilt axis, x along the beam at zero grid angle, z up at zero tilt."""
        if pan_rad is None or tilt_rad is None:
            pan_rad, tilt_rad = self.ptu()
        cell = self.scenario.cell
        cp, sp = math.cos(pan_rad), math.sin(pan_rad)
        ct, st = math.cos(tilt_rad), math.sin(tilt_rad)
        Rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
        Ry = np.array([[ct, 0.0, -st], [0.0, 1.0, 0.0], [st, 0.0, ct]])  # positive tilt raises the beam
        T = np.eye(4)
        T[:3, :3] = Rz @ Ry
        T[:3, 3] = np.array(cell.ptu_mount_m) + np.array([0.0, 0.0, cell.ptu_tilt_axis_height_m])
        return T

    def aim_ptu(self, target_m: FloatArray, laser: str = "single") -> tuple[float, float]:
        """(pan_rad, tilt_rad) that put the single beam (or the grid's centre beam) on a world point."""
        target = np.asarray(target_m, dtype=float)
        exit_h = np.array([0.03, 0.0, 0.025 if laser == "single" else -0.025])
        pan, tilt = 0.0, 0.0
        for _ in range(20):
            T = self.laser_head(pan, tilt)
            v = target - (T[:3, :3] @ exit_h + T[:3, 3])
            # The exit point sits off the tilt axis: aim the beam, not the axis, at the target.
            pan = math.atan2(v[1], v[0])
            tilt = math.atan2(v[2], math.hypot(v[0], v[1]))
        return pan, tilt

    def laser_beams(self, state: WorldState | None = None, which: str = "on") -> tuple[FloatArray, FloatArray]:
        """Beams of the lasers (origins (B, 3), unit directions (B, 3)), world frame.

        Args:
            state: device snapshot (default: now).
            which: "on" (lasers whose DO bit is set), "single", "grid" or "all".
        """
        s = self.snapshot() if state is None else state
        T = self.laser_head(s.pan_rad, s.tilt_rad)
        R, c = T[:3, :3], T[:3, 3]
        want_single = which in ("single", "all") or (which == "on" and s.do(DO_LASER_SINGLE))
        want_grid = which in ("grid", "all") or (which == "on" and s.do(DO_LASER_GRID))
        origins, dirs = [], []
        if want_single:
            origins.append((R @ np.array([0.03, 0.0, 0.025]) + c)[None])
            dirs.append(R[:, 0][None])
        if want_grid:
            gx, gy = self.scenario.laser.grid
            pitch = math.radians(self.scenario.laser.pitch_deg)
            a = (np.arange(gx) - (gx - 1) / 2) * pitch
            b = (np.arange(gy) - (gy - 1) / 2) * pitch
            A, B = np.meshgrid(a, b)
            A, B = A.ravel(), B.ravel()
            d_h = np.stack([np.cos(B) * np.cos(A), np.cos(B) * np.sin(A), np.sin(B)], axis=1)
            dirs.append(d_h @ R.T)
            origins.append(np.repeat((R @ np.array([0.03, 0.0, -0.025]) + c)[None], len(A), axis=0))
        if not dirs:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.concatenate(origins), np.concatenate(dirs)

    def laser_hits(self, state: WorldState | None = None, which: str = "on") -> RayHitsDetailed:
        """Where the laser beams land (stack, pallet, floor or tool)."""
        s = self.snapshot() if state is None else state
        o, d = self.laser_beams(s, which)
        return self.raycast_detailed(o, d, include_tool=True, state=s)

    # --- ray casting ------------------------------------------------------------------------------------------

    def raycast(self, origins: FloatArray, dirs: FloatArray, include_tool: bool = False) -> RayHits:
        """Cast rays against the world (stack with slots, bumps and rounded edges, pallet, floor, optional tool).

        Args:
            origins: (N, 3) world points outside the stack. dirs: (N, 3) directions (normalised here).
            include_tool: also hit the tool at its true pose.
        """
        r = self.raycast_detailed(origins, dirs, include_tool=include_tool)
        return RayHits(r.distance_m, r.points, r.normals)

    def raycast_detailed(
        self,
        origins: FloatArray,
        dirs: FloatArray,
        include_tool: bool = False,
        state: WorldState | None = None,
        surface_detail: bool = True,
    ) -> RayHitsDetailed:
        """`raycast` with what was hit: surface code, group index and face coordinates (s, t)."""
        o = np.atleast_2d(np.asarray(origins, dtype=float))
        d = np.atleast_2d(np.asarray(dirs, dtype=float))
        if o.shape != d.shape or o.shape[1] != 3:
            raise ValueError(f"origins {o.shape} and dirs {d.shape} must both be (N, 3)")
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        n = o.shape[0]
        with self._lock:
            box_lo, box_hi, box_grp = self._box_lo, self._box_hi, self._box_group
            grp_lo, grp_hi = self._grp_lo, self._grp_hi
            n_levels = self._n_levels
            s = self.snapshot() if state is None else state
        R, c = self.R_world_stack, self.origin_stack
        o_s = mul3(o - c, R)
        d_s = mul3(d, R)

        # Stack: clip each ray to the stack's bounding box; the z range it spans there picks the groups (slabs
        # stacked in z) it can hit; only those groups' boxes are tested, from the top down.
        t_stack = np.full(n, np.inf)
        b_stack = np.full(n, -1, dtype=np.intp)
        n_stack = np.zeros((n, 3))
        tn, tf = _slab_interval(o_s, d_s, grp_lo.min(axis=0), grp_hi.max(axis=0))
        cand = np.nonzero(tf >= tn)[0]
        if cand.size:
            oc, dc = o_s[cand], d_s[cand]
            za = oc[:, 2] + dc[:, 2] * tn[cand]
            zb = oc[:, 2] + dc[:, 2] * tf[cand]
            zlo, zhi = np.minimum(za, zb) - 1e-9, np.maximum(za, zb) + 1e-9
            for g in range(grp_lo.shape[0] - 1, -1, -1):
                sub = np.nonzero((zhi >= grp_lo[g, 2]) & (zlo <= grp_hi[g, 2]))[0]
                if not sub.size:
                    continue
                sel = np.nonzero(box_grp == g)[0]
                t, b, nn = ray_boxes(oc[sub], dc[sub], box_lo[sel], box_hi[sel])
                rows = cand[sub]
                better = t < t_stack[rows]
                rb = rows[better]
                t_stack[rb] = t[better]
                b_stack[rb] = sel[b[better]]
                n_stack[rb] = nn[better]

        # Pallet (world axis-aligned) and floor.
        t_pal, _, n_pal = ray_boxes(o, d, self.pallet_lo[None], self.pallet_hi[None])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t_floor = np.where(d[:, 2] < 0, (self.floor_z_m - o[:, 2]) / d[:, 2], np.inf)
        t_floor = np.where(t_floor > 0, t_floor, np.inf)

        dist = np.full(n, np.inf)
        normals = np.zeros((n, 3))
        surface = np.zeros(n, dtype=np.int8)
        group = np.full(n, -1, dtype=np.int16)
        face_st = np.zeros((n, 2))

        m = t_floor < dist
        dist[m] = t_floor[m]
        normals[m] = (0.0, 0.0, 1.0)
        surface[m] = SURF_FLOOR
        m = t_pal < dist
        dist[m] = t_pal[m]
        normals[m] = n_pal[m]
        surface[m] = SURF_PALLET
        ms = t_stack < dist
        idx = np.nonzero(ms)[0]
        if idx.size:
            under = np.full(idx.size, np.inf)
            dist_s, n_loc, surf, grp, st = self._stack_surface(
                o_s[idx], d_s[idx], t_stack[idx], b_stack[idx], n_stack[idx], box_grp, surface_detail, n_levels, under
            )
            dist[idx] = dist_s
            normals[idx] = mul3(n_loc, R.T)
            surface[idx] = surf
            group[idx] = grp
            face_st[idx] = st
            on = np.nonzero(np.isfinite(under))[0]
            if on.size:  # under a slot's rounded ceiling edge: on into the slot from just below the ceiling
                rows, t0 = idx[on], under[on]
                again = self.raycast_detailed(o[rows] + d[rows] * t0[:, None], d[rows], include_tool, state, True)
                dist[rows] = t0 + again.distance_m
                normals[rows] = again.normals
                surface[rows] = again.surface
                group[rows] = again.group
                face_st[rows] = again.face_st
        if include_tool:
            t_tool, n_tool = self.raycast_tool(o, d, np.array(s.q), s.press_position)
            m = t_tool < dist
            dist[m] = t_tool[m]
            normals[m] = n_tool[m]
            surface[m] = SURF_TOOL
            group[m] = -1
        points = o + d * np.where(np.isfinite(dist), dist, 0.0)[:, None]
        points[~np.isfinite(dist)] = np.nan
        return RayHitsDetailed(dist, points, normals, surface, group, face_st)

    def _bump(self, grp: NDArray[np.int16], face: NDArray[np.intp], st: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Bump height (m, outward) and its gradient (d/ds, d/dt) at face coordinates."""
        k = self._bump_k[grp, face]  # (N, K, 2)
        ph = self._bump_phase[grp, face]
        w = self._bump_w[grp, face]
        arg = k[..., 0] * st[:, 0:1] + k[..., 1] * st[:, 1:2] + ph
        a = self.roughness_m
        h = a * np.sum(w * np.sin(arg), axis=1)
        cw = a * w * np.cos(arg)
        grad = np.stack([np.sum(cw * k[..., 0], axis=1), np.sum(cw * k[..., 1], axis=1)], axis=1)
        return h, grad

    def _stack_surface(
        self,
        o_s: FloatArray,
        d_s: FloatArray,
        t: FloatArray,
        box: NDArray[np.intp],
        n_loc: FloatArray,
        box_grp: NDArray[np.int16],
        detail: bool,
        n_levels: int,
        under: FloatArray,
    ) -> tuple[FloatArray, FloatArray, NDArray[np.int8], NDArray[np.int16], FloatArray]:
        """Classify stack hits, apply bumps and rounded edges; returns distance, normal, surface, group, (s, t).

        `under` (in place): for beams that pass under a slot's rounded ceiling edge, the distance at which they
        are just below the ceiling (inf for the others); the caller casts them on from there.
        """
        p = o_s + d_s * t[:, None]
        g = box_grp[box].astype(np.int16)
        du = self.lean_uv[g, 0]
        dv = self.lean_uv[g, 1]
        h = self.group_h_m
        z0 = g * h
        z1 = z0 + h
        gh = self.gap_height_m[g]
        u_rel = p[:, 0] - du
        v_rel = p[:, 1] - dv
        go, gw = self.gap_offset_m, self.gap_width_m
        eps = 1e-7
        nu, nv, nw = n_loc[:, 0], n_loc[:, 1], n_loc[:, 2]
        front = (nu < -0.5) & (np.abs(u_rel) < eps * 10 + 1e-9)
        side = (nv < -0.5) & (np.abs(v_rel) < 1e-8)
        top = nw > 0.5
        # The top of group g is the floor of group g+1's slot where that slot is.
        top_g = n_levels - 1
        above = np.minimum(g + 1, self.n_groups)
        in_next_slot = (
            top
            & (g < top_g)
            & (p[:, 0] - self.lean_uv[above, 0] < self.gap_depth_m)
            & (p[:, 1] - self.lean_uv[above, 1] > go)
            & (p[:, 1] - self.lean_uv[above, 1] < go + gw)
        )
        surf = np.full(p.shape[0], SURF_BACK, dtype=np.int8)
        surf[front] = SURF_FRONT
        surf[side] = SURF_SIDE
        surf[top & ~in_next_slot] = SURF_TOP
        slot = ~(front | side | top) & ~((nu > 0.5) | ((nv > 0.5) & (v_rel > self.group_w_m - 1e-6)))
        slot |= in_next_slot
        surf[slot & ~front & ~side] = SURF_SLOT
        st = np.zeros((p.shape[0], 2))
        st[front] = np.stack([v_rel[front], p[front, 2]], axis=1)
        st[side] = np.stack([u_rel[side], p[side, 2]], axis=1)
        tm = surf == SURF_TOP
        st[tm] = np.stack([u_rel[tm], v_rel[tm]], axis=1)
        sl = surf == SURF_SLOT
        st[sl] = np.stack([p[sl, 1] - dv[sl], p[sl, 2] + p[sl, 0]], axis=1)
        if not detail or (self.roughness_m <= 0 and self.edge_round_m <= 0):
            return t, n_loc, surf, g, st

        n_out = n_loc.copy()
        disp = np.zeros(p.shape[0])  # inward displacement along -normal, m
        r = self.edge_round_m
        for code, fidx in ((SURF_FRONT, 0), (SURF_SIDE, 1), (SURF_TOP, 2)):
            m = np.nonzero(surf == code)[0]
            if not m.size:
                continue
            gm = g[m]
            hb, grad = self._bump(gm, np.full(m.size, fidx), st[m])
            # Tangent axes of the face coordinates (s, t) in the stack frame.
            if code == SURF_FRONT:
                ts, tt, nf = np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])
            elif code == SURF_SIDE:
                ts, tt, nf = np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0])
            else:
                ts, tt, nf = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
            nb = nf[None] - grad[:, 0:1] * ts[None] - grad[:, 1:2] * tt[None]
            disp[m] -= hb  # bumps stick out
            if r > 0:
                # Distances to the face's convex edges and the outward normal of the face across each edge.
                rr = r * (1.0 + 0.3 * hb / max(self.roughness_m, 1e-9))  # frayed: radius varies with the bumps
                edges: list[tuple[FloatArray, FloatArray]] = []
                um, vm, wm = u_rel[m], v_rel[m], p[m, 2]
                z0m, z1m, ghm = z0[m], z1[m], gh[m]
                if code == SURF_FRONT:
                    in_slot_v = (vm > go) & (vm < go + gw) & (gm > 0)
                    bottom = np.where(in_slot_v, wm - (z0m + ghm), wm - z0m)
                    edges.append((vm, np.array([0, -1.0, 0])))
                    edges.append((z1m - wm, np.array([0, 0, 1.0])))
                    edges.append((bottom, np.array([0, 0, -1.0])))
                    below_ceiling = (wm < z0m + ghm) & (gm > 0)
                    edges.append((np.where(below_ceiling & (vm <= go), go - vm, 1.0), np.array([0, 1.0, 0])))
                    edges.append((np.where(below_ceiling & (vm >= go + gw), vm - go - gw, 1.0), np.array([0, -1.0, 0])))
                elif code == SURF_SIDE:
                    edges.append((um, np.array([-1.0, 0, 0])))
                    edges.append((z1m - wm, np.array([0, 0, 1.0])))
                    edges.append((wm - z0m, np.array([0, 0, -1.0])))
                else:
                    edges.append((um, np.array([-1.0, 0, 0])))
                    edges.append((vm, np.array([0, -1.0, 0])))
                a2 = np.zeros(m.size)
                n_edge = np.zeros((m.size, 3))
                for s_k, n_k in edges:
                    a_k = np.clip(rr - s_k, 0.0, None)
                    a2 += a_k**2
                    n_edge += (a_k / rr)[:, None] * n_k[None]
                a2 = np.minimum(a2, rr**2)
                disp[m] += rr - np.sqrt(rr**2 - a2)
                nb = nb * (np.sqrt(rr**2 - a2) / rr)[:, None] + n_edge
            n_out[m] = nb / np.linalg.norm(nb, axis=1, keepdims=True)
        cos_inc = np.abs(np.sum(d_s * n_loc, axis=1))
        dt = disp / np.maximum(cos_inc, 0.2)
        dt = np.clip(dt, -3 * max(self.roughness_m, 1e-4), 3 * max(r, 1e-4))
        t_out = np.maximum(t + dt, 0.0)
        if r > 0:
            self._ceiling_arc(p, d_s, t, surf, g, z0 + gh, v_rel, t_out, n_out, under)
            lower_face = (surf == SURF_FRONT) & (g < top_g) & (z1 - p[:, 2] < r)
            lower_face &= (p[:, 1] - self.lean_uv[above, 1] > go) & (p[:, 1] - self.lean_uv[above, 1] < go + gw)
            floor_front = (surf == SURF_SLOT) & (nw > 0.5) & (u_rel < r)
            self._floor_arc(p, d_s, t, lower_face | floor_front, du, z1.astype(np.float64), t_out, n_out)
            self._end_arcs(p, d_s, t, surf, g, n_loc, u_rel, v_rel, z0.astype(np.float64), z0 + gh, t_out, n_out, under)
        return t_out, n_out, surf, g, st

    def _floor_arc(
        self,
        p: FloatArray,
        d_s: FloatArray,
        t: FloatArray,
        rows_mask: NDArray[np.bool_],
        face_u: FloatArray,
        top_w: FloatArray,
        t_out: FloatArray,
        n_out: FloatArray,
    ) -> None:
        """The slot floor's front edge (the lower group's top-front edge under a slot) as an exact arc (in place).

        The edge is convex seen from the head, so a beam that meets the sharp box's face or floor within r of the
        edge goes on through the material the rounding removed and meets the arc: in the plane across the edge
        (depth u, height w) the arc's centre is r behind the face and r below the top. Pushing the hit along the
        ray by the local recess (the other edges) puts these spots below the arc where it is steep, and a radius
        fitted to them comes out 15-25 % large.
        """
        r = self.edge_round_m
        rows = np.nonzero(rows_mask)[0]
        if not rows.size:
            return
        cu = p[rows, 0] - (face_u[rows] + r)  # sharp hit minus the arc's centre: depth, height
        cw = p[rows, 2] - (top_w[rows] - r)
        du, dw = d_s[rows, 0], d_s[rows, 2]
        lam = np.maximum(_circle_entry(cu, cw, du, dw, r)[0], 0.0)
        t_out[rows] = t[rows] + lam
        nu, nw = (cu + lam * du) / r, (cw + lam * dw) / r
        n = np.stack([nu, np.zeros_like(nu), nw], axis=1)
        n_out[rows] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def _end_arcs(
        self,
        p: FloatArray,
        d_s: FloatArray,
        t: FloatArray,
        surf: NDArray[np.int8],
        g: NDArray[np.int16],
        n_loc: FloatArray,
        u_rel: FloatArray,
        v_rel: FloatArray,
        floor_w: FloatArray,
        ceiling: FloatArray,
        t_out: FloatArray,
        n_out: FloatArray,
        under: FloatArray,
    ) -> None:
        """The slot's two vertical end edges (the upper group's face turning into the slot's end walls) as exact
        arcs (in place).

        In the plane across such an edge (depth u, along the face v) the arc's centre is r behind the face and r
        inside the material beside the slot. A beam whose sharp hit is on the face within r of the edge, or on the
        end wall within r of the face, goes on through the material the rounding removed. Travelling toward the
        material beside the slot it meets the arc; travelling away from it (toward the slot's other end) it
        either meets the arc or passes beside it into the slot: a beam of lateral slope k (along v per depth)
        crossing the face less than r (1 + k - sqrt(1 + k^2)) outside the end goes in (`under[i]` = its distance
        to just inside the end wall's plane, for a second cast), as at the ceiling edge (`_ceiling_arc`). Pushing
        those face hits along the ray by the local recess (the other edges) kept them on the face: the slot's
        ends looked 2 mm outside the true ones where the arc puts them 6-7 mm (r = 10 mm, slopes 1.2-1.6).
        """
        r = self.edge_round_m
        go, gw = self.gap_offset_m, self.gap_width_m
        w = p[:, 2]
        slotted = (g > 0) & (w >= floor_w) & (w < ceiling)
        front = surf == SURF_FRONT
        wall_hit = (surf == SURF_SLOT) & (u_rel < r)
        du_all, dv_all = d_s[:, 0], d_s[:, 1]
        # (the end's v, the side of it the material is on: -1 left of the slot, +1 right of it)
        for v_end, side in ((go, -1.0), (go + gw, 1.0)):
            on_face = front & (side * (v_rel - v_end) >= 0) & (side * (v_rel - v_end) < r)
            on_wall = wall_hit & (side * n_loc[:, 1] < -0.5) & (np.abs(v_rel - v_end) < 1e-6)
            rows = np.nonzero(slotted & (on_face | on_wall) & (du_all > 1e-9))[0]
            if not rows.size:
                continue
            cu = u_rel[rows] - r  # sharp hit minus the arc's centre: depth, along the face
            cv = v_rel[rows] - (v_end + side * r)
            du, dv = du_all[rows], dv_all[rows]
            lam, disc = _circle_entry(cu, cv, du, dv, r)
            meets = (disc >= 0.0) & (lam >= -1e-12)
            # A beam that misses the arc leaves the removed material through the end wall's plane into the slot
            # (it can only travel away from the material); one that would be under the floor there meets the
            # lower group's edges first: those keep the push along the ray.
            lam_in = (v_end - side * 1e-6 - v_rel[rows]) / np.where(meets | (np.abs(dv) < 1e-12), 1.0, dv)
            w_in = w[rows] + lam_in * d_s[rows, 2]
            goes_in = ~meets & (w_in > floor_w[rows] + 1e-6) & (w_in < ceiling[rows] - 1e-6)
            under[rows[goes_in]] = t[rows[goes_in]] + lam_in[goes_in]
            hit = rows[meets]
            lam = np.maximum(lam[meets], 0.0)
            t_out[hit] = t[hit] + lam
            nu, nv = (cu[meets] + lam * du[meets]) / r, (cv[meets] + lam * dv[meets]) / r
            n_out[hit] = np.stack([nu, nv, np.zeros_like(nu)], axis=1)

    def _ceiling_arc(
        self,
        p: FloatArray,
        d_s: FloatArray,
        t: FloatArray,
        surf: NDArray[np.int8],
        g: NDArray[np.int16],
        ceiling: FloatArray,
        v_rel: FloatArray,
        t_out: FloatArray,
        n_out: FloatArray,
        under: FloatArray,
    ) -> None:
        """The slot's ceiling edge as an exact arc: beams that pass under it go on into the slot (in place).

        Pushing a face hit inward along its ray (the other edges) is wrong at this one: seen from a head above
        the stack the edge is concave, the face turning into the upper group's underside, which faces down. In
        the plane across the edge (depth u into the stack, height w) the arc's centre is r deep and r above the
        ceiling; a beam of slope k (drop per depth) that crosses the face less than r (1 + k - sqrt(1 + k^2))
        above the ceiling passes under it (`under[i]` = its distance to just below the ceiling, for a second
        cast), a beam higher up meets the arc where the circle says (`t_out`, `n_out`).
        """
        r = self.edge_round_m
        go, gw = self.gap_offset_m, self.gap_width_m
        fm = np.nonzero(surf == SURF_FRONT)[0]
        if not fm.size:
            return
        s_up = p[fm, 2] - ceiling[fm]
        du, dw = d_s[fm, 0], d_s[fm, 2]
        zone = (v_rel[fm] > go) & (v_rel[fm] < go + gw) & (g[fm] > 0) & (s_up >= 0) & (s_up < r) & (du > 1e-9)
        zone &= dw < 0
        if not zone.any():
            return
        k = -dw / np.where(zone, du, 1.0)
        goes_under = zone & (s_up < r * (1.0 + k - np.sqrt(1.0 + k * k)))
        rows = fm[goes_under]
        under[rows] = t[rows] + (s_up[goes_under] + 1e-6) / (-dw[goes_under])
        hit = zone & ~goes_under
        if hit.any():
            cu = -r * np.ones(int(hit.sum()))  # face hit minus the arc's centre: depth, height
            cw = s_up[hit] - r
            lam = np.maximum(_circle_entry(cu, cw, du[hit], dw[hit], r)[0], 0.0)
            rows = fm[hit]
            t_out[rows] = t[rows] + lam
            nu, nw = (cu + lam * du[hit]) / r, (cw + lam * dw[hit]) / r
            n_out[rows] = np.stack([nu, np.zeros_like(nu), nw], axis=1)
