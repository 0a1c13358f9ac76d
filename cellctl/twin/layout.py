"""The simulated cell's layout (BRIEF numbers), in one place: the scenario defaults are built from these.

World frame = robot base frame, z up, metres. Change a number here and every default follows (the scenario
files can still override each one). Pure constants and two small pose helpers; no state.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

FLOOR_Z_M = -0.90
PALLET_SIZE_M = (0.80, 1.20, 0.144)  # along x, along y, height
PALLET_TOP_Z_M = FLOOR_Z_M + PALLET_SIZE_M[2]  # -0.756
CORNER_XY_M = (0.85, -0.30)  # stack corner (front face x, side face y) at yaw 0, offset 0
PALLET_CENTER_XY_M = (CORNER_XY_M[0] + 0.30, 0.15)
GROUP_SIZE_M = (0.90, 0.60, 0.12)  # along the front face, deep, high
PTU_MOUNT_M = (0.30, -0.95, 0.95)
PTU_TILT_AXIS_HEIGHT_M = 0.06

# Ceiling cameras: in front of and left of the corner, above the stack, 1.8-1.9 m from the corner,
# 31-57 degrees between viewing directions (truth only: the controller never sees these).
CAMERA_POSITIONS_M = ((-0.75, -0.45, 1.29), (-0.37, -1.34, 1.11), (0.70, -1.80, 1.35))
CAMERA_LOOK_AT_M = ((0.91, -0.22, -0.15), (0.92, -0.21, -0.13), (0.91, -0.20, -0.16))
CAMERA_FOCAL_PX = (1250.0, 1300.0, 1200.0)

# Tool, flange frame (z out of the flange).
FINGER_ROOT_Z_M = 0.10
CUE_POSITIONS_FLANGE_M = (
    (0.09, 0.06, 0.04),
    (-0.09, 0.06, 0.04),
    (0.09, -0.06, 0.04),
    (-0.09, -0.06, 0.04),
    (0.0, 0.09, 0.16),
    (0.0, -0.09, 0.16),
)
TOF_TRANSLATION_FLANGE_M = (0.0, 0.075, 0.02)
TOF_FOCAL_PX = 525.0

# Robot digital outputs and tool input.
DO_LASER_SINGLE = 0
DO_LASER_GRID = 1
DO_PRESS = 2
DO_CUE0 = 3  # DO3..DO8: one LED per cue
TOOL_DI_PRESS_AT_END = 0


def insertion_rotation(yaw_rad: float = 0.0) -> FloatArray:
    """R_base_flange of the insertion posture: flange z horizontal into the stack, flange y up.

    Args:
        yaw_rad: the stack's yaw (its front face normal is -(cos yaw, sin yaw, 0)).
    """
    z = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y = np.array([0.0, 0.0, 1.0])
    return np.column_stack([np.cross(y, z), y, z])


def flange_pose_for_tip(tip_m: FloatArray, yaw_rad: float = 0.0, juncture_z_m: float = 0.25) -> FloatArray:
    """T_base_flange (4x4) that puts the blade tip (flange (0, 0, juncture_z_m)) at `tip_m` in insertion posture."""
    R = insertion_rotation(yaw_rad)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(tip_m, dtype=float) - R[:, 2] * juncture_z_m
    return T
