"""Hand-made ToF frames with known geometry: a ray-cast of boxes on a floor, for tests and benchmarks.

This is not the twin (that is `cellctl.twin.tof`); it is a small, independent renderer whose truth is exact by
construction, so the workspace detector can be checked against known vertices without the twin. It models
what the paper's pipeline has to survive: radial depth (mm, uint16) with range-proportional noise, flying
pixels at depth edges (a mix of foreground and background range), dropouts (0), saturated pixels (65535),
out-of-range pixels (0) and an IR image whose brightness falls with range and incidence angle.

Camera convention: optical frame x right (image columns), y down (image rows), z forward; `T_base_cam` maps
optical-frame points into the base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import matrix_to_rpy

FloatArray = NDArray[np.float64]

FLOOR_Z_M = -0.90
PALLET_TOP_Z_M = -0.756
GROUP_SIZE_M = (0.90, 0.60, 0.12)  # along the front face (y), deep (x), high (z)
CORNER_XY_M = (0.85, -0.30)  # stack corner at yaw 0, offset 0 (the shared cell layout)
INTRINSICS_DEFAULT = (525.0, 525.0, 319.5, 239.5)


@dataclass(frozen=True)
class Box:
    """An upright box: centre (x, y, z), size (sx, sy, sz) along its own axes, yaw about z (rad), IR albedo."""

    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    albedo: float = 0.8

    def top_vertices(self) -> FloatArray:
        """The four top corners (4, 3) in the base frame."""
        hx, hy, hz = (s / 2.0 for s in self.size_m)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center_m[:2])
        return np.column_stack([xy, np.full(4, self.center_m[2] + hz)])


@dataclass(frozen=True)
class Scene:
    """Boxes standing on the floor plane."""

    boxes: tuple[Box, ...]
    floor_z_m: float = FLOOR_Z_M
    floor_albedo: float = 0.25


@dataclass(frozen=True)
class TofModel:
    """Sensor imperfections of the hand-made ToF camera."""

    noise_rel: float = 0.005  # range sigma as a fraction of range
    flying_pixels: float = 0.5  # probability that a depth-edge pixel returns a mixed range
    dropout: float = 0.002  # random invalid (0) pixels
    saturated: float = 0.0005  # random saturated (65535) pixels
    max_range_m: float = 4.0  # beyond: 0
    ir_noise: float = 2.0  # DN sigma
    ir_gain: float = 140.0  # DN at 1 m, albedo 1, normal incidence
    seed: int = 0
    width: int = 640
    height: int = 480
    intrinsics: tuple[float, float, float, float] = field(default=INTRINSICS_DEFAULT)


def stack_scene(
    groups: int = 8,
    yaw_rad: float = 0.0,
    offset_m: tuple[float, float] = (0.0, 0.0),
    clutter: bool = True,
) -> tuple[Scene, Box]:
    """The cell's pallet with a stack of `groups` pickable groups (plus the base group), per the shared layout.

    Yaw rotates the stack about the vertical axis through its corner (`CORNER_XY_M`); the offset shifts it.

    Returns:
        The scene and the stack box (whose `top_vertices()` is the truth).
    """
    sy, sx, sz = GROUP_SIZE_M
    height = sz * (groups + 1)
    corner = np.array([CORNER_XY_M[0] + offset_m[0], CORNER_XY_M[1] + offset_m[1]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    centre_local = np.array([sx / 2.0, sy / 2.0])
    centre = corner + np.array([c * centre_local[0] - s * centre_local[1], s * centre_local[0] + c * centre_local[1]])
    stack = Box((float(centre[0]), float(centre[1]), PALLET_TOP_Z_M + height / 2.0), (sx, sy, height), yaw_rad, 0.8)
    pallet = Box((CORNER_XY_M[0] + 0.30, 0.15, (FLOOR_Z_M + PALLET_TOP_Z_M) / 2.0), (0.80, 1.20, 0.144), 0.0, 0.45)
    boxes = [pallet, stack]
    if clutter:
        # Behind and beside the stack: a tall rack and a crate, dimmer and farther from the camera.
        boxes.append(Box((CORNER_XY_M[0] + 1.15, 0.30, -0.40), (0.30, 1.40, 1.00), 0.0, 0.6))
        boxes.append(Box((CORNER_XY_M[0] + 0.35, 1.15, -0.65), (0.50, 0.40, 0.50), 0.3, 0.7))
    return Scene(tuple(boxes)), stack


def look_at(eye_m: FloatArray, target_m: FloatArray, up_hint: FloatArray = (1.0, 0.0, 0.0)) -> FloatArray:  # type: ignore[assignment]
    """A 4x4 `T_base_cam` for an optical frame at `eye_m` looking at `target_m` (image up toward `up_hint`)."""
    eye = np.asarray(eye_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_hint, dtype=float)
    x = np.cross(-up, z)  # image x right when image up (-y) is toward up_hint
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def pose_from_matrix(T_base_cam: FloatArray) -> tuple[float, float, float, float, float, float]:
    """The (x, y, z, roll, pitch, yaw) tuple that `detect_workspace` takes as `tcp_pose`."""
    rpy = matrix_to_rpy(T_base_cam[:3, :3])
    return (*(float(v) for v in T_base_cam[:3, 3]), *(float(v) for v in rpy))  # type: ignore[return-value]


def _unit_rays(model: TofModel) -> FloatArray:
    fx, fy, cx, cy = model.intrinsics
    u, v = np.meshgrid(np.arange(model.width, dtype=float), np.arange(model.height, dtype=float))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _trace(scene: Scene, origin: FloatArray, dirs: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Nearest hit per ray: range (inf if none), cosine of incidence, albedo."""
    n = dirs.shape[0]
    best_t = np.full(n, np.inf)
    best_cos = np.zeros(n)
    best_alb = np.zeros(n)
    # Floor plane z = floor_z.
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (scene.floor_z_m - origin[2]) / dirs[:, 2]
    hit = np.isfinite(t) & (t > 0)
    best_t[hit] = t[hit]
    best_cos[hit] = np.abs(dirs[hit, 2])
    best_alb[hit] = scene.floor_albedo
    for box in scene.boxes:
        c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        o = R.T @ (origin - np.asarray(box.center_m))
        d = dirs @ R  # each row R^T d
        half = np.asarray(box.size_m) / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / d
            t2 = (half - o) / d
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        tmin = np.where(np.isnan(tmin), -np.inf, tmin)
        tmax = np.where(np.isnan(tmax), np.inf, tmax)
        t_near = tmin.max(axis=1)
        t_far = tmax.min(axis=1)
        axis = tmin.argmax(axis=1)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < best_t)
        best_t[hit] = t_near[hit]
        best_cos[hit] = np.abs(d[hit, axis[hit]])
        best_alb[hit] = box.albedo
    return best_t, best_cos, best_alb


def render_frame(
    scene: Scene, T_base_cam: FloatArray, model: TofModel = TofModel()
) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    """Ray-cast one ToF capture.

    Returns:
        (ir, depth): IR mono8 (H, W) and radial depth uint16 mm (H, W); 0 = no return, 65535 = saturated.
    """
    rng = np.random.default_rng(model.seed)
    rays_cam = _unit_rays(model).reshape(-1, 3)
    dirs = rays_cam @ T_base_cam[:3, :3].T
    r, cos_i, alb = _trace(scene, T_base_cam[:3, 3], dirs)
    h, w = model.height, model.width
    r = r.reshape(h, w)
    cos_i = cos_i.reshape(h, w)
    alb = alb.reshape(h, w)
    valid = np.isfinite(r) & (r < model.max_range_m)
    r_clean = np.where(valid, r, 0.0)
    # Flying pixels: at a depth edge a pixel integrates light from both surfaces and returns a range in between.
    jump = np.zeros((h, w), dtype=bool)
    rn = np.where(valid, r, model.max_range_m)
    other = np.zeros((h, w))
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        shifted = np.roll(rn, (dy, dx), axis=(0, 1))
        big = np.abs(shifted - rn) > 0.05
        other = np.where(big & ~jump, shifted, other)
        jump |= big
    fly = jump & (rng.random((h, w)) < model.flying_pixels) & valid
    alpha = rng.random((h, w))
    r_meas = np.where(fly, alpha * rn + (1 - alpha) * np.minimum(other, model.max_range_m), r_clean)
    r_meas = r_meas + rng.normal(0.0, 1.0, (h, w)) * model.noise_rel * r_meas
    depth = np.clip(np.round(r_meas * 1000.0), 0, 65534).astype(np.uint16)
    depth[~valid] = 0
    depth[rng.random((h, w)) < model.dropout] = 0
    depth[rng.random((h, w)) < model.saturated] = 65535
    ir = model.ir_gain * alb * cos_i / np.maximum(r_clean, 0.2) ** 2
    ir = np.where(valid, ir, 0.0) + rng.normal(0.0, model.ir_noise, (h, w))
    return np.clip(ir, 0, 255).astype(np.uint8), depth
