"""Workspace (stack top) detection from one wrist ToF capture, after paper 001.

The paper's pipeline: segment the IR image in 2D (Suzuki-Abe border following, largest contour, Douglas-Peucker
polygon), mask the depth image with it, convert the masked pixels to 3D (equations 1-3, radial depth), move
them into the robot base frame with the camera pose (equations 4-6), drop outliers with a radial filter (5
points in 7 mm) and a statistical filter (45 neighbours, mean + 2 sigma), keep the largest cluster, fit a
bounding box based on the convex hull and report its four top vertices.

`cellctl.vision.workspace_reference` runs those steps literally on Open3D. This module gives the same answer
in a few milliseconds by noticing what the answer depends on: the box is the minimum-area rectangle of the
cleaned cloud's xy hull, topped at its highest point. So only two kinds of points matter, the ones that can be
on the hull and the ones that can be the highest; the filters are evaluated exactly for those points (their
neighbours are found in the depth image's pixel grid, with a window proven large enough from the ray
geometry), and every other point only has to be counted. In detail:

1. Segment the IR image (shared with the reference) and convert the masked, valid pixels to base-frame points
   with cached unit rays (one OpenCV pass).
2. Largest cluster: connected components of occupied voxels (`cluster_eps_m` grid, 26-connectivity) of a
   1-in-16 pixel subsample. Voxels with fewer than two subsample points are empty (sparse flying pixels do
   not bridge clusters, as after the reference's filters).
3. Statistical threshold (mean + 2 sigma of the 45-neighbour mean distance over radial survivors) from a
   fixed random sample of points.
4. Highest point: candidates above a high quantile, checked in descending z until one survives both filters
   and lies in the largest cluster; every point above it was checked and rejected, so it is the maximum.
5. Hull: points outside a rectangle shrunk inside the subsample's box are candidates; their convex hull is
   peeled (vertices failing a filter or outside the cluster are removed, the hull recomputed) until every
   vertex survives. The hull of the survivors then equals that hull, provided it still contains the inner
   rectangle (checked; otherwise the band is widened).

Approximations against the reference, all at the level of single points near a threshold: the neighbours of
the statistical filter are taken among all valid points rather than among radial survivors only; the
statistical threshold is estimated from a sample; the cluster is a voxel approximation of DBSCAN. The
benchmark (`bench/workspace.py`) measures the vertex difference to the reference.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from cellctl.faults import WorkspaceNotFound
from cellctl.vision.workspace_common import (
    WorkspaceParams,
    box_top_vertices,
    check_intrinsics,
    min_area_rect,
    segment_ir,
    tcp_matrix,
    unit_rays,
    validate_frame,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "StackSurvey",
    "WorkspaceParams",
    "WorkspaceResult",
    "detect_workspace",
    "detect_workspace_full",
    "groups_left",
    "survey_stack",
]

_SUB = 4  # pixel stride of the coarse subsample (1 in 16 pixels)
_STAT_SAMPLE = 600  # points used to estimate the statistical filter's threshold
_Z_BATCH = 256  # highest-point candidates checked per batch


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
        stage_ms: time per stage.
    """

    vertices_base: FloatArray
    top_z_m: float
    yaw_rad: float
    polygon_px: NDArray[np.int32]
    n_points: int
    stage_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class StackSurvey:
    """The pallet survey: where the stack top is, for aiming the laser scan and the CSM samples.

    Attributes:
        top_z_m: height of the stack top (plane of the top points), base frame, m.
        yaw_rad: stack yaw about base z (0: front face normal is -x, facing the robot), in (-pi/2, pi/2].
        corner_m: rough front-left corner (x, y, z): the top vertex on the front face at its -y end.
        footprint_m: (along the front face, depth) of the top, m.
        vertices_base: the four top vertices (4, 3), m, from `detect_workspace`.
        groups_left: pickable groups estimated from the height (None if not asked for).
    """

    top_z_m: float
    yaw_rad: float
    corner_m: FloatArray
    footprint_m: tuple[float, float]
    vertices_base: FloatArray
    groups_left: int | None = None


def detect_workspace(
    ir: NDArray,
    depth: NDArray,
    intrinsics: tuple[float, float, float, float],
    tcp_pose: tuple[float, float, float, float, float, float],
    params: WorkspaceParams = WorkspaceParams(),
) -> FloatArray:
    """Top vertices of the workspace (the stack top) seen by the wrist ToF camera, in the robot base frame.

    `tcp_pose` is the pose of the ToF camera's OPTICAL frame (x along image columns, y along rows, z forward)
    in the robot base frame: the daemon passes FK(q) @ T_flange_tof, as (x, y, z) m and roll-pitch-yaw rad
    (R = Rz(yaw) Ry(pitch) Rx(roll), the paper's M_z M_y M_x).

    Args:
        ir: IR image (H, W), uint8 or uint16.
        depth: radial depth (H, W) uint16 mm; 0 and 65535 are invalid.
        intrinsics: (fx, fy, cx, cy) px.
        tcp_pose: (x, y, z, roll, pitch, yaw) of the camera in the base frame, m and rad.
        params: filter and plausibility settings (defaults: the paper's).

    Returns:
        (4, 3) top vertices, m, counter-clockwise from above, starting with the one nearest the base origin.

    Raises:
        FrameInvalid: shapes, dtypes, intrinsics or pose unusable, or no valid depth.
        WorkspaceNotFound: no IR contour, too few points, or an implausible box (`.context["reason"]`).
    """
    return detect_workspace_full(ir, depth, intrinsics, tcp_pose, params).vertices_base


def detect_workspace_full(
    ir: NDArray,
    depth: NDArray,
    intrinsics: tuple[float, float, float, float],
    tcp_pose: tuple[float, float, float, float, float, float],
    params: WorkspaceParams = WorkspaceParams(),
) -> WorkspaceResult:
    """`detect_workspace` with its by-products (top plane height, yaw, polygon, timings).

    Raises:
        FrameInvalid: as `detect_workspace`.
        WorkspaceNotFound: as `detect_workspace`.
    """
    return _Fast(ir, depth, intrinsics, tcp_pose, params).run()


def groups_left(top_z_m: float, pallet_top_z_m: float = -0.756, group_height_m: float = 0.12) -> int:
    """Pickable groups on the pallet from the stack top height (one base group is never picked)."""
    return max(0, round((top_z_m - pallet_top_z_m) / group_height_m) - 1)


def survey_stack(
    ir: NDArray,
    depth: NDArray,
    intrinsics: tuple[float, float, float, float],
    tcp_pose: tuple[float, float, float, float, float, float],
    *,
    footprint_m: tuple[float, float] = (0.90, 0.60),
    footprint_tol_m: float = 0.10,
    pallet_top_z_m: float | None = -0.756,
    group_height_m: float = 0.12,
    params: WorkspaceParams = WorkspaceParams(),
) -> StackSurvey:
    """Survey the stack from one ToF capture: top height, yaw, rough front-left corner, footprint.

    Args:
        ir, depth, intrinsics, tcp_pose: as `detect_workspace` (camera optical frame pose in the base frame).
        footprint_m: expected top (along the front face, depth), m.
        footprint_tol_m: largest accepted difference of each measured side from the expected one, m.
        pallet_top_z_m: pallet top height for the group count; None skips the count.
        group_height_m: height of one group, m.
        params: detector settings.

    Raises:
        FrameInvalid: as `detect_workspace`.
        WorkspaceNotFound: as `detect_workspace`, or a footprint that does not match the expected one
            (reason "implausible_box"; e.g. the top is only partly in view).
    """
    res = detect_workspace_full(ir, depth, intrinsics, tcp_pose, params)
    v = res.vertices_base
    e01 = v[1, :2] - v[0, :2]
    e12 = v[2, :2] - v[1, :2]
    best: tuple[float, float, float, float] | None = None
    # The stack's yaw is the rectangle's orientation up to quarter turns: pick the one whose sides match the
    # expected footprint (front face along local +y, depth along local +x), and prefer facing the robot.
    for edge in (e01, -e01, e12, -e12):
        yaw = math.atan2(-edge[0], edge[1])  # edge taken as the front direction (local +y)
        c, s = math.cos(yaw), math.sin(yaw)
        local = (v[:, :2] - v[:, :2].mean(axis=0)) @ np.array([[c, -s], [s, c]])
        depth_m = float(np.ptp(local[:, 0]))
        front_m = float(np.ptp(local[:, 1]))
        score = abs(front_m - footprint_m[0]) + abs(depth_m - footprint_m[1]) + 0.05 * abs(yaw)
        if best is None or score < best[0]:
            best = (score, yaw, front_m, depth_m)
    assert best is not None
    _, yaw, front_m, depth_m = best
    if abs(front_m - footprint_m[0]) > footprint_tol_m or abs(depth_m - footprint_m[1]) > footprint_tol_m:
        raise WorkspaceNotFound(
            f"box not plausible: footprint {front_m:.3f} x {depth_m:.3f} m, expected "
            f"{footprint_m[0]:.3f} x {footprint_m[1]:.3f} +- {footprint_tol_m:.3f}",
            reason="implausible_box",
            footprint_m=[front_m, depth_m],
        )
    c, s = math.cos(yaw), math.sin(yaw)
    local = v[:, :2] @ np.array([[c, -s], [s, c]])  # rotate by -yaw: the stack's own axes
    corner = v[int(np.argmin(local[:, 0] + local[:, 1]))].copy()
    corner[2] = res.top_z_m
    groups = None if pallet_top_z_m is None else groups_left(res.top_z_m, pallet_top_z_m, group_height_m)
    return StackSurvey(
        top_z_m=res.top_z_m,
        yaw_rad=yaw,
        corner_m=corner,
        footprint_m=(front_m, depth_m),
        vertices_base=v,
        groups_left=groups,
    )


# --- the fast path --------------------------------------------------------------------------------------------


class _Fast:
    """One run of the fast detector (scratch state for one frame; not reused)."""

    def __init__(
        self,
        ir: NDArray,
        depth: NDArray,
        intrinsics: tuple[float, float, float, float],
        tcp_pose: tuple[float, float, float, float, float, float],
        params: WorkspaceParams,
    ) -> None:
        validate_frame(ir, depth)
        self.K = check_intrinsics(intrinsics)
        self.T = tcp_matrix(tcp_pose)
        self.ir = ir
        self.depth = depth
        self.p = params
        self.h, self.w = depth.shape
        self.stage: dict[str, float] = {}

    # -- helpers on flat pixel indices --

    def _cam(self, flat: NDArray) -> NDArray[np.float32]:
        """Optical-frame points of pixels (any shape), m."""
        w_m = self.dflat[flat].astype(np.float32) * np.float32(1e-3)
        return self.rays_flat[flat] * w_m[..., None]

    def _base(self, flat: NDArray) -> FloatArray:
        return self._cam(flat).astype(np.float64) @ self.T[:3, :3].T + self.T[:3, 3]

    def _neighbours(self, flat: NDArray, k: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Squared distances (M, (2k+1)^2 - 1) from each pixel's point to the valid points in its window.

        Invalid or outside pixels get +inf. Also returns |P| (M,) of the centre points.
        """
        r = np.arange(-k, k + 1)
        dr, dc = np.meshgrid(r, r, indexing="ij")
        off = (dr * self.w + dc).ravel()
        keep = off != 0
        off, dr, dc = off[keep], dr.ravel()[keep], dc.ravel()[keep]
        row, col = np.divmod(flat, self.w)
        inside = (
            (row[:, None] + dr >= 0)
            & (row[:, None] + dr < self.h)
            & (col[:, None] + dc >= 0)
            & (col[:, None] + dc < self.w)
        )
        nb = np.where(inside, flat[:, None] + off, 0)
        ok = inside & self.vflat[nb]
        pc = self._cam(flat)
        pn = self._cam(nb)
        d2 = ((pn - pc[:, None, :]) ** 2).sum(axis=-1)
        d2[~ok] = np.inf
        return d2, np.sqrt((pc * pc).sum(axis=-1))

    def _window_for(self, flat: NDArray, dist_m: NDArray, rng_m: NDArray) -> NDArray[np.int64]:
        """Smallest window half-size that holds every point within `dist_m` of each pixel's point.

        A point P at range |P| is at least |P| sin(theta) from any ray at angle theta from its own; rays k + 1
        pixels away (Chebyshev) are at least (k + 1) cos^2(alpha) / f_max apart in angle, alpha = off-axis angle.
        """
        f_max = max(self.K[0], self.K[1])
        cos_a = np.clip(self.rays_flat[flat, 2], 0.05, 1.0).astype(np.float64)
        ratio = np.clip(dist_m / np.maximum(rng_m, 1e-6), 0.0, 1.0)
        theta = np.arcsin(ratio)
        return np.ceil(theta * f_max / (cos_a * cos_a)).astype(np.int64)

    def _filters(self, flat: NDArray, k_max: int = 12) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """Radial-filter verdict and 45-neighbour mean distance per pixel, exact within windows up to k_max."""
        n = len(flat)
        keep = np.zeros(n, dtype=bool)
        mean_d = np.full(n, np.inf)
        if n == 0:
            return keep, mean_d
        k = 5
        todo = np.arange(n)
        r2 = self.p.radius_m**2
        need = self.p.radius_min_points
        kk = self.p.stat_neighbors - 1  # the point itself is one of its 45 neighbours (distance 0)
        while len(todo):
            d2, rng = self._neighbours(flat[todo], k)
            cnt = (d2 < r2).sum(axis=1)
            m = d2.shape[1]
            if m >= kk:
                part = np.partition(d2, kk - 1, axis=1)[:, :kk]
                dk = np.sqrt(part.max(axis=1))
                md = np.sqrt(part).sum(axis=1) / (kk + 1)
            else:
                dk = np.full(len(todo), np.inf)
                md = dk
            need_k = self._window_for(flat[todo], np.maximum(np.where(np.isfinite(dk), dk, 0.0), self.p.radius_m), rng)
            done = (need_k <= k) | (k >= k_max)
            idx = todo[done]
            keep[idx] = cnt[done] >= need
            mean_d[idx] = md[done]
            todo = todo[~done]
            k = min(k_max, max(k + 3, int(need_k[~done].max(initial=0))))
        return keep, mean_d

    def _in_cluster(self, pts: FloatArray) -> NDArray[np.bool_]:
        """Whether each point's voxel, or one of its 26 neighbours, is in the largest voxel component."""
        key = np.floor((pts - self.vox_origin) / self.p.cluster_eps_m).astype(np.int64)
        inside = np.all((key >= 0) & (key < np.array(self.cluster_grid.shape)), axis=1)
        out = np.zeros(len(pts), dtype=bool)
        k = key[inside]
        out[inside] = self.cluster_grid[k[:, 0], k[:, 1], k[:, 2]]
        return out

    def _survives(self, flat: NDArray, pts: FloatArray) -> NDArray[np.bool_]:
        keep, mean_d = self._filters(flat)
        return keep & (mean_d < self.stat_thr) & self._in_cluster(pts)

    # -- the pipeline --

    def run(self) -> WorkspaceResult:
        p = self.p
        t0 = time.perf_counter()
        mask, poly = segment_ir(self.ir, p)
        t1 = time.perf_counter()
        self.stage["segment"] = (t1 - t0) * 1e3

        valid = (mask > 0) & (self.depth != 0) & (self.depth != 65535)
        self.vflat = valid.ravel()
        self.dflat = self.depth.ravel()
        self.rays_flat = unit_rays((self.h, self.w), self.K).reshape(-1, 3)
        n_valid = int(np.count_nonzero(self.vflat))
        if n_valid < p.min_points:
            raise WorkspaceNotFound(f"{n_valid} valid depth points in the mask < {p.min_points}", reason="too_few_points")

        # Coarse subsample: 1 in 16 pixels, for the cluster, the rough box and the candidate thresholds.
        sub = np.zeros_like(valid)
        sub[::_SUB, ::_SUB] = valid[::_SUB, ::_SUB]
        flat_c = np.flatnonzero(sub)
        pts_c = self._base(flat_c)
        t2 = time.perf_counter()
        self.stage["deproject"] = (t2 - t1) * 1e3

        self._cluster_coarse(pts_c)
        in_c = self._in_cluster(pts_c)
        flat_c, pts_c = flat_c[in_c], pts_c[in_c]
        if len(flat_c) * _SUB * _SUB < p.min_points:
            raise WorkspaceNotFound("largest cluster too small", reason="too_few_points", points=len(flat_c) * 16)
        t3 = time.perf_counter()
        self.stage["cluster"] = (t3 - t2) * 1e3

        # Statistical threshold: mean + 2 sigma of the neighbour mean distance over radial survivors.
        rng = np.random.default_rng(0)
        all_valid = np.flatnonzero(self.vflat)
        sample = all_valid[rng.choice(len(all_valid), size=min(_STAT_SAMPLE, len(all_valid)), replace=False)]
        keep_s, md_s = self._filters(sample)
        md_s = md_s[keep_s & np.isfinite(md_s)]
        if len(md_s) < 10:
            raise WorkspaceNotFound("almost no point survives the radial filter", reason="too_few_points")
        self.stat_thr = float(md_s.mean() + p.stat_std_ratio * md_s.std(ddof=1))
        t4 = time.perf_counter()
        self.stage["statistical"] = (t4 - t3) * 1e3

        z_max = self._highest(pts_c)
        t5 = time.perf_counter()
        self.stage["top"] = (t5 - t4) * 1e3

        hull_xy = self._hull(flat_c, pts_c)
        vertices = box_top_vertices(hull_xy, z_max, p)
        t6 = time.perf_counter()
        self.stage["hull_box"] = (t6 - t5) * 1e3

        # The plane of the top: median height of the subsample's cluster points near the box top.
        zc = pts_c[:, 2]
        near = zc > z_max - 0.03
        top_z = float(np.median(zc[near])) if np.any(near) else z_max
        e = vertices[1] - vertices[0]
        self.stage["total"] = (time.perf_counter() - t0) * 1e3
        return WorkspaceResult(
            vertices_base=vertices,
            top_z_m=top_z,
            yaw_rad=math.atan2(e[1], e[0]),
            polygon_px=poly,
            n_points=n_valid,
            stage_ms=self.stage,
        )

    def _cluster_coarse(self, pts_c: FloatArray) -> None:
        eps = self.p.cluster_eps_m
        lo = pts_c.min(axis=0) - eps
        key = np.floor((pts_c - lo) / eps).astype(np.int64)
        shape = tuple(int(s) for s in key.max(axis=0) + 2)
        if math.prod(shape) > 20_000_000:
            raise WorkspaceNotFound("cloud spans an implausible volume", reason="implausible_box", shape=shape)
        count = np.zeros(shape, dtype=np.int32)
        np.add.at(count, (key[:, 0], key[:, 1], key[:, 2]), 1)
        occupied = count >= 2
        labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), dtype=bool))
        if n == 0:
            raise WorkspaceNotFound("no cluster in the cloud", reason="too_few_points")
        sizes = ndimage.sum_labels(count, labels, index=np.arange(1, n + 1))
        largest = labels == (int(np.argmax(sizes)) + 1)
        self.cluster_grid = ndimage.binary_dilation(largest, structure=np.ones((3, 3, 3), dtype=bool))
        self.vox_origin = lo

    def _highest(self, pts_c: FloatArray) -> float:
        """The highest point that survives both filters and is in the cluster (exact; see module doc)."""
        R, t = self.T[:3, :3], self.T[:3, 3]
        rz = cv2.transform(unit_rays((self.h, self.w), self.K), R[2:3].astype(np.float32).reshape(1, 3))
        z_img = rz.reshape(-1) * (self.dflat.astype(np.float32) * np.float32(1e-3)) + np.float32(t[2])
        z_img[~self.vflat] = -np.inf
        # Start above the subsample's 99th percentile and go lower only if nothing there survives.
        for q in (99.0, 95.0, 80.0, 0.0):
            thr = float(np.percentile(pts_c[:, 2], q)) if q > 0 else -np.inf
            cand = np.flatnonzero(z_img > thr)
            cand = cand[np.argsort(-z_img[cand], kind="stable")]
            for s in range(0, len(cand), _Z_BATCH):
                batch = cand[s : s + _Z_BATCH]
                ok = self._survives(batch, self._base(batch))
                if np.any(ok):
                    return float(z_img[batch[int(np.argmax(ok))]])
            z_img[cand] = -np.inf  # all checked and rejected
        raise WorkspaceNotFound("no point survives the filters", reason="too_few_points")

    def _hull(self, flat_c: NDArray, pts_c: FloatArray) -> FloatArray:
        """Hull (xy) of the points that survive the filters and lie in the cluster (exact; see module doc)."""
        corners, _ = min_area_rect(pts_c[:, :2])
        centre = corners.mean(axis=0)
        R, t = self.T[:3, :3].astype(np.float32), self.T[:3, 3]
        rays = unit_rays((self.h, self.w), self.K)
        rxy = cv2.transform(rays, R[:2]).reshape(-1, 2)
        w_m = (self.dflat.astype(np.float32) * np.float32(1e-3))[:, None]
        xy = rxy * w_m + t[:2].astype(np.float32)
        checked = np.zeros(len(self.dflat), dtype=bool)
        alive = self.vflat.copy()
        for margin in (0.03, 0.08, 0.2, 10.0):
            inner = centre + (corners - centre) * np.maximum(0.0, 1.0 - margin / np.linalg.norm(corners - centre, axis=1))[:, None]
            band = np.flatnonzero(alive & ~_inside_convex(xy, inner))
            while True:
                hull_idx = cv2.convexHull(xy[band], returnPoints=False).reshape(-1)
                vert = band[hull_idx]
                new = vert[~checked[vert]]
                if len(new) == 0:
                    break
                ok = self._survives(new, self._base(new))
                checked[new] = True
                dead = new[~ok]
                if len(dead):
                    alive[dead] = False
                    band = band[alive[band]]
                if len(band) < 3:
                    break
            if len(band) >= 3:
                hull_xy = xy[band[cv2.convexHull(xy[band], returnPoints=False).reshape(-1)]].astype(np.float64)
                if np.all(_inside_convex(inner.astype(np.float32), hull_xy)):
                    return hull_xy
        raise WorkspaceNotFound("no hull survives the filters", reason="too_few_points")


def _inside_convex(xy: NDArray, poly: NDArray) -> NDArray[np.bool_]:
    """Whether points (N, 2) lie inside a convex polygon (K, 2), either orientation."""
    poly = np.asarray(poly, dtype=np.float64)
    a = poly
    b = np.roll(poly, -1, axis=0)
    area2 = np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    sign = 1.0 if area2 >= 0 else -1.0
    inside = np.ones(len(xy), dtype=bool)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        cross = (bx - ax) * (xy[:, 1] - ay) - (by - ay) * (xy[:, 0] - ax)
        inside &= sign * cross >= 0
    return inside
