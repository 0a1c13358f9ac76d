"""Workspace (stack top) detection from one wrist ToF capture, after paper 001.

The paper's pipeline: segment the IR image in 2D (Suzuki-Abe border following, largest contour, Douglas-Peucker
polygon), mask the depth image with it, convert the masked pixels to 3D (equations 1-3, radial depth), move
them into the robot base frame with the camera pose (equations 4-6), drop outliers with a radial filter (5
points in 7 mm) and a statistical filter (45 neighbours, mean + 2 sigma), keep the largest cluster, fit a
bounding box based on the convex hull and report its four top vertices.

`cellctl.vision.workspace_reference` runs those steps literally on Open3D (seconds per frame). This module
gives the same answer much faster by noticing what the answer depends on: the box is the minimum-area
rectangle of the cleaned cloud's xy convex hull (vertical box axis: base z is up, the pallet is level), topped
at the cloud's highest point. Only the points that can be a hull vertex or the highest point matter; the
filters are evaluated for those points alone, with their neighbours found in the depth image's pixel grid
inside windows proven large enough from the ray geometry (a point at range r is at least r sin(theta) from any
ray theta away). Every point outside the final hull or above the final top must be proven rejected, and it is:

1. Segment the IR image (shared with the reference) and build the point image (cached unit rays x radial
   depth) in the optical and base frames.
2. Largest cluster: 26-connected components of occupied `cluster_eps_m` voxels of a 1-in-16 pixel subsample
   (voxels with a single subsample point are empty, so sparse flying pixels do not bridge clusters).
3. Statistical threshold (mean + 2 sigma of the 45-neighbour mean distance over radial survivors) from a
   fixed random sample of pixels, with each sampled point's neighbours checked against the radial filter.
4. Highest point: candidates in descending z, checked in batches, until one survives both filters and lies
   in the cluster; everything above it was checked and rejected.
5. Hull: QuickHull over the pixels of a band along the subsample's hull, with survival evaluated lazily: the
   farthest point beyond an edge that survives becomes a vertex, everything farther was rejected, points in
   the triangles of proven survivors are dropped unchecked. If the hull does not contain the band's inner
   polygon, the hull is redone over all points.

Verdicts use certificates where they exist: a pass on a subset of the neighbours is a pass (the true mean
can only be smaller), a lower bound of the mean at or above the threshold is a reject, and a radial count
bounded from the range image alone (|P_i - P_j|^2 = (r_i - r_j)^2 + 4 r_i r_j sin^2(theta / 2)) rejects most
noise spikes with one gather. What remains approximate against the reference: the statistical threshold is
estimated from a sample (about 1 % of it, which moves vertices by up to about a millimetre), the cluster is a
voxel approximation of DBSCAN, and the hull band assumes no valid pixel jumps more than 3 cm in xy away from
every subsample neighbour within a few pixels. `bench/workspace.py` measures the difference to the reference.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from cellctl.faults import WorkspaceNotFound
from cellctl.vision.workspace_common import (
    WorkspaceParams,
    box_top_vertices,
    check_intrinsics,
    footprint_fill,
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
_Z_BATCH = 512  # highest-point candidates checked per batch
_K0 = 6  # first pixel window half-size of the neighbour search
_K_MAX = 12  # largest window half-size (a 25 x 25 pixel window)
_PAD = _K_MAX
_BAND_M = 0.03  # margin of the hull band inside the subsample's hull, m


class _BandTooNarrow(Exception):
    """Internal: the hull band was too narrow for this frame; the hull is recomputed over all points."""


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
    footprint_tol_m: float = 0.03,
    min_fill: float = 0.85,
    pallet_top_z_m: float | None = -0.756,
    group_height_m: float = 0.12,
    params: WorkspaceParams = WorkspaceParams(),
) -> StackSurvey:
    """Survey the stack from one ToF capture: top height, yaw, rough front-left corner, footprint.

    Args:
        ir, depth, intrinsics, tcp_pose: as `detect_workspace` (camera optical frame pose in the base frame).
        footprint_m: expected top (along the front face, depth), m.
        footprint_tol_m: largest accepted difference of each measured side from the expected one, m.
        min_fill: smallest accepted hull-to-footprint area ratio (a lower one means part of the top is hidden
            by the tool or out of view, which skews the box).
        pallet_top_z_m: pallet top height for the group count; None skips the count.
        group_height_m: height of one group, m.
        params: detector settings.

    Raises:
        FrameInvalid: as `detect_workspace`.
        WorkspaceNotFound: as `detect_workspace`, or (reason "implausible_box") a footprint that does not
            match the expected one, or a hull that fills less than `min_fill` of the box (part of the top
            hidden or out of view, or too dim at the far side to pass the IR threshold).
    """
    res = detect_workspace_full(ir, depth, intrinsics, tcp_pose, params)
    if res.fill < min_fill:
        raise WorkspaceNotFound(
            f"box not plausible: the top fills {res.fill:.3f} of its box (< {min_fill}); part of it is hidden "
            "or out of view",
            reason="implausible_box",
            fill=res.fill,
        )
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

    # -- helpers on pixel indices (flat indices into the padded point image) --

    def _base(self, pflat: NDArray) -> FloatArray:
        return self.pcam_flat[pflat].astype(np.float64) @ self.T[:3, :3].T + self.T[:3, 3]

    def _offsets(self, k: int) -> NDArray[np.int64]:
        if k not in self._off_cache:
            r = np.arange(-k, k + 1)
            dr, dc = np.meshgrid(r, r, indexing="ij")
            off = (dr * self.wp + dc).ravel()
            self._off_cache[k] = off[off != 0]
        return self._off_cache[k]

    def _window_d2(self, pflat: NDArray, k: int) -> NDArray[np.float32]:
        """Squared distances (M, (2k+1)^2 - 1) from each pixel's point to the points of its pixel window.

        Pixels outside the mask, invalid or in the padding hold the camera origin, at least the minimum range
        away from every real point: they never count as neighbours.
        """
        nb = pflat[:, None] + self._offsets(k)
        d2 = np.zeros(nb.shape, dtype=np.float32)
        for plane in self.planes:  # three scalar gathers are much faster than one gather of 3-vectors
            diff = plane.take(nb) - plane.take(pflat)[:, None]
            d2 += diff * diff
        return d2

    def _window_for(self, pflat: NDArray, dist_m: NDArray) -> NDArray[np.int64]:
        """Smallest window half-size that holds every point within `dist_m` of each pixel's point.

        A point P at range |P| is at least |P| sin(theta) from any ray at angle theta from its own; rays k + 1
        pixels away (Chebyshev) are at least (k + 1) cos^2(alpha') / f_max apart in angle, with alpha' the
        off-axis angle plus the largest window's extent (`_ang_per_px`).
        """
        r = self.range_flat[pflat]
        theta = np.arcsin(np.clip(dist_m / np.maximum(r, 1e-6), 0.0, 1.0))
        return np.ceil(theta / self.ang_flat[pflat]).astype(np.int64)

    def _outside_distance(self, pflat: NDArray, k: int) -> NDArray[np.float32]:
        """Lower bound on the distance from each pixel's point to any point outside its (2k+1)^2 window."""
        theta = np.minimum((k + 1) * self.ang_flat[pflat], np.float32(math.pi / 2))
        return self.range_flat[pflat] * np.sin(theta)

    def _radial_ok(self, pflat: NDArray) -> NDArray[np.bool_]:
        """Radial-filter verdict of pixels (any shape), cached; pixels without a point are rejects."""
        flat = pflat.ravel()
        v = self.radial[flat]
        unknown = flat[v == 0]
        if len(unknown):  # de-duplicate without sorting: keep the pixels whose stamp is their own position
            pos = np.arange(len(unknown))
            self._stamp[unknown] = pos
            unknown = unknown[self._stamp[unknown] == pos]
        if len(unknown):
            r2 = self.p.radius_m**2
            need = self.p.radius_min_points
            # Enough neighbours in the 5x5 window already prove a pass; otherwise count in a window proven to
            # hold every point within the radius.
            cnt = np.count_nonzero(self._window_d2(unknown, 2) < r2, axis=1)
            verdict = np.where(cnt >= need, 1, 0).astype(np.int8)
            rest = np.flatnonzero(verdict == 0)
            if len(rest):
                k_r = self._window_for(unknown[rest], np.full(len(rest), self.p.radius_m))
                for k in np.unique(np.clip(k_r, 2, _K_MAX)):
                    sel = rest[np.clip(k_r, 2, _K_MAX) == k]
                    c = np.count_nonzero(self._window_d2(unknown[sel], int(k)) < r2, axis=1)
                    verdict[sel] = np.where(c >= need, 1, -1)
            self.radial[unknown] = verdict
            v = self.radial[flat]
        return (v == 1).reshape(pflat.shape)

    def _filters(
        self, pflat: NDArray, cascade: bool = True
    ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
        """Radial-filter verdict and 45-neighbour mean distance (among radial survivors) per pixel.

        The radial count is over all points (Open3D filters the whole cloud); the statistical filter runs on the
        radial survivors, so neighbours that fail the radial filter are dropped from the 45 (their own verdicts
        are computed and cached). Decided from a pixel window when it provably suffices: enough neighbours
        within the radius, a mean over a subset that is already below the threshold (the true mean can only be
        smaller), a lower bound of the mean at or above it, or a window holding every one of the 45 nearest.
        Otherwise the window grows (up to `_K_MAX`; a point whose 45 nearest are not all inside the largest
        window, e.g. in a small isolated group, is undecided there and counts as a reject).

        Returns:
            (radial verdict, mean distance for the decision (exact, or an upper bound), mean distance estimate
            for statistics (exact, or the lower bound where the window was too small)).
        """
        n = len(pflat)
        keep = np.zeros(n, dtype=bool)
        mean_d = np.full(n, np.inf)
        mean_lo = np.full(n, np.inf)
        r2 = self.p.radius_m**2
        need = self.p.radius_min_points
        kk = self.p.stat_neighbors - 1  # the point itself is one of its 45 neighbours (distance 0)
        todo = np.arange(n)
        k = _K0
        while len(todo):
            pf = pflat[todo]
            d2 = self._window_d2(pf, k)
            cnt = np.count_nonzero(d2 < r2, axis=1)
            k_radius = self._window_for(pf, np.full(len(todo), self.p.radius_m))
            radial_final = k_radius <= k
            cand = cnt >= need  # may survive the radial filter: its statistics matter
            off = self._offsets(k)
            # Dropping neighbours only raises the mean: a point already rejected on all neighbours needs no
            # neighbour verdicts.
            d_out = self._outside_distance(pf, k)
            part0 = np.partition(d2, kk - 1, axis=1)[:, :kk]
            lower0 = np.minimum(np.sqrt(part0), d_out[:, None].astype(np.float32)).sum(axis=1) / (kk + 1)
            rows = np.flatnonzero(cand & ((lower0 < self.stat_thr) | (self.stat_thr == -np.inf)))
            if not cascade:
                rows = rows[:0]
            for _ in range(6):  # drop radial rejects from the nearest neighbours until the nearest all pass
                if len(rows) == 0:
                    break
                nn = np.argpartition(d2[rows], kk - 1, axis=1)[:, :kk]
                ok = self._radial_ok(pf[rows][:, None] + off[nn]) | ~np.isfinite(np.take_along_axis(d2[rows], nn, 1))
                bad_r, bad_c = np.nonzero(~ok)
                if len(bad_r) == 0:
                    break
                d2[rows[bad_r], nn[bad_r, bad_c]] = np.inf
                rows = np.unique(rows[bad_r])
            part = np.minimum(np.partition(d2, kk - 1, axis=1)[:, :kk], np.float32(1e8))
            dk = np.sqrt(part.max(axis=1)).astype(np.float64)
            md = np.sqrt(part).sum(axis=1) / (kk + 1)
            need_k = self._window_for(pf, np.maximum(dk, self.p.radius_m))
            # Anything outside the window is at least d_out away, so the true j-th nearest distance is at least
            # min(window's j-th, d_out): a mean of those at or above the threshold is a proven reject.
            lower = np.minimum(np.sqrt(part), d_out[:, None].astype(np.float32)).sum(axis=1) / (kk + 1)
            stat_known = self.stat_thr > -np.inf  # while estimating the threshold, means must be exact
            rejected = (radial_final & ~cand) | (stat_known & (lower >= self.stat_thr))
            exact = need_k <= k
            passed = cand & (md < self.stat_thr)
            done = rejected | exact | passed | (k >= _K_MAX)
            keep[todo[done]] = cand[done]
            mean_d[todo[done]] = np.where(exact[done], md[done], np.maximum(md[done], lower[done]))
            mean_lo[todo[done]] = np.where(exact[done], md[done], lower[done])
            todo = todo[~done]
            k = min(_K_MAX, max(k + 2, int(need_k[~done].max(initial=0))))
        return keep, mean_d, mean_lo

    def _in_cluster(self, pts: FloatArray) -> NDArray[np.bool_]:
        """Whether each point's voxel, or one of its 26 neighbours, is in the largest voxel component."""
        key = np.floor((pts - self.vox_origin) / self.p.cluster_eps_m).astype(np.int64)
        inside = np.all((key >= 0) & (key < np.array(self.cluster_grid.shape)), axis=1)
        out = np.zeros(len(pts), dtype=bool)
        k = key[inside]
        out[inside] = self.cluster_grid[k[:, 0], k[:, 1], k[:, 2]]
        return out

    def _quick_reject(self, pflat: NDArray) -> NDArray[np.bool_]:
        """Radial rejects proven from the range image alone (one gather per neighbour instead of three).

        For points at ranges r_i, r_j on rays theta apart, |P_i - P_j|^2 = (r_i - r_j)^2 + 4 r_i r_j
        sin^2(theta / 2) exactly; with theta bounded from below by the pixel distance this bounds every distance
        from below, so fewer than `radius_min_points` pixels passing the bound is a proven reject.
        """
        pc = self.pcam_flat[pflat].astype(np.float64)
        r_i = np.sqrt((pc * pc).sum(axis=1))
        k = int(np.clip(self._window_for(pflat, np.full(len(pflat), self.p.radius_m)).max(initial=1), 1, _K_MAX))
        if k not in self._disk_cache:
            rr = np.arange(-k, k + 1)
            dr, dc = np.meshgrid(rr, rr, indexing="ij")
            rho = np.hypot(dr, dc).ravel()
            sel = (rho > 0) & (rho <= k + 1)
            self._disk_cache[k] = ((dr.ravel() * self.wp + dc.ravel())[sel], rho[sel])
        off, rho = self._disk_cache[k]
        alpha = np.arccos(np.clip(pc[:, 2] / np.maximum(r_i, 1e-9), 0.0, 1.0)) + (k + 1) / self.f_max
        scale = np.cos(np.minimum(alpha, math.pi / 2 - 1e-3)) ** 2 / self.f_max  # rad per pixel, lower bound
        s2 = np.sin(np.outer(scale, rho) / 2.0) ** 2
        r_j = self.range_flat.take(pflat[:, None] + off)
        r_i32 = r_i.astype(np.float32)[:, None]
        d2_lb = (r_i32 - r_j) ** 2 + 4.0 * r_i32 * r_j * s2.astype(np.float32)
        return np.count_nonzero(d2_lb < self.p.radius_m**2, axis=1) < self.p.radius_min_points

    def _survives(self, pflat: NDArray) -> NDArray[np.bool_]:
        out = np.zeros(len(pflat), dtype=bool)
        live = np.flatnonzero(~self._quick_reject(pflat))
        if len(live):
            keep, mean_d, _ = self._filters(pflat[live])
            out[live] = keep & (mean_d < self.stat_thr) & self._in_cluster(self._base(pflat[live]))
        return out

    # -- the pipeline --

    def run(self) -> WorkspaceResult:
        p = self.p
        t0 = time.perf_counter()
        mask, poly = segment_ir(self.ir, p, self.depth)
        t1 = time.perf_counter()
        self.stage["segment"] = (t1 - t0) * 1e3

        # Out-of-range values carry no range (the paper drops them); returns nearer than `min_range_m` are the
        # robot's own tool: a handful of those would dominate the statistical filter's spread.
        valid = (mask > 0) & (self.depth != 0) & (self.depth != 65535) & (self.depth >= p.min_range_mm)
        n_valid = int(np.count_nonzero(valid))
        if n_valid < p.min_points:
            raise WorkspaceNotFound(
                f"{n_valid} valid depth points in the mask < {p.min_points}", reason="too_few_points"
            )
        # Point image in the optical frame (radial depth times unit ray), zero where there is no cloud point,
        # padded so that pixel windows never leave the array; and the same points in the base frame.
        w_m = np.where(valid, self.depth, 0).astype(np.float32) * np.float32(1e-3)
        pcam = cv2.multiply(unit_rays((self.h, self.w), self.K), cv2.merge([w_m, w_m, w_m]))
        pbase = cv2.transform(pcam, self.T[:3, :].astype(np.float32))
        padded = cv2.copyMakeBorder(pcam, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_CONSTANT, value=(0.0, 0.0, 0.0))
        self.wp = self.w + 2 * _PAD
        self.pcam_flat = padded.reshape(-1, 3)
        # Neighbour searches read coordinate planes in which pixels without a point lie 10 km away: never a
        # neighbour, and a window short of real neighbours shows up as a huge k-th distance (not exact).
        vpad_b = cv2.copyMakeBorder(valid.astype(np.uint8), _PAD, _PAD, _PAD, _PAD, cv2.BORDER_CONSTANT, value=0)
        far = vpad_b.ravel() == 0
        self.planes = []
        for i in range(3):
            plane = np.ascontiguousarray(padded[:, :, i]).ravel()
            plane[far] = np.float32(1e4)
            self.planes.append(plane)
        rpad = np.where(valid, self.depth, 0).astype(np.float32) * np.float32(1e-3)
        self.range_flat = cv2.copyMakeBorder(rpad, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_CONSTANT, value=0.0).ravel()
        self._disk_cache: dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        self.f_max = max(self.K[0], self.K[1])
        # Lower bound of the angle between neighbouring pixels' rays, per pixel: cos^2 of the off-axis angle
        # (widened by the largest window) over the focal length.
        self.ang_flat = _ray_spacing((self.h, self.w), self.K)
        self._stamp = np.zeros(self.pcam_flat.shape[0], dtype=np.int64)
        self._off_cache: dict[int, NDArray[np.int64]] = {}
        self.stat_thr = -np.inf  # no pass certificates until the threshold is known
        # Cached radial verdicts per padded pixel: 0 unknown, 1 survives, -1 rejected (or no point there).
        self.radial = np.full(self.pcam_flat.shape[0], -1, dtype=np.int8)
        self.radial[~far] = 0

        def to_pad(flat: NDArray) -> NDArray[np.int64]:
            r, c = np.divmod(flat, self.w)
            return (r + _PAD) * self.wp + (c + _PAD)

        self.to_pad = to_pad
        # Coarse subsample: 1 in 16 pixels, for the cluster, the rough box and the candidate thresholds.
        sub = np.zeros_like(valid)
        sub[::_SUB, ::_SUB] = valid[::_SUB, ::_SUB]
        flat_c = np.flatnonzero(sub)
        flat_all_c = flat_c
        pts_c = pbase.reshape(-1, 3)[flat_c].astype(np.float64)
        pts_all_c = pts_c
        t2 = time.perf_counter()
        self.stage["deproject"] = (t2 - t1) * 1e3

        self._cluster_coarse(pts_c)
        in_c = self._in_cluster(pts_c)
        pts_c = pts_c[in_c]
        if len(pts_c) * _SUB * _SUB < p.min_points:
            raise WorkspaceNotFound("largest cluster too small", reason="too_few_points", points=len(pts_c) * 16)
        t3 = time.perf_counter()
        self.stage["cluster"] = (t3 - t2) * 1e3

        # Statistical threshold: mean + 2 sigma of the neighbour mean distance over radial survivors.
        rng = np.random.default_rng(0)
        # A uniform sample of valid pixels: uniform positions in the mask's bounding box, kept where valid.
        vr, vc = np.nonzero(sub)
        r0, r1, c0, c1 = max(0, vr.min() - _SUB), vr.max() + _SUB, max(0, vc.min() - _SUB), vc.max() + _SUB
        frac = max(n_valid / float((r1 - r0 + 1) * (c1 - c0 + 1)), 0.02)
        n_draw = int(min(2_000_000, 3 * p.stat_sample / frac))
        rows = rng.integers(r0, min(r1, self.h - 1) + 1, n_draw)
        cols = rng.integers(c0, min(c1, self.w - 1) + 1, n_draw)
        sample = rows * self.w + cols
        sample = np.unique(sample[valid.ravel()[sample]])
        sample = sample[rng.permutation(len(sample))[: p.stat_sample]]
        # Two-phase (regression) estimate of the mean and spread over radial survivors: a cheap proxy from a
        # 9x9 pixel window for the large sample, corrected by the exact values (proven windows, neighbours'
        # radial verdicts) on a subsample. Unbiased whatever the proxy; precise because the two correlate.
        ps = to_pad(sample)
        d2 = self._window_d2(ps, 4)
        kk = p.stat_neighbors - 1
        s_px = (np.count_nonzero(d2 < p.radius_m**2, axis=1) >= p.radius_min_points).astype(np.float64)
        d_out = self._outside_distance(ps, 4).astype(np.float32)[:, None]
        y_px = np.minimum(np.sqrt(np.partition(d2, kk - 1, axis=1)[:, :kk]), d_out).sum(axis=1) / (kk + 1)
        y_px = y_px.astype(np.float64) * s_px
        n2 = min(p.stat_subsample, len(ps))
        keep_ex, _, md_ex = self._filters(ps[:n2])
        s_ex = keep_ex.astype(np.float64)
        y_ex = np.where(keep_ex, md_ex, 0.0)
        if not np.all(np.isfinite(y_ex)) or s_ex.sum() < 10:
            raise WorkspaceNotFound("almost no point survives the radial filter", reason="too_few_points")

        def two_phase(proxy: NDArray, exact: NDArray) -> float:
            return float(proxy.mean() + (exact - proxy[:n2]).mean())

        frac = two_phase(s_px, s_ex)
        mean = two_phase(y_px, y_ex) / frac
        second = two_phase(y_px**2, y_ex**2) / frac
        n_s = frac * n_valid
        std = math.sqrt(max(second - mean * mean, 0.0) * n_s / max(n_s - 1, 1))
        self.stat_thr = float(mean + p.stat_std_ratio * std)
        t4 = time.perf_counter()
        self.stage["statistical"] = (t4 - t3) * 1e3

        z_flat = pbase[:, :, 2].ravel().copy()
        z_flat[~valid.ravel()] = -np.inf
        z_max = self._highest(z_flat, pts_c)
        t5 = time.perf_counter()
        self.stage["top"] = (t5 - t4) * 1e3

        xy_img = pbase[:, :, :2].reshape(-1, 2)
        band = self._band(valid, sub, flat_all_c, pts_all_c, pts_c)
        try:
            hull_xy = self._hull(xy_img, band)
        except _BandTooNarrow:
            hull_xy = self._hull(xy_img, (np.flatnonzero(valid), np.empty((0, 2))))
        vertices = box_top_vertices(hull_xy, z_max, p)
        t6 = time.perf_counter()
        self.stage["hull_box"] = (t6 - t5) * 1e3

        # The plane of the top: median height of the subsample's cluster points near the box top.
        zc = pts_c[:, 2]
        near = zc > z_max - 0.03
        top_z = float(np.median(zc[near])) if np.any(near) else z_max
        e = vertices[1] - vertices[0]
        fill = footprint_fill(hull_xy, vertices)
        self.stage["total"] = (time.perf_counter() - t0) * 1e3
        return WorkspaceResult(
            vertices_base=vertices,
            top_z_m=top_z,
            yaw_rad=math.atan2(e[1], e[0]),
            polygon_px=poly,
            n_points=n_valid,
            fill=fill,
            stage_ms=self.stage,
        )

    def _cluster_coarse(self, pts_c: FloatArray) -> None:
        eps = self.p.cluster_eps_m
        lo = pts_c.min(axis=0) - eps
        key = np.floor((pts_c - lo) / eps).astype(np.int64)
        shape = tuple(int(s) for s in key.max(axis=0) + 2)
        if math.prod(shape) > 20_000_000:
            raise WorkspaceNotFound("cloud spans an implausible volume", reason="implausible_box", shape=shape)
        lin = np.ravel_multi_index((key[:, 0], key[:, 1], key[:, 2]), shape)
        count = np.bincount(lin, minlength=math.prod(shape)).reshape(shape)
        occupied = count >= 2
        labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), dtype=bool))
        if n == 0:
            raise WorkspaceNotFound("no cluster in the cloud", reason="too_few_points")
        sizes = np.bincount(labels.ravel(), weights=count.ravel(), minlength=n + 1)[1:]
        best = int(np.argmax(sizes)) + 1
        sl = ndimage.find_objects(labels, max_label=best)[best - 1]
        # Dilate only around the largest component (the grid can be large when clutter spans the view).
        lo_i = [max(0, x.start - 1) for x in sl]
        hi_i = [min(n_, x.stop + 1) for x, n_ in zip(sl, shape, strict=True)]
        crop = tuple(slice(a, b) for a, b in zip(lo_i, hi_i, strict=True))
        grid = np.zeros(shape, dtype=bool)
        grid[crop] = ndimage.binary_dilation(labels[crop] == best, structure=np.ones((3, 3, 3), dtype=bool))
        self.cluster_grid = grid
        self.vox_origin = lo

    def _highest(self, z_flat: NDArray, pts_c: FloatArray) -> float:
        """The highest point that survives both filters and is in the cluster (exact; see module doc)."""
        # Start above the subsample's 99th percentile and go lower only if nothing there survives.
        for q in (99.0, 95.0, 80.0, 0.0):
            thr = float(np.percentile(pts_c[:, 2], q)) if q > 0 else -np.inf
            cand = np.flatnonzero(z_flat > thr)
            cand = cand[np.argsort(-z_flat[cand], kind="stable")]
            for s in range(0, len(cand), _Z_BATCH):
                batch = cand[s : s + _Z_BATCH]
                ok = self._survives(self.to_pad(batch))
                if np.any(ok):
                    return float(z_flat[batch[int(np.argmax(ok))]])
            z_flat[cand] = -np.inf  # all checked and rejected
        raise WorkspaceNotFound("no point survives the filters", reason="too_few_points")

    def _band(
        self, valid: NDArray[np.bool_], sub: NDArray[np.bool_], flat_c: NDArray, pts_c: FloatArray, pts_cl: FloatArray
    ) -> tuple[NDArray[np.int64], FloatArray]:
        """Pixels that can hold hull vertices, and the inner polygon the final hull must contain.

        Inner polygon: the cluster subsample's hull, simplified and shrunk by `_BAND_M`. Band: every valid pixel
        of a 4x4 block whose subsample point lies outside the inner polygon or is missing, grown by one block
        (a pixel away from the band would have to jump more than the margin from all its subsample neighbours).
        """
        hull_c = cv2.convexHull(pts_cl[:, :2].astype(np.float32))
        simple = cv2.convexHull(cv2.approxPolyDP(hull_c, 0.01, True)).reshape(-1, 2).astype(np.float64)
        centre = simple.mean(axis=0)
        half = np.linalg.norm(simple - centre, axis=1)
        inner = centre + (simple - centre) * np.maximum(0.0, 1.0 - _BAND_M / np.maximum(half, 1e-9))[:, None]
        hc, wc = (self.h + _SUB - 1) // _SUB, (self.w + _SUB - 1) // _SUB
        outside = np.zeros(self.h * self.w, dtype=np.uint8)
        outside[flat_c] = ~_inside_convex(pts_c[:, :2], inner)
        coarse = np.ascontiguousarray(outside.reshape(self.h, self.w)[::_SUB, ::_SUB])
        # Blocks whose subsample pixel is not a valid point but which hold valid pixels are band too.
        has_valid = cv2.resize(valid.astype(np.uint8), (wc, hc), interpolation=cv2.INTER_AREA) > 0
        coarse |= (has_valid & ~sub[::_SUB, ::_SUB]).astype(np.uint8)
        coarse = cv2.dilate(coarse, np.ones((3, 3), np.uint8))
        full = np.kron(coarse, np.ones((_SUB, _SUB), np.uint8))[: self.h, : self.w].astype(bool)
        return np.flatnonzero(full & valid), inner

    def _hull(self, xy: NDArray, band: tuple[NDArray[np.int64], FloatArray]) -> FloatArray:
        """Hull (xy) of the points that survive the filters and lie in the cluster (exact; see module doc).

        QuickHull over all valid points with lazily evaluated survival: an edge's farthest point is searched in
        order of distance and the first that survives becomes a hull vertex; everything farther was checked
        and rejected, and points inside the triangles of proven survivors are dropped unchecked.
        """
        idx, inner = band
        P = xy[idx].astype(np.float64)
        verdict = np.zeros(len(idx), dtype=np.int8)  # 0 unknown, 1 survives, -1 rejected

        def beyond(a: int, b: int, cand: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
            d = P[b] - P[a]
            q = P[cand] - P[a]
            cr = d[0] * q[:, 1] - d[1] * q[:, 0]
            sel = (cr > 0) & (verdict[cand] != -1)
            return cand[sel], cr[sel]

        # Searches run breadth first, all pending ones checked in one batch per round (fewer, larger calls).
        # A search is [key, candidates, score, m]; key ("x-", None) / ("x+", None) for the two starting
        # extremes, (a, b) for the farthest survivor beyond the directed edge a -> b.
        everything = np.arange(len(idx))
        searches: list[list] = [[("x-", None), everything, -P[:, 0], 16], [("x+", None), everything, P[:, 0], 16]]
        found: dict[tuple, int | None] = {}
        while searches:
            tops = []
            for srch in searches:
                _, cand, score, m = srch
                top = np.argpartition(-score, m - 1)[:m] if len(cand) > m else np.arange(len(cand))
                tops.append(top[np.argsort(-score[top], kind="stable")])
            unknown = np.unique(np.concatenate([srch[1][t] for srch, t in zip(searches, tops, strict=True)]))
            unknown = unknown[verdict[unknown] == 0]
            if len(unknown):
                verdict[unknown] = np.where(self._survives(self.to_pad(idx[unknown])), 1, -1)
            pending: list[list] = []
            for srch, top in zip(searches, tops, strict=True):
                key, cand, score, m = srch
                alive = top[verdict[cand[top]] == 1]
                if len(alive):
                    c = int(cand[alive[0]])
                    found[key] = c
                    if key[1] is not None:
                        a, b = key
                        for e in ((a, c), (c, b)):
                            sub_c, sub_d = beyond(e[0], e[1], cand)
                            if len(sub_c):
                                pending.append([e, sub_c, sub_d, 16])
                            else:
                                found[e] = None
                    continue
                keep = verdict[cand] != -1
                if not np.any(keep):
                    found[key] = None
                    continue
                pending.append([key, cand[keep], score[keep], m * 2])
            # Once both starting extremes are known, the two half-hulls start.
            if ("x-", None) in found and ("x+", None) in found and ("a", "b") not in found:
                found[("a", "b")] = -1
                a, b = found[("x-", None)], found[("x+", None)]
                if a is None or b is None or a == b:
                    raise WorkspaceNotFound("no hull survives the filters", reason="too_few_points")
                for e in ((a, b), (b, a)):
                    sub_c, sub_d = beyond(e[0], e[1], everything)
                    if len(sub_c):
                        pending.append([e, sub_c, sub_d, 16])
                    else:
                        found[e] = None
            searches = pending

        def chain(a: int, b: int) -> list[int]:
            c = found.get((a, b))
            return [] if c is None else [*chain(a, c), c, *chain(c, b)]

        a, b = found[("x-", None)], found[("x+", None)]
        assert a is not None and b is not None
        order = [a, *chain(a, b), b, *chain(b, a)]
        hull = P[order]
        if not np.all(_inside_convex(inner, hull)):
            # The filters ate through the margin somewhere: the band may have missed vertices. Redo on all.
            raise _BandTooNarrow
        return hull


@lru_cache(maxsize=8)
def _ray_spacing(shape: tuple[int, int], intrinsics: tuple[float, float, float, float]) -> NDArray[np.float32]:
    """Per padded pixel, a lower bound of the angle (rad) between rays one pixel apart within any window."""
    f_max = max(intrinsics[0], intrinsics[1])
    cos_a = unit_rays(shape, intrinsics)[:, :, 2]
    alpha = np.minimum(np.arccos(np.clip(cos_a, 0.0, 1.0)) + (_K_MAX + 1) / f_max, 1.5)
    ang = (np.cos(alpha) ** 2 / f_max).astype(np.float32)
    out = np.asarray(cv2.copyMakeBorder(ang, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE), dtype=np.float32).ravel()
    out.setflags(write=False)
    return out


def _inside_convex(xy: NDArray, poly: NDArray, strict: bool = False) -> NDArray[np.bool_]:
    """Whether points (N, 2) lie inside a convex polygon (K, 2), either orientation (strictly: not on it)."""
    poly = np.asarray(poly, dtype=np.float64)
    a = poly
    b = np.roll(poly, -1, axis=0)
    area2 = np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    sign = 1.0 if area2 >= 0 else -1.0
    inside = np.ones(len(xy), dtype=bool)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        cross = (bx - ax) * (xy[:, 1] - ay) - (by - ay) * (xy[:, 0] - ax)
        inside &= (sign * cross > 0) if strict else (sign * cross >= 0)
    return inside
