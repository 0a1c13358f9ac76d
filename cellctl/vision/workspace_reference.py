"""Reference workspace detector: paper 001's steps, literally, on Open3D. Kept for comparison with the fast path.

Every stage is the straightforward one: all masked pixels are converted to 3D, the whole cloud goes through
Open3D's radius and statistical outlier removal and DBSCAN, and the box is taken from the convex hull of the
largest cluster. `cellctl.vision.workspace.detect_workspace` must give the same vertices, faster.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from cellctl.faults import WorkspaceNotFound
from cellctl.vision.workspace_common import (
    WorkspaceParams,
    box_top_vertices,
    check_intrinsics,
    deproject_paper,
    order_vertices,
    segment_ir,
    tcp_matrix,
    validate_frame,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ReferenceResult:
    """What the reference found, with the alternative Open3D boxes for comparison.

    Attributes:
        vertices_base: top vertices (4, 3) of the vertical convex-hull box (the answer), m.
        obb_vertices_base: top four vertices of Open3D's `get_oriented_bounding_box` (PCA of the hull).
        aabb_vertices_base: top four vertices of Open3D's `get_axis_aligned_bounding_box`.
        pts_base: the cleaned largest cluster (N, 3), m.
        stage_ms: time per stage.
        counts: points left after each stage.
    """

    vertices_base: FloatArray
    obb_vertices_base: FloatArray
    aabb_vertices_base: FloatArray
    pts_base: FloatArray
    stage_ms: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


def _top4(box_points: FloatArray) -> FloatArray:
    pts = np.asarray(box_points, dtype=float)
    return order_vertices(pts[np.argsort(pts[:, 2])[-4:]])


def detect_workspace_reference(
    ir: NDArray,
    depth: NDArray,
    intrinsics: tuple[float, float, float, float],
    tcp_pose: tuple[float, float, float, float, float, float],
    params: WorkspaceParams = WorkspaceParams(),
) -> ReferenceResult:
    """Paper 001 on Open3D, step by step (see `cellctl.vision.workspace.detect_workspace` for the contract).

    Raises:
        FrameInvalid: bad frame, intrinsics or pose.
        WorkspaceNotFound: no contour, too few points, or an implausible box.
    """
    stage: dict[str, float] = {}
    counts: dict[str, int] = {}
    t0 = time.perf_counter()
    validate_frame(ir, depth)
    K = check_intrinsics(intrinsics)
    T_base_cam = tcp_matrix(tcp_pose)

    mask, _ = segment_ir(ir, params, depth)
    t1 = time.perf_counter()
    stage["segment"] = (t1 - t0) * 1e3

    # Mask the depth image, drop out-of-range values ("maximum or minimum" depth) and the tool's near returns,
    # deproject (eq. 1-3).
    masked = np.where(mask > 0, depth, 0)
    v, u = np.nonzero((masked != 0) & (masked != 65535) & (masked >= params.min_range_mm))
    w_m = masked[v, u].astype(np.float64) * 1e-3
    pts_cam = deproject_paper(u, v, w_m, K)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_cam))
    # Into the base frame: rotate by M_z M_y M_x about the camera origin, then translate to the TCP position.
    pcd.rotate(T_base_cam[:3, :3], center=(0.0, 0.0, 0.0))
    pcd.translate(T_base_cam[:3, 3])
    counts["masked"] = len(pcd.points)
    t2 = time.perf_counter()
    stage["deproject"] = (t2 - t1) * 1e3

    pcd, _ = pcd.remove_radius_outlier(nb_points=params.radius_min_points, radius=params.radius_m)
    counts["radial"] = len(pcd.points)
    t3 = time.perf_counter()
    stage["radial"] = (t3 - t2) * 1e3

    if len(pcd.points) > params.stat_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=params.stat_neighbors, std_ratio=params.stat_std_ratio)
    counts["statistical"] = len(pcd.points)
    t4 = time.perf_counter()
    stage["statistical"] = (t4 - t3) * 1e3

    if len(pcd.points) < params.min_points:
        raise WorkspaceNotFound(
            f"{len(pcd.points)} points after filtering < {params.min_points}", reason="too_few_points"
        )
    labels = np.asarray(pcd.cluster_dbscan(eps=params.cluster_eps_m, min_points=params.cluster_min_points))
    if labels.max(initial=-1) < 0:
        raise WorkspaceNotFound("no cluster in the filtered cloud", reason="too_few_points")
    largest = int(np.argmax(np.bincount(labels[labels >= 0])))
    pcd = pcd.select_by_index(np.flatnonzero(labels == largest).tolist())
    counts["cluster"] = len(pcd.points)
    t5 = time.perf_counter()
    stage["cluster"] = (t5 - t4) * 1e3
    if len(pcd.points) < params.min_points:
        raise WorkspaceNotFound(
            f"largest cluster has {len(pcd.points)} points < {params.min_points}", reason="too_few_points"
        )

    hull, _ = pcd.compute_convex_hull()
    hull_pts = np.asarray(hull.vertices)
    pts = np.asarray(pcd.points)
    vertices = box_top_vertices(hull_pts[:, :2], float(pts[:, 2].max()), params)
    t6 = time.perf_counter()
    stage["box"] = (t6 - t5) * 1e3
    obb = pcd.get_oriented_bounding_box()
    aabb = pcd.get_axis_aligned_bounding_box()
    stage["total"] = (t6 - t0) * 1e3
    return ReferenceResult(
        vertices_base=vertices,
        obb_vertices_base=_top4(np.asarray(obb.get_box_points())),
        aabb_vertices_base=_top4(np.asarray(aabb.get_box_points())),
        pts_base=pts,
        stage_ms=stage,
        counts=counts,
    )
