"""Motion math of the UR controller emulator: trapezoidal profiles, trajectories, Jacobian and IK.

Pure functions and small stateful trajectory objects stepped by the emulator's 2 ms cycle. Time here is
controller ("cell") time; the emulator scales it by `speed` before it steps a trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.csm import kinematics
from cellctl.csm.kinematics import DhParams, FloatArray

# --- trapezoidal profile ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trapezoid:
    """A rest-to-rest trapezoidal (or triangular) velocity profile over a distance.

    Attributes:
        distance: path length (>= 0) in the profile's own unit (rad, m, or 1 for a normalised path).
        v_max: cruise speed actually reached (lower than the limit for a triangular profile).
        accel: acceleration and deceleration magnitude.
        t_accel_s: duration of the acceleration (and of the deceleration) phase.
        duration_s: total duration.
    """

    distance: float
    v_max: float
    accel: float
    t_accel_s: float
    duration_s: float

    def position(self, t_s: float) -> float:
        """Distance covered at time t (clamped to [0, duration])."""
        if self.duration_s <= 0.0:
            return self.distance
        t = min(max(t_s, 0.0), self.duration_s)
        ta, a, v = self.t_accel_s, self.accel, self.v_max
        if t < ta:
            return 0.5 * a * t * t
        d_acc = 0.5 * a * ta * ta
        t_cruise = self.duration_s - 2 * ta
        if t < ta + t_cruise:
            return d_acc + v * (t - ta)
        td = self.duration_s - t
        return self.distance - 0.5 * a * td * td

    def velocity(self, t_s: float) -> float:
        """Speed at time t."""
        if self.duration_s <= 0.0 or t_s <= 0.0 or t_s >= self.duration_s:
            return 0.0
        ta = self.t_accel_s
        if t_s < ta:
            return self.accel * t_s
        if t_s > self.duration_s - ta:
            return self.accel * (self.duration_s - t_s)
        return self.v_max


def trapezoid(distance: float, v_limit: float, a_limit: float) -> Trapezoid:
    """The fastest rest-to-rest profile over `distance` with speed and acceleration limits.

    Triangular when the distance is too short to reach `v_limit`: the peak speed is sqrt(a d).

    Raises:
        ValueError: non-positive limits or a negative distance.
    """
    if v_limit <= 0.0 or a_limit <= 0.0 or not (math.isfinite(v_limit) and math.isfinite(a_limit)):
        raise ValueError(f"speed and acceleration limits must be positive, got v={v_limit}, a={a_limit}")
    if distance < 0.0 or not math.isfinite(distance):
        raise ValueError(f"distance must be >= 0, got {distance}")
    if distance == 0.0:
        return Trapezoid(0.0, 0.0, a_limit, 0.0, 0.0)
    if v_limit * v_limit / a_limit >= distance:  # triangular: accelerate half way, decelerate back
        v = math.sqrt(a_limit * distance)
        ta = v / a_limit
        return Trapezoid(distance, v, a_limit, ta, 2 * ta)
    ta = v_limit / a_limit
    return Trapezoid(distance, v_limit, a_limit, ta, distance / v_limit + ta)


def joint_move_profile(q0: FloatArray, q1: FloatArray, speed_rps: float, accel_rps2: float, dh: DhParams) -> Trapezoid:
    """Synchronised joint move: one normalised profile s in [0, 1] that all joints follow.

    Every joint j moves dq_j * s(t); its speed |dq_j| s' must stay under min(speed, max_speed_j) and its
    acceleration under min(accel, max_accel_j), so the normalised limits are the tightest ratio over joints
    (the leading axis runs at the commanded speed, as in URScript `movej`).
    """
    dq = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    if float(dq.max(initial=0.0)) < 1e-12:
        return trapezoid(0.0, 1.0, 1.0)
    v_lim = np.minimum(speed_rps, np.asarray(dh.max_speed_rps))
    a_lim = np.minimum(accel_rps2, np.asarray(dh.max_accel_rps2))
    moving = dq > 1e-12
    vs = float(np.min(v_lim[moving] / dq[moving]))
    as_ = float(np.min(a_lim[moving] / dq[moving]))
    return trapezoid(1.0, vs, as_)


def joint_move_duration_s(q0: FloatArray, q1: FloatArray, speed_rps: float, accel_rps2: float, dh: DhParams) -> float:
    """Duration (controller time) of a `movej` between two joint vectors."""
    return joint_move_profile(q0, q1, speed_rps, accel_rps2, dh).duration_s


def linear_move_profile(pose0: FloatArray, pose1: FloatArray, speed_mps: float, accel_mps2: float) -> Trapezoid:
    """Normalised profile of a `movel`: translation at the commanded tool speed; pure rotations in rad/s."""
    T0 = kinematics.pose_to_matrix(pose0)
    T1 = kinematics.pose_to_matrix(pose1)
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    if dist < 1e-7:
        dist = float(np.linalg.norm(kinematics.matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3])))
    if dist < 1e-12:
        return trapezoid(0.0, 1.0, 1.0)
    return trapezoid(1.0, speed_mps / dist, accel_mps2 / dist)


def linear_move_duration_s(pose0: FloatArray, pose1: FloatArray, speed_mps: float, accel_mps2: float) -> float:
    """Duration (controller time) of a `movel` between two TCP poses."""
    return linear_move_profile(pose0, pose1, speed_mps, accel_mps2).duration_s


# --- Jacobian and inverse kinematics ----------------------------------------------------------------------------


def jacobian(dh: DhParams, q: FloatArray, T_flange_tool: FloatArray | None = None) -> FloatArray:
    """Geometric Jacobian (6, 6) of the tool point: rows vx, vy, vz, wx, wy, wz in the base frame."""
    Ts = kinematics.forward_all(dh, q)
    T_end = Ts[-1] if T_flange_tool is None else Ts[-1] @ T_flange_tool
    # joint i turns about z of frame i-1 (base z for joint 1), through that frame's origin
    z = np.empty((6, 3))
    o = np.empty((6, 3))
    z[0], o[0] = (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)
    for i in range(5):
        z[i + 1] = Ts[i][:3, 2]
        o[i + 1] = Ts[i][:3, 3]
    J = np.empty((6, 6))
    J[:3] = np.cross(z, T_end[:3, 3] - o).T
    J[3:] = z.T
    return J


def pose_error(T_current: FloatArray, T_target: FloatArray) -> FloatArray:
    """6-vector error (position, rotation vector) from current to target, in the base frame."""
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T_current[:3, 3]
    e[3:] = kinematics.matrix_to_rotvec(T_target[:3, :3] @ T_current[:3, :3].T)
    return e


def ik_dls(
    dh: DhParams,
    T_base_tool: FloatArray,
    q_seed: FloatArray,
    T_flange_tool: FloatArray | None = None,
    *,
    max_iter: int = 200,
    tol_pos_m: float = 1e-10,
    tol_rot_rad: float = 1e-10,
    damping: float = 1e-4,
    max_step_rad: float = 0.3,
) -> FloatArray | None:
    """Damped-least-squares IK from a seed: the joint solution of T_base_tool nearest the seed, or None.

    dq = J^T (J J^T + lambda^2 I)^-1 e, with the step clipped so that far seeds do not jump between
    branches; converges quadratically near the solution (lambda is tiny).
    """
    q = np.array(q_seed, dtype=float)
    target = np.asarray(T_base_tool, dtype=float)
    lam2 = damping * damping
    for _ in range(max_iter):
        e = pose_error(kinematics.forward(dh, q, T_flange_tool), target)
        if float(np.linalg.norm(e[:3])) <= tol_pos_m and float(np.linalg.norm(e[3:])) <= tol_rot_rad:
            return q
        J = jacobian(dh, q, T_flange_tool)
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
        n = float(np.max(np.abs(dq)))
        if n > max_step_rad:
            dq *= max_step_rad / n
        q = q + dq
    e = pose_error(kinematics.forward(dh, q, T_flange_tool), target)
    # The tolerances the client asks for (1e-10) are below what float arithmetic reaches on some poses:
    # accept a solution within 1e-9 m / rad after the iterations.
    if float(np.linalg.norm(e[:3])) <= max(tol_pos_m, 1e-9) and float(np.linalg.norm(e[3:])) <= max(tol_rot_rad, 1e-9):
        return q
    return None


def inverse_kinematics(
    dh: DhParams, T_base_tool: FloatArray, q_near: FloatArray, T_flange_tool: FloatArray | None = None
) -> FloatArray | None:
    """Joint angles reaching T_base_tool within the joint limits, nearest `q_near`; None when no solution.

    Uses `cellctl.csm.kinematics.inverse(dh, T_base_flange, q_seed)` when that analytic solver exists (the
    CSM engineer adds it), polished by DLS; else DLS alone from the seed. A solution past a joint limit (the
    elbow beyond +-pi, `DhParams.q_limits_rad`) is no solution, as for the controller's `get_inverse_kin`.
    """
    analytic = getattr(kinematics, "inverse", None)
    seed = np.asarray(q_near, dtype=float)
    if analytic is not None:
        T_flange = T_base_tool if T_flange_tool is None else T_base_tool @ kinematics.invert(T_flange_tool)
        try:
            q_a = analytic(dh, T_flange, seed)
        except Exception:  # no analytic solution (or an API we do not know): fall back on DLS
            q_a = None
        if q_a is not None:
            q_a = np.asarray(q_a, dtype=float)
            if q_a.shape == (6,) and np.all(np.isfinite(q_a)):
                polished = ik_dls(dh, T_base_tool, q_a, T_flange_tool, max_iter=20)
                if polished is not None and kinematics.within_limits(dh, polished):
                    return polished
    q = ik_dls(dh, T_base_tool, seed, T_flange_tool)
    return q if q is not None and kinematics.within_limits(dh, q) else None


# --- trajectories stepped by the controller cycle -----------------------------------------------------------------


class Motion:
    """A motion the emulated controller executes; `step` advances it by dt (controller time)."""

    kind = "motion"
    done = False
    failed = False

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """New (q, qd) after dt."""
        raise NotImplementedError


class JointMove(Motion):
    """`movej`: synchronised trapezoid in joint space."""

    kind = "movej"

    def __init__(self, q0: FloatArray, q1: FloatArray, speed_rps: float, accel_rps2: float, dh: DhParams) -> None:
        self.q0 = np.asarray(q0, float).copy()
        self.q1 = np.asarray(q1, float).copy()
        self.profile = joint_move_profile(self.q0, self.q1, speed_rps, accel_rps2, dh)
        self.t_s = 0.0

    @property
    def duration_s(self) -> float:
        """Planned duration, controller time."""
        return self.profile.duration_s

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Advance along the profile."""
        self.t_s += dt_s
        dq = self.q1 - self.q0
        if self.t_s >= self.profile.duration_s:
            self.done = True
            return self.q1.copy(), np.zeros(6)
        return self.q0 + dq * self.profile.position(self.t_s), dq * self.profile.velocity(self.t_s)


def pose_on_line(T0: FloatArray, T1: FloatArray, rv: FloatArray, s: float) -> FloatArray:
    """The tool pose at path parameter s of a movel from T0 to T1 (position linear, orientation turned by s x rv,
    rv the rotation vector of T0's rotation to T1's in T0's frame)."""
    T = np.eye(4)
    T[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
    T[:3, :3] = T0[:3, :3] @ kinematics.rotvec_to_matrix(s * rv)
    return T


class LinearMove(Motion):
    """`movel`: the TCP moves on a straight line (orientation slerped), IK each cycle from the last q."""

    kind = "movel"

    def __init__(
        self,
        q0: FloatArray,
        pose1: FloatArray,
        speed_mps: float,
        accel_mps2: float,
        dh: DhParams,
        T_flange_tool: FloatArray,
    ) -> None:
        self.dh = dh
        self.T_ft = T_flange_tool
        self.T0 = kinematics.forward(dh, q0, T_flange_tool)
        self.T1 = kinematics.pose_to_matrix(pose1)
        self.rv = kinematics.matrix_to_rotvec(self.T0[:3, :3].T @ self.T1[:3, :3])
        self.profile = linear_move_profile(kinematics.matrix_to_pose(self.T0), pose1, speed_mps, accel_mps2)
        self.t_s = 0.0
        self.q_goal: FloatArray | None = None

    @property
    def duration_s(self) -> float:
        """Planned duration, controller time."""
        return self.profile.duration_s

    def _pose_at(self, s: float) -> FloatArray:
        return pose_on_line(self.T0, self.T1, self.rv, s)

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Advance along the line; fails (stops in place) when IK loses the path."""
        self.t_s += dt_s
        s = self.profile.position(self.t_s) if self.profile.duration_s > 0 else 1.0
        final = self.t_s >= self.profile.duration_s
        # on the way: 0.1 um is far below what anyone measures and takes one Newton step; the end is exact
        tol = 1e-10 if final else 1e-7
        q_new = ik_dls(self.dh, self._pose_at(s), q, self.T_ft, max_iter=30, tol_pos_m=tol, tol_rot_rad=tol)
        if q_new is None or float(np.max(np.abs(q_new - q))) > 0.5:
            self.failed = True
            self.done = True
            return q.copy(), np.zeros(6)
        if self.t_s >= self.profile.duration_s:
            self.done = True
            return q_new, np.zeros(6)
        return q_new, (q_new - q) / dt_s


class Decelerate(Motion):
    """`stopj`/`stopl`/protective ramp: joint speeds fall linearly to zero, direction kept."""

    kind = "stop"

    def __init__(self, qd0: FloatArray, duration_s: float) -> None:
        self.qd0 = np.asarray(qd0, float).copy()
        self.T = max(duration_s, 0.0)
        self.t_s = 0.0

    @classmethod
    def joint(cls, qd0: FloatArray, decel_rps2: float) -> Decelerate:
        """Leading axis decelerates at `decel_rps2`."""
        peak = float(np.max(np.abs(qd0), initial=0.0))
        return cls(qd0, peak / decel_rps2 if decel_rps2 > 0 else 0.0)

    @classmethod
    def linear(cls, qd0: FloatArray, tcp_speed_mps: float, decel_mps2: float) -> Decelerate:
        """The TCP decelerates at `decel_mps2`."""
        return cls(qd0, tcp_speed_mps / decel_mps2 if decel_mps2 > 0 else 0.0)

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Integrate the linearly falling speed exactly over the step."""
        t0 = self.t_s
        t1 = min(t0 + dt_s, self.T)
        self.t_s += dt_s
        if self.T <= 0.0 or t0 >= self.T:
            self.done = True
            return q.copy(), np.zeros(6)
        # speed factor f(t) = 1 - t/T; integral over [t0, t1]
        integral = (t1 - t0) - (t1 * t1 - t0 * t0) / (2 * self.T)
        q_new = q + self.qd0 * integral
        if t1 >= self.T:
            self.done = True
            return q_new, np.zeros(6)
        return q_new, self.qd0 * (1 - t1 / self.T)


class JointVelocity(Motion):
    """`speedj` / `speedl` / `servoj` style tracking: ramp toward a joint velocity, bounded by limits."""

    kind = "velocity"

    def __init__(self, dh: DhParams, accel_rps2: float, time_s: float = 0.0) -> None:
        self.dh = dh
        self.accel = max(accel_rps2, 1e-6)
        self.time_s = time_s
        self.t_s = 0.0
        self.target_qd = np.zeros(6)

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Move qd toward target_qd by at most accel*dt (leading axis), clamp to joint speed limits."""
        self.t_s += dt_s
        target = self.target_qd if (self.time_s <= 0 or self.t_s <= self.time_s) else np.zeros(6)
        diff = target - qd
        peak = float(np.max(np.abs(diff), initial=0.0))
        max_change = self.accel * dt_s
        qd_new = target.copy() if peak <= max_change else qd + diff * (max_change / peak)
        vmax = np.asarray(self.dh.max_speed_rps)
        qd_new = np.clip(qd_new, -vmax, vmax)
        return q + 0.5 * (qd + qd_new) * dt_s, qd_new


class ServoJoint(Motion):
    """`servoj`: reach the latest target q in `time_s`, speed-limited per joint."""

    kind = "servoj"

    def __init__(self, dh: DhParams) -> None:
        self.dh = dh
        self.target = np.zeros(6)
        self.remaining_s = 0.0

    def retarget(self, q_target: FloatArray, time_s: float) -> None:
        """New set point."""
        self.target = np.asarray(q_target, float).copy()
        self.remaining_s = max(time_s, 0.0)

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Close a fraction dt/remaining of the distance to the set point."""
        frac = 1.0 if self.remaining_s <= dt_s else dt_s / self.remaining_s
        self.remaining_s = max(self.remaining_s - dt_s, 0.0)
        dq = (self.target - q) * frac
        vmax = np.asarray(self.dh.max_speed_rps) * dt_s
        dq = np.clip(dq, -vmax, vmax)
        return q + dq, dq / dt_s


# --- blended paths (`movej` / `movel` lines with a blend radius, run as one motion) -------------------------------
#
# A UR controller blends consecutive moves of a path when a move's blend radius r > 0: once the TCP is within r of
# that move's waypoint it turns into the next move instead of stopping there; the last waypoint (r = 0) is reached
# exactly and stopped at (URScript manual, movej/movel `r`; PolyScope manual, "Blend parameters" / "Blend
# trajectories": blends involving a MoveJ are smooth curves in joint space that stay within the blend radius when
# speed and acceleration give the profile; blends may not overlap). The emulator's blend is a superposition in joint
# space: the next move starts while the current one is still decelerating, and for the overlap the commanded joint
# angles are q_a(t) + q_b(t) - q_waypoint (each move on its own rest-to-rest profile, so the joint speeds stay
# continuous: no stop at the waypoint). The overlap is at most the current move's deceleration and the next move's
# acceleration (so no joint runs faster than the faster of the two moves would: each contributes a falling or rising
# ramp share of its own speed), and as long as the TCP stays within r of the waypoint for all of it (bisected on the
# nominal model when the path is planned). Two blends never overlap: each takes at most a move's acceleration at
# its start and its deceleration at its end. What this does not model: a real controller's exact blend curve and
# timing, and its deceleration before sharp turns (the superposed accelerations of a joint that turns back can reach
# the sum of the two moves' accelerations for the overlap).

BLEND_SAMPLES = 24  # TCP checks per candidate overlap while planning a blend
_LINE_STEP_M = 0.01  # IK walk along a linear segment while planning (the arm's branch followed continuously)


@dataclass(frozen=True)
class PathSegment:
    """One line of an injected path.

    Attributes:
        kind: "movej" or "movel".
        target: joint angles (6,) or a TCP pose [x, y, z, rx, ry, rz] (`is_pose`).
        is_pose: the target is a pose (`p[...]`): a movej goes to its IK nearest the segment's start; a movel to a
            joint target goes to that target's forward kinematics.
        speed, accel: the leading axis's (movej: rad/s, rad/s^2) or the tool's (movel: m/s, m/s^2).
        blend_m: blend radius at this segment's end, m (0: stop there).
    """

    kind: str
    target: FloatArray
    is_pose: bool
    speed: float
    accel: float
    blend_m: float = 0.0


class _Leg:
    """One segment on its own rest-to-rest profile, as joint angles at local time t (planned from its start q)."""

    def __init__(self, seg: PathSegment, q0: FloatArray, dh: DhParams, T_ft: FloatArray) -> None:
        self.kind = seg.kind
        self.dh, self.T_ft = dh, T_ft
        self.q0 = np.asarray(q0, float).copy()
        if seg.kind == "movej":
            if seg.is_pose:
                q1 = inverse_kinematics(dh, kinematics.pose_to_matrix(seg.target), self.q0, T_ft)
                if q1 is None:
                    raise ValueError("movej to a pose without an IK solution")
            else:
                q1 = np.asarray(seg.target, float)
            self.q1 = np.asarray(q1, float).copy()
            self.profile = joint_move_profile(self.q0, self.q1, seg.speed, seg.accel, dh)
            self._table: tuple[FloatArray, FloatArray] | None = None
            return
        self.T0 = kinematics.forward(dh, self.q0, T_ft)
        self.T1 = kinematics.forward(dh, seg.target, T_ft) if not seg.is_pose else kinematics.pose_to_matrix(seg.target)
        self.rv = kinematics.matrix_to_rotvec(self.T0[:3, :3].T @ self.T1[:3, :3])
        self.profile = linear_move_profile(
            kinematics.matrix_to_pose(self.T0), kinematics.matrix_to_pose(self.T1), seg.speed, seg.accel
        )
        # Walk the line (path parameter s) so that its joint angles follow one branch, as the cycle's IK does.
        n = max(2, math.ceil(float(np.linalg.norm(self.T1[:3, 3] - self.T0[:3, 3])) / _LINE_STEP_M) + 1)
        n = max(n, math.ceil(float(np.linalg.norm(self.rv)) / 0.02) + 1)
        ss = np.linspace(0.0, 1.0, n)
        qs = np.empty((n, 6))
        q = self.q0
        for k, s in enumerate(ss):
            q_k = ik_dls(dh, self._pose_at(float(s)), q, T_ft, max_iter=60, tol_pos_m=1e-10, tol_rot_rad=1e-10)
            if q_k is None or float(np.max(np.abs(q_k - q))) > 0.5 or not kinematics.within_limits(dh, q_k):
                raise ValueError(f"movel loses the line at {s:.2f} of the way (IK)")
            qs[k] = q = q_k
        self._table = (ss, qs)
        self.q1 = qs[-1].copy()
        self._seed = self.q0.copy()

    @property
    def duration_s(self) -> float:
        """Rest-to-rest duration, controller time."""
        return self.profile.duration_s

    def _pose_at(self, s: float) -> FloatArray:
        return pose_on_line(self.T0, self.T1, self.rv, s)

    def planned_q(self, t_s: float) -> FloatArray:
        """Joint angles at local time t from the planning table (linear: interpolated on the IK walk)."""
        s = self.profile.position(t_s) if self.profile.duration_s > 0 else 1.0
        if self._table is None:
            return self.q0 + (self.q1 - self.q0) * s
        ss, qs = self._table
        return np.array([np.interp(s, ss, qs[:, j]) for j in range(6)])

    def q_at(self, t_s: float) -> FloatArray | None:
        """Joint angles at local time t for the controller's cycle (linear: exact IK from the last one; None when the
        IK loses the line)."""
        if self._table is None or t_s <= 0.0:
            return self.q0.copy() if t_s <= 0.0 else self.planned_q(t_s)
        if t_s >= self.profile.duration_s:
            return self.q1.copy()
        s = self.profile.position(t_s)
        q = ik_dls(self.dh, self._pose_at(s), self._seed, self.T_ft, max_iter=30, tol_pos_m=1e-7, tol_rot_rad=1e-7)
        if q is None or float(np.max(np.abs(q - self._seed))) > 0.5:
            return None
        self._seed = q
        return q


def blend_overlap_s(a: _Leg, b: _Leg, radius_m: float, dh: DhParams, T_ft: FloatArray) -> float:
    """The longest overlap (s) of leg b's start with leg a's end whose superposed TCP stays within radius_m of their
    common waypoint: at most a's deceleration and b's acceleration; 0 for no blend."""
    if radius_m <= 0.0 or a.duration_s <= 0.0 or b.duration_s <= 0.0:
        return 0.0
    q_wp = a.q1
    x_wp = kinematics.forward(dh, q_wp, T_ft)[:3, 3]
    tau_max = min(a.profile.t_accel_s, b.profile.t_accel_s)

    def worst(tau: float) -> float:
        ts = np.linspace(0.0, tau, BLEND_SAMPLES)
        d = 0.0
        for t in ts:
            q = a.planned_q(a.duration_s - tau + t) + b.planned_q(t) - q_wp
            d = max(d, float(np.linalg.norm(kinematics.forward(dh, q, T_ft)[:3, 3] - x_wp)))
        return d

    if worst(tau_max) <= radius_m:
        return tau_max
    lo, hi = 0.0, tau_max
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        if worst(mid) <= radius_m:
            lo = mid
        else:
            hi = mid
    return lo


class BlendedPath(Motion):
    """A path of movej / movel segments, consecutive ones blended where the first has a blend radius.

    Raises (constructor):
        ValueError: a segment has no IK solution along its way (the controller refuses the path before moving).
    """

    kind = "path"

    def __init__(self, q0: FloatArray, segments: list[PathSegment], dh: DhParams, T_flange_tool: FloatArray) -> None:
        if not segments:
            raise ValueError("empty path")
        self.legs: list[_Leg] = []
        q = np.asarray(q0, float)
        for seg in segments:
            leg = _Leg(seg, q, dh, T_flange_tool)
            self.legs.append(leg)
            q = leg.q1
        # a blend is into the next segment: the last waypoint is stopped at, whatever its r
        pairs = zip(self.legs, self.legs[1:], (seg.blend_m for seg in segments[:-1]), strict=False)
        self.overlaps_s = [blend_overlap_s(a, b, r, dh, T_flange_tool) for a, b, r in pairs]
        self.starts_s = [0.0]
        for leg, tau in zip(self.legs, self.overlaps_s, strict=False):
            self.starts_s.append(self.starts_s[-1] + leg.duration_s - tau)
        self.t_s = 0.0
        self.segment_index = 0
        """The latest segment started (what the async progress register shows)."""
        self._first = 0  # first segment not finished yet

    @property
    def duration_s(self) -> float:
        """Planned duration, controller time (the blends' overlaps taken off the segments' sum)."""
        return self.starts_s[-1] + self.legs[-1].duration_s

    def step(self, q: FloatArray, qd: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Advance along the path: the segments whose time window holds t, superposed about their waypoints."""
        self.t_s += dt_s
        t = self.t_s
        if t >= self.duration_s:
            last = self.legs[-1]
            q_end: FloatArray | None = last.q1
            if last.kind == "movel":  # the end exactly, as a single movel ends
                q_end = ik_dls(last.dh, last.T1, q, last.T_ft, max_iter=30, tol_pos_m=1e-10, tol_rot_rad=1e-10)
                if q_end is None:
                    self.failed = self.done = True
                    return q.copy(), np.zeros(6)
            self.done = True
            self.segment_index = len(self.legs) - 1
            return np.asarray(q_end, float).copy(), np.zeros(6)
        while self._first < len(self.legs) - 1 and t >= self.starts_s[self._first] + self.legs[self._first].duration_s:
            self._first += 1
        q_new = self.legs[self._first].q0.copy()
        for i in range(self._first, len(self.legs)):
            if self.starts_s[i] > t:
                break
            self.segment_index = max(self.segment_index, i)
            q_i = self.legs[i].q_at(t - self.starts_s[i])
            if q_i is None:
                self.failed = self.done = True
                return q.copy(), np.zeros(6)
            q_new += q_i - self.legs[i].q0
        return q_new, (q_new - q) / dt_s
