"""Cell-level pose arithmetic: where the tool and the ToF camera must be for each step (pure functions).

Frames: the robot base frame is the world. Tool postures for a juncture target are `cellctl.csm.positioning`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import matrix_to_rpy
from cellctl.faults import WorkspaceNotFound

FloatArray = NDArray[np.float64]


def unit(v: FloatArray) -> FloatArray:
    """v / |v|.

    Raises:
        ValueError: v is (almost) zero.
    """
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError("cannot normalise a zero vector")
    return v / n


def look_at(eye_m: FloatArray, target_m: FloatArray, up_hint: FloatArray = (0.0, 0.0, 1.0)) -> FloatArray:  # type: ignore[assignment]
    """T_base_cam of an optical frame at `eye_m` looking at `target_m` (z forward, y down in the image).

    Image "up" follows `up_hint` as closely as the viewing direction allows.
    """
    eye = np.asarray(eye_m, dtype=float)
    z = unit(np.asarray(target_m, dtype=float) - eye)
    up = np.asarray(up_hint, dtype=float)
    if abs(float(np.dot(unit(up), z))) > 0.99:
        up = np.array([1.0, 0.0, 0.0])
    x = unit(np.cross(z, up))  # image x to the right of the view
    y = np.cross(z, x)  # image y down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def camera_pose_vector(T_base_cam: FloatArray) -> tuple[float, float, float, float, float, float]:
    """(x, y, z, roll, pitch, yaw) of a camera frame: the `tcp_pose` that `detect_workspace` takes."""
    r = matrix_to_rpy(T_base_cam[:3, :3])
    t = T_base_cam[:3, 3]
    return (float(t[0]), float(t[1]), float(t[2]), float(r[0]), float(r[1]), float(r[2]))


def face_axes(yaw_rad: float) -> tuple[FloatArray, FloatArray]:
    """(along_front, into_stack) unit vectors for a stack rotated by `yaw_rad` about world z.

    With yaw 0 the front face runs along +y from the corner and faces -x, so the slot opens into +x.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    along = np.array([-s, c, 0.0])
    into = np.array([c, s, 0.0])
    return along, into


def rough_gap_center(
    corner_m: FloatArray,
    yaw_rad: float,
    group_height_m: float,
    gap_offset_m: float,
    gap_width_m: float,
    gap_height_m: float,
) -> FloatArray:
    """Where the topmost gap should be: from the top corner, along the front face, at the top group's bottom."""
    along, _ = face_axes(yaw_rad)
    c = np.asarray(corner_m, dtype=float)
    return c + along * (gap_offset_m + gap_width_m / 2) + np.array([0.0, 0.0, -group_height_m + gap_height_m / 2])


@dataclass(frozen=True)
class StackEstimate:
    """What the cell believes about the stack between measurements: top corner, yaw, groups left."""

    corner_m: tuple[float, float, float]
    yaw_rad: float
    groups_left: int
    source: str = "survey"

    def lowered(self, group_height_m: float) -> StackEstimate:
        """The estimate after the top group was taken away."""
        x, y, z = self.corner_m
        return replace(self, corner_m=(x, y, z - group_height_m), groups_left=self.groups_left - 1, source="advanced")

    def rough_gap_center(self, recipe: Any) -> FloatArray:
        """Where the recipe says the topmost gap is."""
        return rough_gap_center(
            np.asarray(self.corner_m),
            self.yaw_rad,
            recipe.group_size_m[2],
            recipe.gap_offset_m,
            recipe.gap_width_m,
            recipe.gap_height_m,
        )

    def insertion_direction(self) -> FloatArray:
        """Into the stack, perpendicular to the front face."""
        return face_axes(self.yaw_rad)[1]


def stack_from_top_vertices(
    vertices_m: FloatArray,
    nominal_corner_xy_m: tuple[float, float],
    nominal_yaw_rad: float,
    pallet_top_z_m: float,
    group_height_m: float,
    base_groups: int,
    footprint_m: tuple[float, float] | None = None,
    footprint_tolerance_m: float = 0.05,
    corner_tolerance_m: float | None = None,
) -> StackEstimate:
    """A stack estimate from the four top vertices of the ToF workspace box.

    The corner is the vertex nearest the nominal corner; the front face runs to the neighbouring vertex whose
    direction is closest to the nominal front-face direction. The sampling and scan poses are planned from this
    estimate, so a box that is not the stack's top is refused rather than moved to.

    Args:
        footprint_m: the recipe's (along the front face, into the stack) size; the box's front and side edges
            may not exceed it by more than `footprint_tolerance_m` (a box spanning more than the stack is not the
            stack; a shorter one is the top cut by the camera's view).
        corner_tolerance_m: how far the corner may lie from the nominal one (the pallet's placement tolerance).

    Raises:
        ValueError: not four finite vertices.
        WorkspaceNotFound: the box is larger than the footprint, or its corner is too far from the nominal one.
    """
    v = np.asarray(vertices_m, dtype=float)
    if v.shape != (4, 3) or not np.all(np.isfinite(v)):
        raise ValueError(f"need 4 finite top vertices, got shape {v.shape}")
    nominal = np.array([*nominal_corner_xy_m])
    offsets = np.linalg.norm(v[:, :2] - nominal, axis=1)
    i = int(np.argmin(offsets))
    corner = v[i]
    if corner_tolerance_m is not None and offsets[i] > corner_tolerance_m:
        raise WorkspaceNotFound(
            f"surveyed corner ({corner[0]:.3f}, {corner[1]:.3f}) is {offsets[i] * 1e3:.0f} mm from the nominal "
            f"corner (tolerance {corner_tolerance_m * 1e3:.0f} mm)",
            reason="implausible_box",
        )
    along_nominal, _ = face_axes(nominal_yaw_rad)
    edges = [v[j, :2] - corner[:2] for j in ((i + 1) % 4, (i + 3) % 4)]  # to the corner's neighbours on the box
    lengths = [float(np.linalg.norm(e)) for e in edges]
    if min(lengths) < 1e-6:
        raise WorkspaceNotFound("degenerate top box (two of its vertices coincide)", reason="implausible_box")
    cosines = [float(np.dot(e / n, along_nominal[:2])) for e, n in zip(edges, lengths, strict=True)]
    front = int(np.argmax(cosines))
    best, front_len, side_len = edges[front] / lengths[front], lengths[front], lengths[1 - front]
    if footprint_m is not None:
        # Only a box larger than the stack is refused: a smaller one is the top cut by the ToF's view (the top of a
        # full default stack is seen 794 x 500 mm from the survey eye), and its corner is still the stack's.
        want_front, want_side = footprint_m
        if front_len > want_front + footprint_tolerance_m or side_len > want_side + footprint_tolerance_m:
            raise WorkspaceNotFound(
                f"surveyed top box {front_len * 1e3:.0f} x {side_len * 1e3:.0f} mm (front x side) is larger than "
                f"the recipe's {want_front * 1e3:.0f} x {want_side * 1e3:.0f} mm "
                f"(tolerance {footprint_tolerance_m * 1e3:.0f} mm)",
                reason="implausible_box",
            )
    yaw = math.atan2(-best[0], best[1])  # inverse of face_axes: along = (-sin, cos)
    top_z = float(np.mean(v[:, 2]))
    groups = round((top_z - pallet_top_z_m) / group_height_m) - base_groups
    return StackEstimate((float(corner[0]), float(corner[1]), top_z), yaw, max(groups, 0))
