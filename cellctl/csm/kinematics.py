"""UR e-Series kinematics from the nominal DH tables, and pose conversions.

Frames: `base` is the robot base frame (z up), which is also the "nominal world frame" of camera-space
manipulation. Poses are 4x4 homogeneous matrices (`T_base_flange`) or UR pose vectors
[x, y, z, rx, ry, rz] with an axis-angle rotation vector, as the controller reports them.

Standard DH convention, as Universal Robots publishes it: T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_HALF_PI = math.pi / 2


@dataclass(frozen=True)
class DhParams:
    """Denavit-Hartenberg table of a 6-axis arm, plus its joint limits.

    `theta_offset_rad` is added to the joint angle (zero for the nominal tables; the twin's true kinematics
    use it for joint zero-offset errors).
    """

    model: str
    a_m: tuple[float, ...]
    d_m: tuple[float, ...]
    alpha_rad: tuple[float, ...]
    theta_offset_rad: tuple[float, ...] = (0.0,) * 6
    max_speed_rps: tuple[float, ...] = (math.pi,) * 6
    max_accel_rps2: tuple[float, ...] = (40.0,) * 6
    q_limit_rad: float = 2 * math.pi
    reach_m: float = 1.3
    extra: dict[str, float] = field(default_factory=dict, compare=False)


def _deg(x: float) -> float:
    return math.radians(x)


DH_TABLES: dict[str, DhParams] = {
    "ur5e": DhParams(
        "ur5e",
        a_m=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
        d_m=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
        alpha_rad=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        max_speed_rps=(_deg(180),) * 6,
        reach_m=0.85,
    ),
    "ur10e": DhParams(
        "ur10e",
        a_m=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0),
        d_m=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
        alpha_rad=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        max_speed_rps=(_deg(120), _deg(120), _deg(180), _deg(180), _deg(180), _deg(180)),
        reach_m=1.3,
    ),
    "ur16e": DhParams(
        "ur16e",
        a_m=(0.0, -0.4784, -0.36, 0.0, 0.0, 0.0),
        d_m=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
        alpha_rad=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        max_speed_rps=(_deg(120), _deg(120), _deg(180), _deg(180), _deg(180), _deg(180)),
        reach_m=0.9,
    ),
    "ur20": DhParams(
        "ur20",
        a_m=(0.0, -0.8620, -0.7287, 0.0, 0.0, 0.0),
        d_m=(0.2363, 0.0, 0.0, 0.2010, 0.1593, 0.1543),
        alpha_rad=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0),
        max_speed_rps=(_deg(120), _deg(120), _deg(150), _deg(210), _deg(210), _deg(210)),
        reach_m=1.75,
    ),
}


def dh_for(model: str) -> DhParams:
    """The nominal DH table of a UR model.

    Raises:
        ValueError: unknown model; the message lists the known ones.
    """
    try:
        return DH_TABLES[model.lower()]
    except KeyError:
        raise ValueError(f"unknown robot model {model!r}; known: {', '.join(sorted(DH_TABLES))}") from None


def perturbed(dh: DhParams, rng: np.random.Generator, length_sigma_m: float, angle_sigma_rad: float) -> DhParams:
    """A DH table with Gaussian errors on every length and angle: the twin's "true" robot.

    Lengths (a, d) get `length_sigma_m`; link twists (alpha) and joint zero offsets get `angle_sigma_rad`.
    """
    return replace(
        dh,
        a_m=tuple(v + (rng.normal(0, length_sigma_m) if v != 0.0 or i > 0 else 0.0) for i, v in enumerate(dh.a_m)),
        d_m=tuple(v + rng.normal(0, length_sigma_m) for v in dh.d_m),
        alpha_rad=tuple(v + rng.normal(0, angle_sigma_rad) for v in dh.alpha_rad),
        theta_offset_rad=tuple(v + rng.normal(0, angle_sigma_rad) for v in dh.theta_offset_rad),
    )


def _dh_matrix(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward_all(dh: DhParams, q: FloatArray) -> list[FloatArray]:
    """Base-to-link transforms T_base_i for i = 1..6 (the last one is the flange)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q must have 6 joint angles, got shape {q.shape}")
    out: list[FloatArray] = []
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh_matrix(q[i] + dh.theta_offset_rad[i], dh.d_m[i], dh.a_m[i], dh.alpha_rad[i])
        out.append(T)
    return out


def forward(dh: DhParams, q: FloatArray, T_flange_tool: FloatArray | None = None) -> FloatArray:
    """T_base_flange (or T_base_tool when `T_flange_tool` is given) for joint angles q, rad."""
    T = forward_all(dh, q)[-1]
    return T if T_flange_tool is None else T @ T_flange_tool


def forward_points(dh: DhParams, q: FloatArray, pts_flange: FloatArray) -> FloatArray:
    """Points given in the flange frame (N, 3), expressed in the base frame (N, 3)."""
    T = forward(dh, q)
    pts = np.atleast_2d(np.asarray(pts_flange, dtype=float))
    return pts @ T[:3, :3].T + T[:3, 3]


# --- rotations and poses --------------------------------------------------------------------------------------


def rotvec_to_matrix(rv: FloatArray) -> FloatArray:
    """Rodrigues: axis-angle vector (rad) to a 3x3 rotation matrix."""
    rv = np.asarray(rv, dtype=float)
    theta = float(np.linalg.norm(rv))
    if theta < 1e-12:
        return np.eye(3)
    k = rv / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * (K @ K)


def matrix_to_rotvec(R: FloatArray) -> FloatArray:
    """3x3 rotation matrix to an axis-angle vector with angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    cos_t = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    theta = math.acos(cos_t)
    if theta < 1e-9:
        return np.zeros(3)
    if math.pi - theta < 1e-6:
        # Near 180 degrees the antisymmetric part vanishes; take the axis from the symmetric part.
        M = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(M)))
        axis = M[:, i] / math.sqrt(max(M[i, i], 1e-15))
        return axis / np.linalg.norm(axis) * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * math.sin(theta))
    return w * theta


def pose_to_matrix(pose: FloatArray) -> FloatArray:
    """UR pose vector [x, y, z, rx, ry, rz] (m, axis-angle rad) to a 4x4 matrix."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (6,):
        raise ValueError(f"pose must have 6 elements, got shape {pose.shape}")
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(pose[3:])
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: FloatArray) -> FloatArray:
    """4x4 matrix to a UR pose vector [x, y, z, rx, ry, rz]."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Roll-pitch-yaw (fixed axes x, y, z; R = Rz(yaw) Ry(pitch) Rx(roll)) to a 3x3 rotation."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(R: FloatArray) -> FloatArray:
    """3x3 rotation to roll-pitch-yaw (inverse of `rpy_to_matrix`)."""
    R = np.asarray(R, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw])


def transform(position_m: FloatArray, rpy_rad: FloatArray = (0.0, 0.0, 0.0)) -> FloatArray:  # type: ignore[assignment]
    """A 4x4 transform from a position and roll-pitch-yaw angles."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(*[float(v) for v in rpy_rad])
    T[:3, 3] = np.asarray(position_m, dtype=float)
    return T


def invert(T: FloatArray) -> FloatArray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out
