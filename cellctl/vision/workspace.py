"""Workspace (stack top) detection from one wrist ToF capture, after paper 001.

The paper's pipeline: segment the IR image in 2D (Suzuki-Abe border following, largest contour, Douglas-Peucker
polygon), mask the depth image with it, convert the masked pixels to 3D (equations 1-3, radial depth), move
them into the robot base frame with the camera pose (equations 4-6), drop outliers with a radial filter (5
points in 7 mm) and a statistical filter (45 neighbours, mean + 2 sigma), keep the largest cluster, fit a
bounding box based on the convex hull and report its four top vertices.

`cellctl.vision.workspace_reference` runs those steps literally on Open3D (seconds per frame). This module
runs the same steps on the ORGANIZED cloud, with the per-point verdicts, the clustering, the highest-point
search and the hull in compiled kernels (`cellctl.vision.workspace_kernels`, numba); the numpy version of the
same steps (`cellctl.vision.workspace_numpy`, `engine="numpy"`) is kept as their reference. Call `warm_up()`
once at boot: it compiles the kernels (or loads them from numba's on-disk cache) so that the first survey does
not pay for it. The method: the subject comes from a depth image, so a point's 3D neighbours are
its pixel neighbours, and each filter is evaluated with fixed pixel windows (as PCL's organized neighbour
search does) instead of k-d trees. And it evaluates only what the answer depends on: the box is the
minimum-area rectangle of the cleaned cloud's xy convex hull (vertical box axis: base z is up, the pallet is
level), topped at the cloud's highest point, so only points that can be a hull vertex or the highest point
need a verdict:

1. segment: `workspace_common.segment_ir` (shared with the reference: cv2.findContours is Suzuki-Abe border
   following, cv2.approxPolyDP is Douglas-Peucker, cv2.fillPoly the mask).
2. deproject: equations 1-3 as cached unit rays x radial depth, for the subject pixels only (the rest of the
   padded point image sits 10 km away, never anyone's neighbour); base-frame coordinates only where used.
3. cluster: connected components (union-find) of a grid of every 4th pixel of the subject whose
   edges join 4-neighbours closer than `cluster_eps_m` in 3D; the largest component by node count.
4. statistical: the threshold mean + 2 sigma of the 45-neighbour mean distance over the radial survivors,
   estimated from a random sample (two-phase: on `stat_sample` pixels the exact radial verdict and the mean
   over all points, radial rejects not dropped; corrected by the exact value on `stat_subsample` of them).
5. top: candidates in descending base z, checked one by one, until one survives both filters and lies in the
   cluster; everything above it was checked and rejected.
6. band, hull: QuickHull over the pixels of a band along the subject's image boundary with survival
   evaluated lazily (the farthest surviving point beyond an edge becomes a vertex, everything farther was
   rejected); box: the minimum-area rectangle and its top four vertices.

The compiled engine runs on two cores where the inputs allow (`PARALLEL_STAGES`; the kernels release the GIL):
one helper thread takes the band beside the deprojection (it needs only the mask and the depth), the cluster
beside the statistical sample; then the two threads share the work that is left piece by piece, whoever is free
taking the next (`_share`): the sample's exact means and its proxy means in pieces of 64, the hull's two
extremes and the highest point, the hull's two chains (QuickHull's chains on either side of the first split
hold disjoint candidates). Whoever writes a radial verdict into the shared cache writes the same one.

The kernels and the numpy engine give the SAME answer, not a close one: the same pixel windows, the same
float32 distances and float64 sums (a sum of 45 float32 values in float64 is exact whatever the order), the
same random sample; the kernels only stop earlier where a bound already settles a verdict, and count rings
from the centre where the numpy engine counts whole windows. `tests/vision/test_workspace_kernels.py` checks
verdicts and vertices against the numpy engine on random organized clouds (with NaN and invalid pixels) and
the radial counts and 45-neighbour means against a k-d tree. Compiling all kernels takes about 20 s of CPU
(once per install: numba's on-disk cache; see `workspace_kernels` for where it goes on a read-only install);
loading them from the cache well under a second.

Where the fast path is EXACT against the reference (given the same threshold):
- deprojection, base transform, the box rule and the plausibility checks are the same code;
- the radial count uses a pixel window proven to hold every point within 7 mm (a point at range r is at least
  r sin(theta) from any ray theta away; ray spacing is bounded per pixel, `ray_spacing`), so it is the true
  count, up to `_K_MAX` (a 21 x 21 window: exact for ranges above about 0.6 m everywhere in the image);
- the 45-neighbour mean is the true one among radial survivors whenever the 45th nearest lies within the
  window's proven radius (the window grows up to `_K_MAX`; beyond, the window's mean is used: an upper bound);
- every point above the reported top and beyond the reported hull (within the band) was proven rejected.
Where it APPROXIMATES the reference:
- the statistical threshold is sampled (relative spread about 1 %, at most 3.5 % over 24 seeds on three bench
  frames): a point near the threshold can then flip, which moves a vertex by about a millimetre, rarely 3 mm
  (`bench/workspace.py` reports fast_vs_ref_mm per pose; 8 of its 10 frames come out identical);
- the largest cluster is grid connectivity at `cluster_eps_m` on the unfiltered 4-pixel grid, not DBSCAN on
  the filtered cloud (the same split wherever surfaces are separated by more than eps in depth);
- hull vertices are searched in a band `_BAND_PX` pixels wide along the subject's boundary (image border,
  mask edge, holes, depth jumps). A point of the top deeper inside would need a range error of several
  centimetres and still pass both filters; a visible vertical face projects onto the top's edge in xy, so
  its points can be vertices up to its image height inside (10 px seen on the bench frames). A check on the
  4-pixel grid redoes the hull over every point when a surviving grid node lies outside the hull.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.faults import WorkspaceNotFound
from cellctl.vision import workspace_kernels as kern
from cellctl.vision.workspace_common import WorkspaceParams, WorkspaceResult
from cellctl.vision.workspace_numpy import (
    _BAND_PX,
    _JUMP_MM,
    PAD,
    BandTooNarrow,
    NumpyEngine,
    padded_rays,
    ray_spacing,
)

FloatArray = NDArray[np.float64]
Engine = Literal["numba", "numpy"]

__all__ = [
    "StackSurvey",
    "WorkspaceParams",
    "WorkspaceResult",
    "detect_workspace",
    "detect_workspace_full",
    "groups_left",
    "survey_stack",
    "warm_up",
]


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
    *,
    engine: Engine = "numba",
) -> WorkspaceResult:
    """`detect_workspace` with its by-products (top plane height, yaw, polygon, timings).

    Args:
        ir, depth, intrinsics, tcp_pose, params: as `detect_workspace`.
        engine: "numba" (compiled kernels, the default) or "numpy" (the same steps in numpy: their reference).

    Raises:
        FrameInvalid: as `detect_workspace`.
        WorkspaceNotFound: as `detect_workspace`.
        ValueError: an unknown engine.
    """
    if engine == "numba":
        return _KernelEngine(ir, depth, intrinsics, tcp_pose, params).run()
    if engine == "numpy":
        return NumpyEngine(ir, depth, intrinsics, tcp_pose, params).run()
    raise ValueError(f"unknown workspace engine {engine!r} (numba or numpy)")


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


# --- the compiled engine --------------------------------------------------------------------------------------


#: Run the stages on two cores (`_KernelEngine._stages`, `_share`). On: on this 2-core VM (`bench/workspace.py`,
#: load 1.4-1.6, five runs) the median frame took 6.7-7.1 ms (one run 8.6) against 8.0-8.4 ms in one thread
#: (11.1); the second core gives only about 1.2x here, and when another process holds it
#: (two_thread_slowdown 2) the one-thread setting is as fast or faster.
PARALLEL_STAGES = True

#: Fewest proxy means worth sharing between the two threads (the hand-over costs tens of microseconds), and
#: how many go to one piece of the shared work (`_share`; a kernel call costs about 2 us).
_SPLIT_MIN = 256
_PROXY_PIECE = 64

_tls = threading.local()
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _helper() -> ThreadPoolExecutor:
    """One helper thread: the kernels release the GIL, so two stages run at once on two cores."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="workspace")
        return _pool


def _share(tasks: Sequence[Callable[[], Any]]) -> list[Any]:
    """Run the tasks on this thread and the helper at once, each once, whoever is free taking the next one (in
    order); their results, in order. The helper joins when it is done with what it was given before.

    Waits for the helper's last task even when one here raises: nothing of this frame may still run when the
    next one reuses the scratch planes. A helper that has not started by the time all are done (its core busy
    with another process) is not waited for: it will not start.
    """
    out: list[Any] = [None] * len(tasks)
    claim = threading.Lock()
    nxt = [0]

    def work() -> None:
        while True:
            with claim:
                i = nxt[0]
                nxt[0] = i + 1
            if i >= len(tasks):
                return
            out[i] = tasks[i]()

    helper = _helper().submit(work)
    try:
        work()
    finally:
        if not helper.cancel():
            helper.result()
    return out


def _result_or_run(fut: Future, fn: Callable[[], Any]) -> Any:
    """The helper's result of fn, or fn run here if the helper has not started it yet (its core busy)."""
    return fn() if fut.cancel() else fut.result()


def _timed(stage: dict[str, float], name: str, fn: Callable[[], Any]) -> Any:
    """fn's result, or the refusal it raised (returned, to be raised in order); its time into stage[name], ms."""
    t = time.perf_counter()
    try:
        return fn()
    except (WorkspaceNotFound, BandTooNarrow) as exc:
        return exc
    finally:
        stage[name] = (time.perf_counter() - t) * 1e3


def _scratch(n: int) -> tuple[NDArray[np.float32], ...]:
    """This thread's padded planes X, Y, Z, R (float32) and radial cache (int8) of n pixels, reused across frames.

    Reuse saves the page faults of fresh 1.3 MB arrays on every frame, and the writing of the pixels that had
    no point in the last frame either (`kern.deproject_rows` rewrites every other part that is read). The
    range plane starts at 0, not FAR_M: "pointless since an earlier frame" must never hold for garbage.
    """
    buf = getattr(_tls, "buf", None)
    if buf is None or len(buf[0]) != n:
        buf = _tls.buf = (*(np.empty(n, np.float32) for _ in range(3)), np.zeros(n, np.float32), np.empty(n, np.int8))
    return buf


class _KernelEngine(NumpyEngine):
    """`NumpyEngine`'s pipeline with its per-point steps in the compiled kernels of `workspace_kernels`."""

    _band_future: Future | None = None
    _beside_chain: Callable[[], None] | None = None  # run by `_hull` beside the hull's two extremes (`_share`)
    _early_band = False
    _valid_bbox: tuple[int, int, int, int] | None = None
    _n_valid: int | None = None

    def run(self) -> WorkspaceResult:
        self._early_band = PARALLEL_STAGES
        return super().run()

    def _deproject(self, valid8: NDArray[np.uint8]) -> None:
        y0, y1, x0, x1 = self._bbox(valid8)
        if self._early_band:  # the band needs only the mask and the depth: on the helper, beside this
            self._band_future = _helper().submit(_timed, self.stage, "band", lambda: self._band(valid8))
        rx, ry, rz = (plane.ravel() for plane in padded_rays((self.h, self.w), self.K))
        X, Y, Z, R, rad = _scratch(self.hp * self.wp)
        t2 = np.ascontiguousarray(self.T[2])
        # Padded rows and columns of the bounding box grown by PAD (one thread: splitting the rows between
        # two did not pay for the hand-over on the loaded bench machine).
        rows, cols = (y0, y1 + 2 * PAD + 1), (x0, x1 + 2 * PAD + 1)
        self.valid_idx, self.valid_z = kern.deproject_rows(
            self.depth, valid8, rx, ry, rz, t2, X, Y, Z, R, rad, *rows, *cols,
            cv2.countNonZero(valid8) if self._n_valid is None else self._n_valid,
        )  # fmt: skip
        self.rays_flat = (rx, ry, rz)
        self.planes = [X.reshape(self.hp, self.wp), Y.reshape(self.hp, self.wp), Z.reshape(self.hp, self.wp)]
        self.range_flat = R
        self.ang_flat = ray_spacing((self.h, self.w), self.K)
        self.radial = rad
        p = self.p
        self.cloud = (X, Y, Z, R, self.ang_flat, rad, self.wp, np.float32(p.radius_m**2), p.radius_min_points + 1,
                      float(p.radius_m), int(p.stat_neighbors))  # fmt: skip
        self.eps2 = np.float32(p.cluster_eps_m**2)

    def _valid(self, mask: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], int]:
        # One compiled pass instead of cv2.inRange, cv2.bitwise_and, cv2.countNonZero and cv2.boundingRect.
        valid8, n_valid, y0, y1, x0, x1 = kern.valid_pixels(self.depth, mask, self.p.min_range_mm)
        self._n_valid = int(n_valid)
        self._valid_bbox = (int(y0), int(y1), int(x0), int(x1))
        return valid8, self._n_valid

    def _bbox(self, valid8: NDArray[np.uint8]) -> tuple[int, int, int, int]:
        """(first row, last row, first column, last column) of the valid pixels, from `_valid` (or computed once
        when a test calls `_deproject` or `_band` directly)."""
        if self._valid_bbox is None:
            x, y, bw, bh = cv2.boundingRect(valid8)
            self._valid_bbox = (y, y + bh - 1, x, x + bw - 1)
        return self._valid_bbox

    def _stages(
        self, valid8: NDArray[np.uint8], n_valid: int
    ) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
        """The numpy engine's stages on two cores (with `PARALLEL_STAGES`; else its sequence).

        The helper thread takes the band (started beside the deprojection, `_deproject`), then the cluster,
        then shares the statistical sample's proxy means (`_exact_and_proxies`; the exact ones are computed here
        meanwhile), then the hull's two extremes and the highest point, then its two chains (`_hull`), with
        this thread (`_share`: whoever is free takes the next piece, so neither waits for a fixed share).
        Inputs allow it: the band needs only the mask and the depth, the sample's proxy means only read the
        cloud, and the radial verdict cache they share is the same whoever writes a verdict. Refusals are
        raised in the numpy engine's order. Stage times overlap.
        """
        if not PARALLEL_STAGES:
            return super()._stages(valid8, n_valid)
        pool = _helper()
        band_fut = self._band_future
        cluster_fut = pool.submit(_timed, self.stage, "cluster", lambda: self._cluster(valid8))
        thr = _timed(self.stage, "statistical", lambda: self._threshold(valid8, n_valid))
        grid_z = _result_or_run(cluster_fut, lambda: _timed(self.stage, "cluster", lambda: self._cluster(valid8)))
        run_band = partial(_timed, self.stage, "band", lambda: self._band(valid8))
        band = run_band() if band_fut is None else _result_or_run(band_fut, run_band)
        for r in (grid_z, thr):
            if isinstance(r, Exception):
                raise r
        self.stat_thr = thr
        # The highest point runs beside the hull's extremes (`_hull`), else after the hull.
        top: list[Any] = []
        self._beside_chain = lambda: top.append(_timed(self.stage, "top", lambda: self._highest(valid8, grid_z)))
        hull_xy = (
            band if isinstance(band, Exception) else _timed(self.stage, "hull", lambda: self._hull_of(valid8, band))
        )
        self._beside_chain = None
        z_max = top[0] if top else _timed(self.stage, "top", lambda: self._highest(valid8, grid_z))
        for r in (z_max, band, hull_xy):
            if isinstance(r, Exception):
                raise r
        return cast(FloatArray, grid_z), cast(float, z_max), cast(FloatArray, hull_xy)

    def _band(self, valid8: NDArray[np.uint8]) -> NDArray[np.int64]:
        self.interior, idx = kern.band(valid8, self.depth, _BAND_PX, _JUMP_MM, *self._bbox(valid8))
        if len(idx) == 0:
            raise WorkspaceNotFound("no boundary points", reason="too_few_points")
        return idx

    def _cluster_args(self) -> tuple:
        return (*self.cloud, self.grid_pts, self.grid_in, self.eps2)

    # The statistical sample is in random order; evaluated in pixel order, neighbouring windows share cached
    # rows (the per-point results do not depend on the order).

    def _radial(self, pf: NDArray[np.int64]) -> NDArray[np.bool_]:
        flat = np.asarray(pf, dtype=np.int64).ravel()
        order = np.argsort(flat)
        out = np.empty(len(flat), np.bool_)
        out[order] = kern.radial_many(flat[order], *self.cloud[:-1])
        return out.reshape(np.shape(pf))

    def _mean_dist(self, pf: NDArray[np.int64], thr: float, cascade: bool = True) -> NDArray[np.float64]:
        flat = np.asarray(pf, dtype=np.int64)
        order = np.argsort(flat)
        out = np.empty(len(flat))
        out[order] = kern.mean_dist_many(flat[order], float(thr), cascade, *self.cloud)
        return out

    def _proxy_mean(self, pf: NDArray[np.int64]) -> NDArray[np.float64]:
        flat = np.asarray(pf, dtype=np.int64)
        order = np.argsort(flat)
        out = np.empty(len(flat))
        out[order] = kern.mean_dist_many(flat[order], math.inf, False, *self.cloud)
        return out

    def _exact_and_proxies(
        self, exact: NDArray[np.int64], proxy: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not (PARALLEL_STAGES and len(proxy) >= _SPLIT_MIN):
            return self._mean_dist(exact, math.inf), self._proxy_mean(proxy)
        # Shared in pieces with the helper, which joins once the cluster is built; the exact means first (the
        # longest piece). Only they write the radial cache (the proxies do not look at the neighbours'
        # verdicts), so no two pieces write the same data.
        order = np.argsort(proxy)
        srt = proxy[order]
        tasks: list[Callable[[], Any]] = [partial(self._mean_dist, exact, math.inf)]
        tasks += [
            partial(kern.mean_dist_many, srt[i : i + _PROXY_PIECE], math.inf, False, *self.cloud)
            for i in range(0, len(srt), _PROXY_PIECE)
        ]
        done = _share(tasks)
        out = np.empty(len(srt))
        out[order] = np.concatenate(done[1:])
        return done[0], out

    def _sample(self, valid8: NDArray[np.uint8], n_valid: int) -> NDArray[np.int64]:
        return kern.first_distinct_valid(self._draws(valid8, n_valid), valid8, self.p.stat_sample, self.wp)

    def _survives(self, pf: NDArray[np.int64]) -> NDArray[np.bool_]:
        pf = np.ascontiguousarray(pf, dtype=np.int64)
        return kern.survives_many(pf, float(self.stat_thr), *self._cluster_args())

    def _cluster(self, valid8: NDArray[np.uint8]) -> NDArray[np.float64]:
        X, Y, Z = self.cloud[:3]
        pts, node, n_lab, node_lab = kern.grid_cluster(valid8, X, Y, Z, self.wp, self.eps2)
        return self._largest_cluster(pts, node, n_lab, node_lab)

    def _largest_component(
        self, pts: NDArray, node: NDArray[np.bool_], n_lab: int, node_lab: NDArray[np.int32]
    ) -> tuple[int, NDArray[np.bool_], NDArray[np.float64]]:
        # Compiled: on the helper thread, numpy here would hold the GIL that the main thread's statistical
        # stage needs between its kernels.
        size, in_best, zb = kern.largest_component(pts, node, n_lab, node_lab, np.ascontiguousarray(self.T[2]))
        return int(size), in_best, np.asarray(zb)

    def _highest(self, valid8: NDArray[np.uint8], grid_z: NDArray[np.float64]) -> float:
        # The height bands only set how many candidates are sorted at a time, not the answer (candidates are
        # checked in descending height whatever the bands): every 8th node's percentiles do (np.percentile over
        # all nodes took 0.1 ms).
        lows = np.append(np.percentile(grid_z[::8], [99.5, 97.0, 85.0]) - 1e-6, -math.inf)
        p = kern.highest(self.valid_idx, self.valid_z, lows, float(self.stat_thr), *self._cluster_args())
        if p < 0:
            raise WorkspaceNotFound("no point survives the filters", reason="too_few_points")
        return float(self._base(np.array([p]))[0, 2])

    def _hull_shared(
        self,
        P: FloatArray,
        idx: NDArray[np.int64],
        verdict: NDArray[np.int8],
        args: tuple,
        beside: Callable[[], None] | None,
    ) -> tuple[int, int, NDArray[np.int64], NDArray[np.int64]]:
        """The hull's two extremes and two chains (and `beside`, the highest point) shared by the two threads.

        One `_share`: the highest point first (the longest piece; it needs none of the others), the two
        extremes, then the two chains, which wait until both extremes are known (each extreme is claimed
        before either chain, so they are running or done). A chain starts as soon as its thread is free,
        beside whatever the other thread still does. The chains hold disjoint candidates (each writes only
        its own verdicts); where the extremes' lists meet both write the same verdict.
        """
        ab = [-1, -1]
        left = [2]
        lock = threading.Lock()
        both = threading.Event()

        def extreme(i: int) -> None:
            try:
                ab[i] = int(kern.hull_extreme(P, i == 1, verdict, idx, *args))
            finally:
                with lock:
                    left[0] -= 1
                    if left[0] == 0:
                        both.set()

        def chain(u: int, v: int) -> NDArray[np.int64]:
            both.wait()
            if ab[0] < 0 or ab[1] < 0 or ab[0] == ab[1]:
                return np.empty(0, np.int64)
            return cast(NDArray[np.int64], kern.hull_chain(P, ab[u], ab[v], verdict, idx, *args))

        tasks: list[Callable[[], Any]] = [beside] if beside is not None else []
        tasks += [partial(extreme, 0), partial(extreme, 1), partial(chain, 0, 1), partial(chain, 1, 0)]
        upper, lower = _share(tasks)[-2:]
        return ab[0], ab[1], upper, lower

    def _hull(self, idx: NDArray[np.int64], check: bool = True) -> NDArray[np.float64]:
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        X, Y, Z = self.cloud[:3]
        P = kern.base_xy(idx, X, Y, Z, self.T)
        args = (float(self.stat_thr), *self._cluster_args())
        verdict = np.zeros(len(idx), np.int8)  # 0 unknown, 1 survives, -1 rejected
        beside, self._beside_chain = self._beside_chain, None
        if PARALLEL_STAGES:
            a, b, upper, lower = self._hull_shared(P, idx, verdict, args, beside)
        else:
            a = kern.hull_extreme(P, False, verdict, idx, *args)
            b = kern.hull_extreme(P, True, verdict, idx, *args)
            if beside is not None:
                beside()
            if a >= 0 and b >= 0 and a != b:
                upper = kern.hull_chain(P, a, b, verdict, idx, *args)
                lower = kern.hull_chain(P, b, a, verdict, idx, *args)
        if a < 0 or b < 0 or a == b:
            raise WorkspaceNotFound("no hull survives the filters", reason="too_few_points")
        order = np.concatenate(([a], upper, [b], lower)).astype(np.int64)
        hull = P[order]
        if len(hull) < 3:  # every survivor on one line (or tied in x: the two extremes agree on which then)
            raise WorkspaceNotFound("the surviving points are collinear", reason="too_few_points")
        if check and kern.outside_hull_survivor(self.interior, hull, self.T, float(self.stat_thr),
                                                *self._cluster_args()):  # fmt: skip
            raise BandTooNarrow
        return hull


def warm_up() -> float:
    """Compile the workspace kernels (or load them from numba's on-disk cache) by detecting a hand-made frame.

    Call once at boot, before the first survey, off the event loop (compiling holds the GIL): a cold compile
    takes about 20 s of CPU (a minute of wall time on a loaded 2-core machine), a cache hit 0.5-2 s (most of it
    rendering the frame). Where the cache lives: `cellctl.vision.workspace_kernels.CACHE_DIR`. Safe to call
    again. Without it the first `detect_workspace` pays the same cost.

    Returns:
        The time it took, s.
    """
    from cellctl.vision.workspace_synth import look_at, pose_from_matrix, render_frame, stack_scene

    t0 = time.perf_counter()
    scene, _ = stack_scene(8, clutter=False)
    T = look_at(np.array([1.15, 0.15, 1.2]), np.array([1.15, 0.15, 0.3]))
    ir, depth = render_frame(scene, T)
    detect_workspace_full(ir, depth, (525.0, 525.0, 319.5, 239.5), pose_from_matrix(T))
    return time.perf_counter() - t0
