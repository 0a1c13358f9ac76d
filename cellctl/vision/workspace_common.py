"""Pieces shared by the fast workspace detector and its Open3D reference (paper 001).

Both paths run the same 2D segmentation (it is already fast: OpenCV's border following and Douglas-Peucker),
the same deprojection equations and the same box rule; they differ in how the 3D filters and the cluster are
computed. Nothing here is stateful except a small cache of per-intrinsics ray tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import rpy_to_matrix
from cellctl.faults import FrameInvalid, WorkspaceNotFound
from cellctl.vision import workspace_kernels as kern

FloatArray = NDArray[np.float64]

#: Depth values that carry no range: 0 = no return, 65535 = saturated / out of range.
DEPTH_INVALID = (0, 65535)

#: The paper's camera frame (equations 2-3 use c - u and c - v: x left, y up, z forward) is the optical frame
#: (x right along columns, y down along rows) turned by pi about z. This proper rotation maps paper -> optical.
R_OPTICAL_PAPER = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class WorkspaceParams:
    """Tuning of the workspace detector; defaults are the paper's values where the paper gives one.

    Attributes:
        radius_m: radial outlier filter radius (paper: 7 mm).
        radius_min_points: other points needed within `radius_m` (paper: 5; Open3D's `nb_points`).
        stat_neighbors: neighbours of the statistical filter (paper: 45).
        stat_std_ratio: sigmas above the mean neighbour distance that are still kept (paper: 2).
        cluster_eps_m: DBSCAN neighbourhood of the largest-cluster step.
        cluster_min_points: DBSCAN core-point count.
        poly_epsilon_frac: Douglas-Peucker tolerance as a fraction of the contour perimeter.
        min_contour_area_px: smallest IR contour accepted as a workspace.
        min_points: fewest 3D points (after filtering) accepted as a workspace.
        min_side_m, max_side_m: plausible size of each side of the box footprint.
        min_range_m: returns nearer than this are the robot's own tool, not the workspace (dropped from the IR
            segmentation and from the cloud).
        stat_sample, stat_subsample: fast path only: points sampled to estimate the statistical threshold, and
            how many of them are evaluated exactly (more: closer to the reference, slower; 1000 matched the
            reference to 0.25 mm on the bench frames at about 1.4x the time).
    """

    radius_m: float = 0.007
    radius_min_points: int = 5
    stat_neighbors: int = 45
    stat_std_ratio: float = 2.0
    cluster_eps_m: float = 0.02
    cluster_min_points: int = 10
    poly_epsilon_frac: float = 0.01
    min_contour_area_px: int = 2000
    min_points: int = 500
    min_side_m: float = 0.15
    max_side_m: float = 3.0
    min_range_m: float = 0.30
    stat_sample: int = 1000
    stat_subsample: int = 64

    @property
    def min_range_mm(self) -> int:
        """`min_range_m` in depth-image units."""
        return round(self.min_range_m * 1000.0)


@dataclass(frozen=True)
class WorkspaceResult:
    """Everything `detect_workspace` found; `vertices_base` is its return value.

    Attributes:
        vertices_base: top vertices (4, 3), base frame, m; counter-clockwise from above, starting nearest the
            robot base.
        top_z_m: median height of the cleaned points within 30 mm of the box top (the plane of the top; the
            box top itself sits on the highest noisy point).
        yaw_rad: direction of the box's first edge (vertex 0 to vertex 1) about base z.
        polygon_px: the Douglas-Peucker polygon in the IR image (K, 2), pixel (x, y).
        n_points: valid points inside the mask.
        fill: area of the cleaned cloud's xy hull over the box footprint (1 for a fully seen rectangular top;
            lower when a corner is hidden by the tool or outside the view).
        stage_ms: time per stage.
    """

    vertices_base: FloatArray
    top_z_m: float
    yaw_rad: float
    polygon_px: NDArray[np.int32]
    n_points: int
    fill: float
    stage_ms: dict[str, float] = field(default_factory=dict)


def validate_frame(ir: NDArray, depth: NDArray) -> None:
    """Check that an IR/depth pair is a usable ToF capture.

    Raises:
        FrameInvalid: wrong dimensions, mismatched shapes, wrong dtypes, or no valid depth at all.
    """
    if not isinstance(ir, np.ndarray) or not isinstance(depth, np.ndarray):
        raise FrameInvalid("ir and depth must be numpy arrays", ir=type(ir).__name__, depth=type(depth).__name__)
    if ir.ndim != 2 or depth.ndim != 2:
        raise FrameInvalid(f"expected 2D images, got ir {ir.shape} depth {depth.shape}")
    if ir.shape != depth.shape:
        raise FrameInvalid(f"ir {ir.shape} and depth {depth.shape} differ in shape")
    if depth.dtype != np.uint16:
        raise FrameInvalid(f"depth must be uint16 mm, got {depth.dtype}")
    if ir.dtype not in (np.uint8, np.uint16):
        raise FrameInvalid(f"ir must be uint8 or uint16, got {ir.dtype}")
    if min(ir.shape) < 16:
        raise FrameInvalid(f"frame too small: {ir.shape}")
    if not kern.any_valid_depth(depth):
        raise FrameInvalid("depth has no valid pixel (all 0 or 65535)")


def check_intrinsics(intrinsics: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """The intrinsics as floats.

    Raises:
        FrameInvalid: not four finite numbers with positive focal lengths.
    """
    try:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    except (TypeError, ValueError) as exc:
        raise FrameInvalid(f"intrinsics must be (fx, fy, cx, cy), got {intrinsics!r}") from exc
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise FrameInvalid(f"intrinsics must be finite with fx, fy > 0, got {intrinsics!r}")
    return fx, fy, cx, cy


def tcp_matrix(tcp_pose: tuple[float, float, float, float, float, float]) -> FloatArray:
    """The camera pose (x, y, z m, roll, pitch, yaw rad) as a 4x4 `T_base_cam`.

    The rotation is the paper's M_z M_y M_x (equations 4-6): roll about x first, then pitch, then yaw, about
    fixed axes, the same convention as `cellctl.csm.kinematics.rpy_to_matrix`.

    Raises:
        FrameInvalid: not six finite numbers.
    """
    try:
        vals = [float(v) for v in tcp_pose]
    except (TypeError, ValueError) as exc:
        raise FrameInvalid(f"tcp_pose must be (x, y, z, rx, ry, rz), got {tcp_pose!r}") from exc
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise FrameInvalid(f"tcp_pose must be six finite numbers, got {tcp_pose!r}")
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(vals[3], vals[4], vals[5])
    T[:3, 3] = vals[:3]
    return T


def ir_to_u8(ir: NDArray, depth: NDArray | None = None, near_mm: int = 0) -> NDArray[np.uint8]:
    """IR as mono8: uint16 IR scaled by its 99.9th percentile (hot pixels must not set the scale); saturated = 0.

    Pixels whose depth is valid but nearer than `near_mm` are zeroed first (the tool's own returns).
    The percentile is numpy's (linear) over every 7th unsaturated pixel in raster order, taken from a
    histogram; the scaling is cv2.convertScaleAbs's. One compiled pass for both (`workspace_kernels`;
    the same numbers as the numpy and OpenCV calls, checked by the tests).
    """
    if ir.dtype == np.uint8:
        if depth is not None and near_mm > 1:
            near = cv2.inRange(depth, 1, near_mm - 1)  # 0 < depth < near_mm
            if cv2.countNonZero(near):
                ir = ir.copy()
                ir[near > 0] = 0
        return ir
    # 65535 marks saturated IR (too close or too strong a return, e.g. the tool in view): no data, like 0.
    # near_mm = 0 zeroes nothing (the IR stands in for the depth).
    clean, hist, n, _ = kern.ir_clean_sample(ir, ir if depth is None else depth, near_mm, _IR_SCALE_STEP)
    top = _percentile_from_hist(hist, n, 99.9) if n else 0.0
    if top <= 0:
        return np.zeros(ir.shape, np.uint8)
    return np.asarray(kern.ir_scale_u8(clean, 255.0 / top), dtype=np.uint8)


_IR_SCALE_STEP = 7  # every 7th unsaturated pixel sets the IR scale (enough for a percentile, 7x cheaper)


def _percentile_from_hist(hist: NDArray[np.int32], n: int, q: float) -> float:
    """np.percentile(values, q) (method "linear") of the n values counted in hist (bin = value)."""
    h = (n - 1) * (q / 100)
    lo = math.floor(h)
    g = h - lo
    a = float(kern.hist_kth(hist, lo))
    b = float(kern.hist_kth(hist, min(lo + 1, n - 1)))
    d = b - a
    return b - d * (1 - g) if g >= 0.5 else a + d * g


def segment_ir(
    ir: NDArray, params: WorkspaceParams, depth: NDArray | None = None
) -> tuple[NDArray[np.uint8], NDArray[np.int32]]:
    """The paper's 2D segmentation: Otsu binarisation, border following, largest contour, Douglas-Peucker.

    The largest contour is made convex before Douglas-Peucker (the top of a box images as a convex polygon).

    `cv2.findContours` is Suzuki and Abe's border following with topological structure analysis (the paper's
    reference [34]); `cv2.approxPolyDP` is Douglas-Peucker.

    Returns:
        (mask, polygon): mask uint8 (H, W) with 1 inside the polygon; polygon (K, 2) int pixel (x, y).

    Args:
        ir: IR image. params: settings. depth: the capture's depth (mm), to ignore the tool's near returns.

    Raises:
        WorkspaceNotFound: no contour, or the largest is smaller than `params.min_contour_area_px`.
    """
    # Returns nearer than the workspace can be are the robot's own tool (the finger blade is in view): far
    # brighter than the stack, they would set the IR scale and win the threshold.
    ir8 = ir_to_u8(ir, depth, params.min_range_mm if depth is not None else 0)
    _, binary = cv2.threshold(ir8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        raise WorkspaceNotFound("no contour in the IR image", reason="no_contour")
    areas = [cv2.contourArea(c) for c in contours]
    best = int(np.argmax(areas))
    if areas[best] < params.min_contour_area_px:
        raise WorkspaceNotFound(
            f"largest IR contour has {areas[best]:.0f} px < {params.min_contour_area_px}",
            reason="no_contour",
            area_px=areas[best],
        )
    # The image of a box top is convex; printed labels darker than the threshold at the edge of the top would
    # otherwise cut notches into the contour (and the mask), so the polygon is fitted to the contour's hull.
    contour = cv2.convexHull(contours[best])
    poly = cv2.approxPolyDP(contour, params.poly_epsilon_frac * cv2.arcLength(contour, True), True)
    mask = np.zeros(ir.shape, np.uint8)
    cv2.fillPoly(mask, [poly], 1)
    return mask, poly.reshape(-1, 2).astype(np.int32)


def deproject_paper(u: NDArray, v: NDArray, w_m: NDArray, intrinsics: tuple[float, float, float, float]) -> FloatArray:
    """Equations 1-3 of the paper, literally, then into the optical frame.

    w is the RADIAL distance (what the ToF measures), so z = w / sqrt(1 + a^2 + b^2) with a = (cx - u) / fx and
    b = (cy - v) / fy (eq. 1), x = z a (eq. 2), y = z b (eq. 3). Those (x, y) point left and up; the result is
    returned in the optical frame (x right, y down, z forward) by `R_OPTICAL_PAPER`.

    Returns:
        Points (N, 3) in the optical frame, m.
    """
    fx, fy, cx, cy = intrinsics
    a = (cx - np.asarray(u, dtype=float)) / fx
    b = (cy - np.asarray(v, dtype=float)) / fy
    z = np.asarray(w_m, dtype=float) / np.sqrt(1.0 + a * a + b * b)
    pts_paper = np.column_stack([z * a, z * b, z])
    return pts_paper @ R_OPTICAL_PAPER.T


@lru_cache(maxsize=8)
def unit_rays(shape: tuple[int, int], intrinsics: tuple[float, float, float, float]) -> NDArray[np.float32]:
    """Unit ray per pixel (H, W, 3) in the optical frame: `deproject_paper` with w = 1, cached per camera."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    rays = deproject_paper(u.ravel(), v.ravel(), np.ones(h * w), intrinsics).reshape(h, w, 3).astype(np.float32)
    rays.setflags(write=False)
    return rays


def min_area_rect(xy: FloatArray) -> tuple[FloatArray, float]:
    """Minimum-area rectangle of 2D points by rotating calipers over their convex hull.

    Returns:
        (corners (4, 2), angle_rad): corners in counter-clockwise order; angle of the first edge.
    """
    pts = np.ascontiguousarray(xy, dtype=np.float64)
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    # Refine on the float64 coordinates of the hull candidates: exact calipers over every hull edge.
    n = len(hull)
    if n < 3:
        raise WorkspaceNotFound("degenerate footprint (fewer than 3 hull points)", reason="implausible_box")
    edges = np.roll(hull, -1, axis=0) - hull
    lengths = np.linalg.norm(edges, axis=1)
    keep = lengths > 1e-12
    dirs = edges[keep] / lengths[keep, None]
    normals = np.column_stack([-dirs[:, 1], dirs[:, 0]])
    proj_d = hull @ dirs.T  # (n, E)
    proj_n = hull @ normals.T
    dmin, dmax = proj_d.min(0), proj_d.max(0)
    nmin, nmax = proj_n.min(0), proj_n.max(0)
    areas = (dmax - dmin) * (nmax - nmin)
    k = int(np.argmin(areas))
    d, nrm = dirs[k], normals[k]
    corners = np.array(
        [
            dmin[k] * d + nmin[k] * nrm,
            dmax[k] * d + nmin[k] * nrm,
            dmax[k] * d + nmax[k] * nrm,
            dmin[k] * d + nmax[k] * nrm,
        ]
    )
    return corners, math.atan2(d[1], d[0])


def order_vertices(vertices: FloatArray) -> FloatArray:
    """Four box vertices in counter-clockwise order (seen from above), starting nearest the robot base."""
    c = vertices[:, :2].mean(axis=0)
    ang = np.arctan2(vertices[:, 1] - c[1], vertices[:, 0] - c[0])
    ccw = vertices[np.argsort(ang)]
    start = int(np.argmin(np.linalg.norm(ccw[:, :2], axis=1)))
    return np.roll(ccw, -start, axis=0)


def box_top_vertices(xy: FloatArray, z_max: float, params: WorkspaceParams) -> FloatArray:
    """The convex-hull bounding box with a vertical axis: its four top vertices (4, 3).

    The box is the minimum-area rectangle of the cloud's xy convex hull, extruded over the cloud's z range; in
    the base frame z is up and the pallet is level, so the top of the box is the plane z = max z.

    Raises:
        WorkspaceNotFound: a side outside [min_side_m, max_side_m].
    """
    corners, _ = min_area_rect(xy)
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)[:2]
    if sides.min() < params.min_side_m or sides.max() > params.max_side_m:
        raise WorkspaceNotFound(
            f"box not plausible: sides {sides[0]:.3f} x {sides[1]:.3f} m outside "
            f"[{params.min_side_m}, {params.max_side_m}]",
            reason="implausible_box",
            sides_m=[float(s) for s in sides],
        )
    return order_vertices(np.column_stack([corners, np.full(4, z_max)]))


def footprint_fill(hull_xy: FloatArray, vertices: FloatArray) -> float:
    """Area of a convex hull (K, 2) over the area of the box footprint given by its four vertices (4, 3)."""
    hull_area = float(cv2.contourArea(np.asarray(hull_xy, dtype=np.float32).reshape(-1, 1, 2)))
    sides = np.linalg.norm(np.roll(vertices[:, :2], -1, axis=0) - vertices[:, :2], axis=1)
    box_area = float(sides[0] * sides[1])
    return hull_area / box_area if box_area > 0 else 0.0
