"""Joint angles that put a tool juncture on a located target, through the nominal kinematics.

CSM locates targets in the nominal world frame: the frame the robot's own (nominal) kinematics define. Commanding
the juncture onto such a target through the same nominal kinematics is what cancels the arm's kinematic errors
near the sampled region (paper 000, section II): the cameras' models were estimated from the nominal positions of
cues at nearby joint angles, so nominal-frame targets are where the true tool goes.

Tool orientation. The approach direction is the flange z axis (the finger blade points along it). The roll about
it is fixed by a reference direction for the flange y axis: by default world +z ("flange y vertical" in the
insertion posture of the BRIEF; the twin's press board sits at flange +y, above the blade); `roll_rad` then
turns the tool about the approach direction from there (right-handed about +z flange).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.csm.kinematics import DhParams, forward, inverse

FloatArray = NDArray[np.float64]

DEFAULT_JUNCTURE_FLANGE_M = (0.0, 0.0, 0.25)  # blade tip centre
DEFAULT_Y_REFERENCE = (0.0, 0.0, 1.0)


def tool_rotation(
    approach: FloatArray, roll_rad: float = 0.0, y_reference: ArrayLike = DEFAULT_Y_REFERENCE
) -> FloatArray:
    """Flange orientation (3x3, columns = flange x, y, z in the world) for an approach direction and roll.

    Args:
        approach: direction the flange z axis points to (need not be unit).
        roll_rad: rotation about the approach direction from the reference orientation, rad.
        y_reference: direction the flange y axis leans toward at zero roll (projected off the approach).

    Raises:
        ValueError: zero approach, or approach parallel to the reference direction.
    """
    z = np.asarray(approach, dtype=float).reshape(3)
    nz = float(np.linalg.norm(z))
    if not math.isfinite(nz) or nz < 1e-12:
        raise ValueError(f"approach direction must be a non-zero vector, got {approach!r}")
    z = z / nz
    ref = np.asarray(y_reference, dtype=float).reshape(3)
    y = ref - (ref @ z) * z
    ny = float(np.linalg.norm(y))
    if ny < 1e-6 * max(1.0, float(np.linalg.norm(ref))):
        raise ValueError("approach direction is parallel to the y reference; give another y_reference")
    y = y / ny
    x = np.cross(y, z)
    R0 = np.column_stack([x, y, z])
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R0 @ Rz


def flange_pose_for_juncture(
    target_m: FloatArray,
    approach: FloatArray,
    *,
    roll_rad: float = 0.0,
    juncture_flange_m: ArrayLike = DEFAULT_JUNCTURE_FLANGE_M,
    y_reference: ArrayLike = DEFAULT_Y_REFERENCE,
) -> FloatArray:
    """T_base_flange (4x4) that puts the juncture (flange-frame point) on the target with that orientation.

    Raises:
        ValueError: non-finite target, or a degenerate approach direction.
    """
    t = np.asarray(target_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(t)):
        raise ValueError(f"target must be 3 finite coordinates, got {target_m!r}")
    R = tool_rotation(approach, roll_rad, y_reference)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t - R @ np.asarray(juncture_flange_m, dtype=float).reshape(3)
    return T


def joints_for_juncture(
    dh: DhParams,
    target_m: FloatArray,
    approach: FloatArray,
    q_seed: FloatArray,
    *,
    roll_rad: float = 0.0,
    juncture_flange_m: ArrayLike = DEFAULT_JUNCTURE_FLANGE_M,
    y_reference: ArrayLike = DEFAULT_Y_REFERENCE,
) -> FloatArray:
    """Joint angles (6,) that put the tool juncture on a nominal-world target, nearest the seed.

    Args:
        dh: the robot's nominal DH table (the frame CSM located the target in).
        target_m: the located target, nominal world frame, m.
        approach: direction the tool's z axis points to (e.g. the gap's insertion direction).
        q_seed: current joint angles, rad; the solution nearest them is chosen.
        roll_rad: roll about the approach direction, rad.
        juncture_flange_m: the juncture in the flange frame, m (default: blade tip centre).
        y_reference: see `tool_rotation`.

    Raises:
        NoIkSolution: the pose is out of reach.
        ValueError: bad inputs.
    """
    T = flange_pose_for_juncture(
        target_m, approach, roll_rad=roll_rad, juncture_flange_m=juncture_flange_m, y_reference=y_reference
    )
    return inverse(dh, T, q_seed)


def juncture_position(
    dh: DhParams, q: FloatArray, juncture_flange_m: ArrayLike = DEFAULT_JUNCTURE_FLANGE_M
) -> FloatArray:
    """Where the juncture is (3,) for joint angles q under a DH table (nominal: what CSM sees as the world)."""
    T = forward(dh, q)
    return T[:3, :3] @ np.asarray(juncture_flange_m, dtype=float).reshape(3) + T[:3, 3]
