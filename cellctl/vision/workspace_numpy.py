"""The organized-cloud workspace detector in numpy: the reference the compiled kernels are checked against.

`cellctl.vision.workspace` runs this same pipeline with its per-point verdicts, clustering, highest-point search
and hull in compiled kernels (`cellctl.vision.workspace_kernels`); this class keeps the numpy version of each of
those steps so tests can compare them (same verdicts, same vertices) and `detect_workspace_full(...,
engine="numpy")` can run it. The method and where it is exact or approximate are in `cellctl.vision.workspace`'s
module docstring; both engines share it.
"""

from __future__ import annotations

import math
import time
from functools import lru_cache

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from cellctl.faults import WorkspaceNotFound
from cellctl.vision.workspace_common import (
    WorkspaceParams,
    WorkspaceResult,
    box_top_vertices,
    check_intrinsics,
    footprint_fill,
    segment_ir,
    tcp_matrix,
    unit_rays,
    validate_frame,
)
from cellctl.vision.workspace_kernels import FAR_M, GRID, K_MAX, K_STAT, PAD

# --- the fast path --------------------------------------------------------------------------------------------

_K_BUCKETS = (3, 5, 7, K_MAX)  # window half-sizes of the proven radial count
_BAND_PX = 12  # width of the hull band along the subject's boundary, px
_JUMP_MM = 30  # range step between 4-neighbours that counts as a depth edge (flying pixels), mm
_Z_BATCH = 256  # highest-point candidates checked per batch
_SEED = 0  # of the statistical sample (fixed: the same frame gives the same answer)


class BandTooNarrow(Exception):
    """Internal: a surviving point inside the band's interior lies outside the hull; redo over all points."""


class NumpyEngine:
    """One run of the organized-cloud detector in numpy (scratch state for one frame; not reused)."""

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
        self.hp, self.wp = self.h + 2 * PAD, self.w + 2 * PAD
        self.stage: dict[str, float] = {}
        self.stat_thr = math.inf
        self.hull_fallback = False
        self._views: dict[tuple[int, int], NDArray[np.float32]] = {}

    # -- pixel-window kernels (padded flat pixel indices) --

    def _d2(self, pf: NDArray[np.int64], k: int) -> NDArray[np.float32]:
        """Squared distances (N, (2k+1)^2) from each pixel's point to every point of its pixel window (self: 0)."""
        rows, cols = np.divmod(pf, self.wp)
        rows -= k
        cols -= k
        n = (2 * k + 1) ** 2
        out: NDArray[np.float32] | None = None
        for c, plane in enumerate(self.planes):
            view = self._views.get((c, k))
            if view is None:
                view = self._views[(c, k)] = sliding_window_view(plane, (2 * k + 1, 2 * k + 1))
            diff = view[rows, cols].reshape(-1, n)  # a copy: fancy indexing
            diff -= plane.ravel()[pf][:, None]
            diff *= diff
            if out is None:
                out = diff
            else:
                out += diff
        assert out is not None
        return out

    def _offsets(self, k: int) -> NDArray[np.int64]:
        r = np.arange(-k, k + 1)
        return (r[:, None] * self.wp + r[None, :]).ravel()

    def _k_needed(self, pf: NDArray[np.int64], dist_m: NDArray | float) -> NDArray[np.int64]:
        """Smallest window half-size proven to hold every point within `dist_m` of each pixel's point."""
        # float64 throughout, as the compiled kernels do (the window choice must not hinge on float32 rounding).
        s = np.clip(dist_m / self.range_flat[pf].astype(np.float64), 0.0, 1.0)
        return np.ceil(np.arcsin(s) / self.ang_flat[pf].astype(np.float64)).astype(np.int64)

    def _outside(self, pf: NDArray[np.int64], k: int) -> NDArray[np.float64]:
        """Lower bound of the distance from each pixel's point to any point outside its (2k+1)^2 window."""
        ang = self.ang_flat[pf].astype(np.float64)
        return self.range_flat[pf].astype(np.float64) * np.sin(np.minimum((k + 1) * ang, 1.5))

    def _radial(self, pf: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Radial-filter verdicts (any shape), exact in a proven window, cached per pixel."""
        flat = pf.ravel()
        unknown = flat[self.radial[flat] == 0]
        if len(unknown):  # de-duplicate without sorting: keep the pixels whose stamp is their own position
            pos = np.arange(len(unknown), dtype=np.int32)
            self._stamp[unknown] = pos
            unknown = unknown[self._stamp[unknown] == pos]
            r2 = np.float32(self.p.radius_m**2)
            need = self.p.radius_min_points + 1  # the window holds the point itself
            # Enough neighbours in the 3 x 3 window prove a pass; the rest are counted in a window proven to hold
            # every point within the radius, in four sizes (call overhead is much of the cost here).
            verdict = np.zeros(len(unknown), np.int8)
            verdict[np.count_nonzero(self._d2(unknown, 1) < r2, axis=1) >= need] = 1
            rest = np.flatnonzero(verdict == 0)
            if len(rest):
                k_r = self._k_needed(unknown[rest], self.p.radius_m)
                for k in _K_BUCKETS:  # few window sizes: few calls, not many more distances
                    sel = rest[k_r <= k] if k < K_MAX else rest
                    if len(sel):
                        c = np.count_nonzero(self._d2(unknown[sel], k) < r2, axis=1)
                        verdict[sel] = np.where(c >= need, 1, -1)
                    rest = rest[k_r > k]
                    k_r = k_r[k_r > k]
                    if len(rest) == 0:
                        break
            self.radial[unknown] = verdict
        return (self.radial[flat] == 1).reshape(pf.shape)

    def _mean_dist(self, pf: NDArray[np.int64], thr: float, cascade: bool = True) -> NDArray[np.float64]:
        """45-neighbour mean distance among radial survivors for radial survivors `pf` (see module doc).

        Points whose mean is proven at or above `thr` by a lower bound get that bound (enough to reject them):
        the 45 nearest of all points, with anything outside the window counted at the window's proven radius.
        Without `cascade` the neighbours' radial verdicts are not looked at (the mean over all points).
        """
        kk = self.p.stat_neighbors  # the point itself is one of its neighbours (Open3D's KNN includes it)
        out = np.full(len(pf), np.inf)
        todo = np.arange(len(pf))
        k = K_STAT
        while len(todo):
            p = pf[todo]
            d2 = self._d2(p, k)
            d_out = self._outside(p, k)[:, None]
            off = self._offsets(k)
            lower = np.minimum(np.sqrt(np.partition(d2, kk - 1, axis=1)[:, :kk]), d_out).sum(axis=1) / kk
            rejected = lower >= thr
            rows = np.flatnonzero(~rejected) if cascade else np.empty(0, np.int64)
            for _ in range(d2.shape[1]):  # drop radial rejects from the nearest until the nearest all pass
                if len(rows) == 0:
                    break
                nn = np.argpartition(d2[rows], kk - 1, axis=1)[:, :kk]
                ok = self._radial(p[rows][:, None] + off[nn])
                bad_r, bad_c = np.nonzero(~ok)
                if len(bad_r) == 0:
                    break
                d2[rows[bad_r], nn[bad_r, bad_c]] = np.inf
                rows = np.unique(rows[bad_r])
            part = np.partition(d2, kk - 1, axis=1)[:, :kk]
            d_k = np.sqrt(part.max(axis=1))
            md = np.sqrt(part).sum(axis=1, dtype=np.float64) / kk
            exact = d_k <= d_out[:, 0]
            done = rejected | exact | (k >= K_MAX)
            out[todo[done]] = np.where(rejected[done], lower[done], md[done])
            todo = todo[~done]
            k = min(k + 2, K_MAX)
        return out

    def _proxy_mean(self, pf: NDArray[np.int64]) -> NDArray[np.float64]:
        """The statistical threshold's proxy for radial survivors `pf`: the 45-neighbour mean over ALL points
        (radial rejects not dropped)."""
        return self._mean_dist(pf, math.inf, cascade=False)

    def _exact_and_proxies(
        self, exact: NDArray[np.int64], proxy: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The statistical sample's exact means (`_mean_dist`, no threshold) and proxy means (`_proxy_mean`)."""
        return self._mean_dist(exact, math.inf), self._proxy_mean(proxy)

    def _in_cluster(self, pf: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether a grid node of the largest cluster within two grid steps lies within eps of each point."""
        rows, cols = np.divmod(pf, self.wp)
        gh, gw = self.grid_in.shape
        gr = (rows - PAD) // GRID
        gc = (cols - PAD) // GRID
        pts = np.column_stack([plane.ravel()[pf] for plane in self.planes])
        eps2 = np.float32(self.p.cluster_eps_m**2)
        out = np.zeros(len(pf), dtype=bool)
        for dr in (0, 1, -1, 2, -2):
            r = np.clip(gr + dr, 0, gh - 1)
            for dc in (0, 1, -1, 2, -2):
                todo = np.flatnonzero(~out)
                if len(todo) == 0:
                    return out
                c = np.clip(gc[todo] + dc, 0, gw - 1)
                rt = r[todo]
                near = ((self.grid_pts[rt, c] - pts[todo]) ** 2).sum(axis=1) < eps2
                out[todo] = near & self.grid_in[rt, c]
        return out

    def _survives(self, pf: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Whether each pixel's point survives both filters and lies in the largest cluster."""
        out = self._radial(pf)
        live = np.flatnonzero(out)
        if len(live):
            md = self._mean_dist(pf[live], self.stat_thr)
            out[live] = (md < self.stat_thr) & self._in_cluster(pf[live])
        return out

    def _base(self, pf: NDArray[np.int64]) -> NDArray[np.float64]:
        pc = np.column_stack([plane.ravel()[pf] for plane in self.planes]).astype(np.float64)
        return pc @ self.T[:3, :3].T + self.T[:3, 3]

    def _deproject(self, valid8: NDArray[np.uint8]) -> None:
        """Equations 1-3 for the subject only, into the padded planes; resets the verdict caches.

        Cached unit rays times radial depth; every other pixel of the padded point image gets a range of 10 km
        (no neighbour of anything) and a radial verdict "rejected".
        """
        rays = padded_rays((self.h, self.w), self.K)
        r_pad = np.full((self.hp, self.wp), FAR_M, np.float32)
        r_m = self.depth.astype(np.float32)
        r_m *= np.float32(1e-3)
        np.copyto(r_pad[PAD:-PAD, PAD:-PAD], r_m, where=valid8 > 0)
        self.range_flat = r_pad.ravel()
        self.planes = [cv2.multiply(ray, r_pad) for ray in rays]
        self.ang_flat = ray_spacing((self.h, self.w), self.K)
        self.radial = np.zeros(self.hp * self.wp, np.int8)
        self._stamp = np.empty(self.hp * self.wp, np.int32)
        self.radial[self.range_flat >= FAR_M] = -1

    # -- the pipeline --

    def run(self) -> WorkspaceResult:
        p = self.p
        t0 = time.perf_counter()
        mask, poly = segment_ir(self.ir, p, self.depth)
        t1 = time.perf_counter()
        self.stage["segment"] = (t1 - t0) * 1e3

        valid8, n_valid = self._valid(mask)
        if n_valid < p.min_points:
            raise WorkspaceNotFound(
                f"{n_valid} valid depth points in the mask < {p.min_points}", reason="too_few_points"
            )
        self._deproject(valid8)
        t2 = time.perf_counter()
        self.stage["deproject"] = (t2 - t1) * 1e3

        grid_z, z_max, hull_xy = self._stages(valid8, n_valid)
        t5 = time.perf_counter()
        vertices = box_top_vertices(hull_xy, z_max, p)
        self.stage["box"] = (time.perf_counter() - t5) * 1e3

        # The plane of the top: median height of the cluster's grid nodes near the box top.
        near = grid_z[grid_z > z_max - 0.03]
        top_z = float(np.median(near)) if len(near) else z_max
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

    def _valid(self, mask: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], int]:
        """The subject's pixels with a range (255, else 0) and their count.

        Out-of-range values carry no range (the paper drops them); returns nearer than `min_range_m` are the
        robot's own tool: a handful of those would dominate the statistical filter's spread.
        """
        in_range = cv2.inRange(self.depth, self.p.min_range_mm, 65534)
        valid8 = np.asarray(cv2.bitwise_and(in_range, in_range, mask=mask), dtype=np.uint8)
        return valid8, cv2.countNonZero(valid8)

    def _stages(
        self, valid8: NDArray[np.uint8], n_valid: int
    ) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
        """Cluster, statistical threshold, highest point, hull: (grid node base z, top z, hull xy)."""
        t = time.perf_counter()
        grid_z = self._cluster(valid8)
        t, t0 = time.perf_counter(), t
        self.stage["cluster"] = (t - t0) * 1e3
        self.stat_thr = self._threshold(valid8, n_valid)
        t, t0 = time.perf_counter(), t
        self.stage["statistical"] = (t - t0) * 1e3
        z_max = self._highest(valid8, grid_z)
        t, t0 = time.perf_counter(), t
        self.stage["top"] = (t - t0) * 1e3
        band = self._band(valid8)
        t, t0 = time.perf_counter(), t
        self.stage["band"] = (t - t0) * 1e3
        hull_xy = self._hull_of(valid8, band)
        self.stage["hull"] = (time.perf_counter() - t) * 1e3
        return grid_z, z_max, hull_xy

    def _hull_of(self, valid8: NDArray[np.uint8], band: NDArray[np.int64]) -> NDArray[np.float64]:
        """The hull over the band, or over every point when the band proves too narrow."""
        try:
            return self._hull(band)
        except BandTooNarrow:
            every = cv2.findNonZero(valid8).reshape(-1, 2).astype(np.int64)
            self.hull_fallback = True
            return self._hull((every[:, 1] + PAD) * self.wp + every[:, 0] + PAD, check=False)

    def _cluster(self, valid8: NDArray[np.uint8]) -> NDArray[np.float64]:
        """Largest cluster on the 1-in-`GRID` pixel grid; returns the base z of its nodes.

        Nodes are grid pixels with a point; an edge joins 4-neighbouring nodes closer than `cluster_eps_m`. The
        graph is drawn into an image of twice the grid's resolution (nodes at even, edges at odd positions) so
        that cv2.connectedComponents (4-connectivity) labels its components.
        """
        g = GRID
        sl = (slice(PAD, PAD + self.h, g), slice(PAD, PAD + self.w, g))
        pts = np.stack([plane[sl] for plane in self.planes], axis=-1)  # (gh, gw, 3)
        node = valid8[::g, ::g] > 0
        eps2 = np.float32(self.p.cluster_eps_m**2)
        right = (((pts[:, 1:] - pts[:, :-1]) ** 2).sum(axis=-1) < eps2) & node[:, 1:] & node[:, :-1]
        down = (((pts[1:] - pts[:-1]) ** 2).sum(axis=-1) < eps2) & node[1:] & node[:-1]
        n_lab, node_lab = grid_components(node, right, down)
        return self._largest_cluster(pts, node, n_lab, node_lab)

    def _largest_cluster(
        self, pts: NDArray, node: NDArray[np.bool_], n_lab: int, node_lab: NDArray[np.int32]
    ) -> NDArray[np.float64]:
        """Keep the largest grid component (`grid_pts`, `grid_in`); returns the base z of its nodes."""
        if n_lab < 2:
            raise WorkspaceNotFound("no cluster in the cloud", reason="too_few_points")
        size, in_best, zb = self._largest_component(pts, node, n_lab, node_lab)
        if size * GRID * GRID < self.p.min_points:
            raise WorkspaceNotFound("largest cluster too small", reason="too_few_points", points=size * GRID * GRID)
        self.grid_pts = pts
        self.grid_in = in_best
        return zb

    def _largest_component(
        self, pts: NDArray, node: NDArray[np.bool_], n_lab: int, node_lab: NDArray[np.int32]
    ) -> tuple[int, NDArray[np.bool_], NDArray[np.float64]]:
        """(node count, nodes, their base z in raster order) of the largest labelled component (ties: the lower
        label)."""
        sizes = np.bincount(node_lab[node], minlength=n_lab)
        sizes[0] = 0
        best = int(np.argmax(sizes))
        in_best = node_lab == best
        p64 = pts[in_best].astype(np.float64)
        t = self.T[2]
        return int(sizes[best]), in_best, p64[:, 0] * t[0] + p64[:, 1] * t[1] + p64[:, 2] * t[2] + t[3]  # as the kernel

    def _draws(self, valid8: NDArray[np.uint8], n_valid: int) -> NDArray[np.int64]:
        """Random pixels (flat image indices, fixed seed) of the subject's bounding box, enough to find
        `stat_sample` distinct subject pixels among them."""
        rng = np.random.default_rng(_SEED)
        x, y, bw, bh = cv2.boundingRect(valid8)
        frac = max(n_valid / float(bw * bh), 0.02)
        n_draw = int(min(2_000_000, 2 * self.p.stat_sample / frac))
        return rng.integers(y, y + bh, n_draw) * self.w + rng.integers(x, x + bw, n_draw)

    def _sample(self, valid8: NDArray[np.uint8], n_valid: int) -> NDArray[np.int64]:
        """Padded indices of up to `stat_sample` distinct subject pixels, in random order (fixed seed)."""
        flat = self._draws(valid8, n_valid)
        flat = flat[valid8.ravel()[flat] > 0]
        _, first = np.unique(flat, return_index=True)
        flat = flat[np.sort(first)][: self.p.stat_sample]  # distinct, in random order
        return (flat // self.w + PAD) * self.wp + flat % self.w + PAD

    def _threshold(self, valid8: NDArray[np.uint8], n_valid: int) -> float:
        """Statistical threshold mean + 2 sigma of the 45-neighbour mean distance over radial survivors.

        Two-phase (regression) estimate from a random sample: a cheap proxy (the window's 45 nearest among all
        points, radial count in the window) on `stat_sample` pixels, corrected by the exact values on the first
        `stat_subsample` of them. Unbiased whatever the proxy; precise because the two correlate closely.
        """
        p = self.p
        pf = self._sample(valid8, n_valid)
        # Proxy: the exact radial verdict (cached, cheap), and the mean over the window's 45 nearest of ALL
        # points (radial rejects not dropped; anything outside the window counted at its proven radius).
        s_all = self._radial(pf)
        live = np.flatnonzero(s_all)
        n2 = min(p.stat_subsample, len(pf))
        s_ex = s_all[:n2]
        md, y_live = self._exact_and_proxies(pf[:n2][s_ex], pf[live])
        y_px = np.zeros(len(pf))
        y_px[live] = y_live
        s_px = s_all.astype(np.float64)
        y_ex = np.zeros(n2)
        y_ex[s_ex] = np.where(np.isfinite(md), md, y_px[:n2][s_ex])
        s_ex = s_ex.astype(np.float64)
        if s_px.sum() < 10:
            raise WorkspaceNotFound("almost no point survives the radial filter", reason="too_few_points")

        def two_phase(proxy: NDArray, exact: NDArray) -> float:
            return float(proxy.mean() + (exact - proxy[:n2]).mean())

        surv = two_phase(s_px, s_ex)
        mean = two_phase(y_px, y_ex) / surv
        second = two_phase(y_px**2, y_ex**2) / surv
        n_s = surv * n_valid
        std = math.sqrt(max(second - mean * mean, 0.0) * n_s / max(n_s - 1, 1))
        return float(mean + p.stat_std_ratio * std)

    def _highest(self, valid8: NDArray[np.uint8], grid_z: NDArray[np.float64]) -> float:
        """The highest point that survives both filters and is in the cluster (exact; see module doc)."""
        # Base z of every pixel is its range times the z component of its base-frame ray, plus the camera's z.
        rays = padded_rays((self.h, self.w), self.K)
        inner = (slice(PAD, -PAD), slice(PAD, -PAD))
        zr = rays[0][inner] * np.float32(self.T[2, 0])
        zr += rays[1][inner] * np.float32(self.T[2, 1])
        zr += rays[2][inner] * np.float32(self.T[2, 2])
        z_img = zr * self.range_flat.reshape(self.hp, self.wp)[inner]
        z_img += np.float32(self.T[2, 3])
        done = -math.inf
        for q in (99.5, 97.0, 85.0, 0.0):
            lo = float(np.percentile(grid_z, q)) - 1e-6 if q > 0 else -math.inf
            sel = (z_img > lo) & (z_img <= done) if math.isfinite(done) else z_img > lo
            pts = cv2.findNonZero(cv2.bitwise_and(valid8, valid8, mask=sel.view(np.uint8)))
            if pts is not None:
                xy = pts.reshape(-1, 2).astype(np.int64)
                zc = z_img[xy[:, 1], xy[:, 0]]
                order = np.argsort(-zc, kind="stable")
                pf = ((xy[:, 1] + PAD) * self.wp + xy[:, 0] + PAD)[order]
                for s in range(0, len(pf), _Z_BATCH):
                    ok = self._survives(pf[s : s + _Z_BATCH])
                    if np.any(ok):
                        return float(self._base(pf[s : s + _Z_BATCH][np.argmax(ok)][None])[0, 2])
            done = lo
        raise WorkspaceNotFound("no point survives the filters", reason="too_few_points")

    def _band(self, valid8: NDArray[np.uint8]) -> NDArray[np.int64]:
        """Padded indices of the subject's pixels within `_BAND_PX` of its boundary (hull vertex candidates).

        The boundary: the image border, the mask edge, holes larger than a pixel and depth jumps (flying pixels
        sit there). Single missing pixels (dropouts) are closed first: they are not edges.
        """
        region = cv2.morphologyEx(valid8, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        # Depth jumps between two subject pixels (flying pixels sit there) are boundaries too.
        d = self.depth
        vb = valid8 > 0
        jump_h = (cv2.absdiff(d[:, 1:], d[:, :-1]) > _JUMP_MM) & vb[:, 1:] & vb[:, :-1]
        jump_v = (cv2.absdiff(d[1:, :], d[:-1, :]) > _JUMP_MM) & vb[1:, :] & vb[:-1, :]
        region[:, 1:][jump_h] = 0
        region[:, :-1][jump_h] = 0
        region[1:, :][jump_v] = 0
        region[:-1, :][jump_v] = 0
        size = 2 * _BAND_PX + 1
        interior = cv2.erode(region, np.ones((size, size), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        self.interior = interior
        band = cv2.bitwise_and(valid8, cv2.bitwise_not(interior))
        xy = cv2.findNonZero(band)
        if xy is None:
            raise WorkspaceNotFound("no boundary points", reason="too_few_points")
        xy = xy.reshape(-1, 2).astype(np.int64)
        return (xy[:, 1] + PAD) * self.wp + xy[:, 0] + PAD

    def _hull(self, idx: NDArray[np.int64], check: bool = True) -> NDArray[np.float64]:
        """Hull (xy) of the candidates that survive the filters and lie in the cluster (exact; see module doc).

        QuickHull with lazily evaluated survival: an edge's farthest point is searched in order of distance and
        the first that survives becomes a hull vertex; everything farther was checked and rejected.
        """
        P = self._base(idx)[:, :2]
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
                verdict[unknown] = np.where(self._survives(idx[unknown]), 1, -1)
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
        hull = P[[a, *chain(a, b), b, *chain(b, a)]]
        if len(hull) < 3:  # every survivor on one line: no area to work in (the compiled engine: the same)
            raise WorkspaceNotFound("the surviving points are collinear", reason="too_few_points")
        if check:
            self._check_interior(hull)
        return hull

    def _check_interior(self, hull: NDArray[np.float64]) -> None:
        """Raise `BandTooNarrow` if a surviving grid node of the band's interior lies outside the hull."""
        g = GRID
        inner = (self.interior[::g, ::g] > 0) & self.grid_in
        if not np.any(inner):
            return
        pts = self.grid_pts[inner].astype(np.float64) @ self.T[:2, :3].T + self.T[:2, 3]
        out = ~_inside_convex(pts, hull)
        if np.any(out):
            rr, cc = np.nonzero(inner)
            pf = (rr[out] * g + PAD) * self.wp + cc[out] * g + PAD
            if np.any(self._survives(pf)):
                raise BandTooNarrow


def grid_components(
    node: NDArray[np.bool_], right: NDArray[np.bool_], down: NDArray[np.bool_]
) -> tuple[int, NDArray[np.int32]]:
    """Connected components of a grid graph, by cv2.connectedComponents on an image of twice its resolution.

    Args:
        node: (H, W) which grid cells are nodes.
        right: (H, W - 1) edge between (i, j) and (i, j + 1) (only between nodes).
        down: (H - 1, W) edge between (i, j) and (i + 1, j) (only between nodes).

    Returns:
        (number of labels including the background 0, labels (H, W): 0 off the nodes, 1.. per component).
    """
    gh, gw = node.shape
    img = np.zeros((2 * gh - 1, 2 * gw - 1), np.uint8)
    img[::2, ::2] = node
    img[::2, 1::2] = right & node[:, 1:] & node[:, :-1]
    img[1::2, ::2] = down & node[1:] & node[:-1]
    n_lab, labels = cv2.connectedComponents(img, connectivity=4, ltype=cv2.CV_32S)
    return int(n_lab), np.ascontiguousarray(labels[::2, ::2])


@lru_cache(maxsize=8)
def padded_rays(
    shape: tuple[int, int], intrinsics: tuple[float, float, float, float]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """The unit rays (eq. 1-3 with w = 1) as three padded planes x, y, z (padding replicates the border)."""
    rays = unit_rays(shape, intrinsics)
    out = []
    for i in range(3):
        plane = np.ascontiguousarray(rays[:, :, i])
        padded = np.asarray(cv2.copyMakeBorder(plane, PAD, PAD, PAD, PAD, cv2.BORDER_REPLICATE), np.float32)
        padded.setflags(write=False)
        out.append(padded)
    return out[0], out[1], out[2]


@lru_cache(maxsize=8)
def ray_spacing(shape: tuple[int, int], intrinsics: tuple[float, float, float, float]) -> NDArray[np.float32]:
    """Per padded pixel, a lower bound of the angle (rad) between rays one pixel apart within any window."""
    f_max = max(intrinsics[0], intrinsics[1])
    cos_a = unit_rays(shape, intrinsics)[:, :, 2]
    alpha = np.minimum(np.arccos(np.clip(cos_a, 0.0, 1.0)) + (K_MAX + 1) / f_max, 1.5)
    ang = (np.cos(alpha) ** 2 / f_max).astype(np.float32)
    out = np.asarray(cv2.copyMakeBorder(ang, PAD, PAD, PAD, PAD, cv2.BORDER_REPLICATE), dtype=np.float32).ravel()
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
