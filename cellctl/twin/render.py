"""Ceiling cameras of the twin: true camera models and mono8 rendering of the world.

Camera model (truth, never given to the controller): pinhole with one radial distortion term,
x_d = x_n (1 + k1 r^2), pixel = f x_d + c, pixel centres at integer coordinates (x = column, y = row).
Each frame `seq` rotates the camera about its centre by a small random jitter (sigma `jitter_deg` per axis,
deterministic for (seed, camera, seq)); after the bump (`cameras.bump_after_group` groups lifted) the bumped
camera is also rotated by `bump_deg` about a fixed random axis. `CameraRig.project_true` is exactly the
projection of that frame.

Rendering: the static scene (stack, pallet, floor with texture and shading) is ray-cast once per camera and
stack version at the nominal pose. Because a rotation about the camera centre maps images by a depth-free
warp, each frame resamples that image through the frame's rotation (a smooth map, evaluated on a coarse grid
and interpolated). Flicker scales the ambient-lit image; then the tool silhouette (ray-cast in its bounding
box), laser spots (Gaussian stamps at their true projections; only where the camera sees the hit point)
and lit cue LEDs are drawn, and sensor noise is added from a seeded noise bank at a per-frame random offset.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import rotvec_to_matrix
from cellctl.twin.world import (
    DO_CUE0,
    SURF_BACK,
    SURF_FLOOR,
    SURF_FRONT,
    SURF_NONE,
    SURF_PALLET,
    SURF_SIDE,
    SURF_SLOT,
    SURF_TOOL,
    SURF_TOP,
    RayHitsDetailed,
    World,
    WorldState,
    mul3,
)

FloatArray = NDArray[np.float64]

_LIGHT_DIR = np.array([-0.5, -0.15, 1.0]) / np.linalg.norm([-0.5, -0.15, 1.0])
_TEXEL_M = 0.002
_NOISE_BANK = 1 << 22
_COARSE_PX = 16


@dataclass(frozen=True)
class CameraModel:
    """Nominal (pre-jitter) truth of one camera: centre, rotation camera->world, intrinsics, distortion."""

    cam_id: int
    centre_m: tuple[float, float, float]
    R_world_cam: tuple[tuple[float, float, float], ...]
    f_px: float
    cx_px: float
    cy_px: float
    k1: float
    width: int
    height: int

    @property
    def R(self) -> FloatArray:
        """R_world_cam as an array (columns: camera x right, y down, z forward, in world)."""
        return np.array(self.R_world_cam)

    @property
    def C(self) -> FloatArray:
        """Camera centre, world, m."""
        return np.array(self.centre_m)


def look_at(centre: FloatArray, target: FloatArray) -> FloatArray:
    """R_world_cam of a camera at `centre` looking at `target`, image x horizontal, y pointing down."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def distort(xn: FloatArray, yn: FloatArray, k1: float) -> tuple[FloatArray, FloatArray]:
    """Radial distortion of normalised coordinates."""
    s = 1.0 + k1 * (xn * xn + yn * yn)
    return xn * s, yn * s


def undistort(xd: FloatArray, yd: FloatArray, k1: float, iterations: int = 30) -> tuple[FloatArray, FloatArray]:
    """Inverse of `distort` by fixed-point iteration (converges for |k1 r^2| << 1)."""
    xn, yn = xd.copy(), yd.copy()
    for _ in range(iterations):
        s = 1.0 + k1 * (xn * xn + yn * yn)
        xn, yn = xd / s, yd / s
    return xn, yn


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> NDArray[np.float32]:
    """Zero-mean unit-ish noise with features about `cell` texels across."""
    small = rng.standard_normal((max(2, shape[0] // cell + 2), max(2, shape[1] // cell + 2))).astype(np.float32)
    big = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.asarray(big / max(float(big.std()), 1e-6), dtype=np.float32)


def make_face_texture(
    kind: str, rng: np.random.Generator, size_m: tuple[float, float], bag_m: tuple[float, float]
) -> NDArray[np.float32]:
    """Albedo (0..1) table of a bag face, texel `_TEXEL_M`, rows along t (second coordinate), cols along s.

    Args:
        kind: plain, kraft or printed. size_m: (s extent, t extent). bag_m: bag pitch along (s, t).
    """
    ns, nt = math.ceil(size_m[0] / _TEXEL_M) + 1, math.ceil(size_m[1] / _TEXEL_M) + 1
    shape = (nt, ns)
    if kind == "plain":
        return (0.72 + 0.015 * _smooth_noise(rng, shape, 60)).astype(np.float32)
    base: NDArray[np.float32] = (0.58 + 0.03 * _smooth_noise(rng, shape, 40)).astype(np.float32)
    fibre = rng.standard_normal(shape).astype(np.float32)
    fibre = np.asarray(cv2.GaussianBlur(fibre, (0, 0), sigmaX=4.0, sigmaY=0.6), dtype=np.float32)  # streaks along s
    base += 0.05 * fibre / max(float(fibre.std()), 1e-6)
    s = np.arange(ns) * _TEXEL_M
    t = np.arange(nt) * _TEXEL_M
    # Seams between bags: darker lines.
    seam_s = np.abs(((s + bag_m[0] / 2) % bag_m[0]) - bag_m[0] / 2) < 0.003
    seam_t = np.abs(((t + bag_m[1] / 2) % bag_m[1]) - bag_m[1] / 2) < 0.0025
    base[:, seam_s] *= 0.7
    base[seam_t, :] *= 0.75
    if kind == "printed":
        n_bag_s = int(size_m[0] / bag_m[0]) + 2
        n_bag_t = int(size_m[1] / bag_m[1]) + 2
        for i in range(n_bag_s):
            for j in range(n_bag_t):
                s0, t0 = i * bag_m[0], j * bag_m[1]
                # A brand block, a few text lines and a logo disc, each at a random place on the bag.
                bw, bh = rng.uniform(0.25, 0.5) * bag_m[0], rng.uniform(0.2, 0.4) * bag_m[1]
                bs, bt = s0 + rng.uniform(0.05, 0.4) * bag_m[0], t0 + rng.uniform(0.1, 0.5) * bag_m[1]
                _fill(base, bs, bt, bw, bh, rng.uniform(0.18, 0.32))
                for k in range(int(rng.integers(2, 5))):
                    ls = s0 + rng.uniform(0.05, 0.5) * bag_m[0]
                    lt = t0 + (0.15 + 0.17 * k) * bag_m[1]
                    lw = rng.uniform(0.1, 0.4) * bag_m[0]
                    _fill(base, ls, lt, lw, 0.006, rng.uniform(0.25, 0.4), dashed=True)
                cs, ct = s0 + rng.uniform(0.6, 0.85) * bag_m[0], t0 + rng.uniform(0.3, 0.7) * bag_m[1]
                r = rng.uniform(0.015, 0.03)
                ci, cj = int(cs / _TEXEL_M), int(ct / _TEXEL_M)
                cv2.circle(base, (ci, cj), int(r / _TEXEL_M), float(rng.uniform(0.15, 0.3)), -1)
    return np.clip(base, 0.05, 0.95).astype(np.float32)


def _fill(img: NDArray[np.float32], s: float, t: float, w: float, h: float, val: float, dashed: bool = False) -> None:
    i0, j0 = int(s / _TEXEL_M), int(t / _TEXEL_M)
    i1, j1 = int((s + w) / _TEXEL_M), int((t + h) / _TEXEL_M)
    i0, j0 = max(i0, 0), max(j0, 0)
    i1, j1 = min(i1, img.shape[1]), min(j1, img.shape[0])
    if i1 <= i0 or j1 <= j0:
        return
    if dashed:
        cols = np.arange(i0, i1)
        keep = ((cols - i0) // 4) % 3 != 2  # letters and spaces
        img[j0:j1, cols[keep]] = val
    else:
        img[j0:j1, i0:i1] = val


def _v3(v: FloatArray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class _CamCache:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.version = -1
        self.base: NDArray[np.uint8] | None = None
        self.depth: NDArray[np.float32] | None = None
        self.group: NDArray[np.int16] | None = None
        self.picked = 0


class CameraRig:
    """The ceiling cameras of one world: true models, true projections, rendering.

    Args:
        world: the simulated world (its scenario's `[cameras]`, `[lighting]` and `[laser]` tables apply).
    """

    def __init__(self, world: World) -> None:
        self.world = world
        sc = world.scenario
        self.spec = sc.cameras
        self.lighting = sc.lighting
        self.laser = sc.laser
        W, H = self.spec.resolution
        self.width, self.height = W, H
        rng = np.random.default_rng(np.random.SeedSequence([world.seed, 7001]))
        self.models: list[CameraModel] = []
        for i in range(self.spec.count):
            C = np.array(self.spec.position_m[i], float)
            R = look_at(C, np.array(self.spec.look_at_m[i], float))
            # Small roll and principal-point offset: real mounts are never exact.
            R = R @ rotvec_to_matrix(np.array([0.0, 0.0, rng.normal(0, math.radians(1.5))]))
            f = float(self.spec.focal_px[i])
            self.models.append(
                CameraModel(
                    cam_id=i,
                    centre_m=_v3(C),
                    R_world_cam=(_v3(R[0]), _v3(R[1]), _v3(R[2])),
                    f_px=f,
                    cx_px=(W - 1) / 2 + float(rng.normal(0, 4.0)),
                    cy_px=(H - 1) / 2 + float(rng.normal(0, 4.0)),
                    k1=self.spec.distortion_k1,
                    width=W,
                    height=H,
                )  # type: ignore[arg-type]
            )
        axis = rng.normal(size=3)
        self._bump_axis = axis / np.linalg.norm(axis)
        self._caches = [_CamCache() for _ in self.models]
        self._rays: list[NDArray[np.float32] | None] = [None] * len(self.models)
        self._rays_lock = threading.Lock()
        self._grid_x, self._grid_y = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        self._grid_xy = np.stack([self._grid_x, self._grid_y], axis=-1)
        nc = (math.ceil(W / _COARSE_PX), math.ceil(H / _COARSE_PX))
        self._coarse_size = nc
        self._coarse_rays: dict[tuple[str, int], FloatArray] = {}
        self._coarse_x = (np.arange(nc[0]) + 0.5) * W / nc[0] - 0.5
        self._coarse_y = (np.arange(nc[1]) + 0.5) * H / nc[1] - 0.5
        self._noise_bank: NDArray[np.float32] | None = None
        self._laser_lock = threading.Lock()
        self._laser_cache: tuple[tuple[object, ...], tuple[FloatArray, FloatArray, RayHitsDetailed]] | None = None
        self._noise_lock = threading.Lock()
        self._textures = self._make_textures()

    def _noise(self) -> NDArray[np.float32]:
        """Seeded bank of Gaussian sensor noise (DN); each frame reads it at its own random offset.

        Drawing 1.3 M normals per frame would cost more than the rest of the frame; offsets into a 5 M bank give
        independent-looking noise per frame and identical noise for the same (seed, camera, seq).
        """
        with self._noise_lock:
            if self._noise_bank is None:
                nrng = np.random.default_rng(np.random.SeedSequence([self.world.seed, 7002]))
                n = _NOISE_BANK + self.width * self.height
                self._noise_bank = nrng.standard_normal(n, dtype=np.float32) * np.float32(self.spec.noise_sigma)
            return self._noise_bank

    def enable_background_recast(self) -> None:
        """After each pick, re-cast the static scenes in a short-lived daemon thread instead of in the next frame.

        The twin process calls this once so a capture right after a lift does not wait ~1 s for the re-cast
        (a capture that arrives meanwhile waits on that camera's cache lock, no work is done twice).
        """

        def on_event(event: str) -> None:
            if event == "group_removed":
                threading.Thread(target=self.warm, name="twin-recast", daemon=True).start()

        self.world.add_listener(on_event)

    def warm(self) -> None:
        """Cast every camera's static scene now (about a second each), so the first frames come fast."""
        for i in range(len(self.models)):
            self._static(i)
        if self.spec.noise_sigma > 0:
            self._noise()

    # --- camera truth -----------------------------------------------------------------------------------------

    def cam_index(self, cam_id: int | str) -> int:
        """0-based index of a camera given as 0, 1, 2 or "cam0", "cam1", "cam2".

        Raises:
            ValueError: no such camera.
        """
        i = int(cam_id[3:]) if isinstance(cam_id, str) and cam_id.startswith("cam") else int(cam_id)
        if not 0 <= i < len(self.models):
            raise ValueError(f"no camera {cam_id!r}; cameras are cam0..cam{len(self.models) - 1}")
        return i

    def bump_active(self, picked: int | None = None) -> bool:
        """Has the bump happened (after `bump_after_group` groups were lifted; -1 never)?"""
        p = self.world.picked if picked is None else picked
        return self.spec.bump_deg > 0 and self.spec.bump_after_group >= 0 and p >= self.spec.bump_after_group

    def frame_rotation(self, cam_id: int | str, seq: int, picked: int | None = None) -> FloatArray:
        """R_f: the frame's rotation of the camera (in camera coordinates): bump @ jitter."""
        i = self.cam_index(cam_id)
        R = np.eye(3)
        if self.spec.jitter_deg > 0:
            rng = np.random.default_rng(np.random.SeedSequence([self.world.seed, 7100, i, int(seq)]))
            R = rotvec_to_matrix(rng.normal(0.0, math.radians(self.spec.jitter_deg), size=3))
        if i == self.spec.bump_camera and self.bump_active(picked):
            R = rotvec_to_matrix(self._bump_axis * math.radians(self.spec.bump_deg)) @ R
        return R

    def R_world_cam_true(self, cam_id: int | str, seq: int, picked: int | None = None) -> FloatArray:
        """True camera rotation of frame `seq` (camera -> world)."""
        i = self.cam_index(cam_id)
        return self.models[i].R @ self.frame_rotation(i, seq, picked)

    def project_true(self, cam_id: int | str, pts_world: FloatArray, seq: int, picked: int | None = None) -> FloatArray:
        """True pixel positions (N, 2) of world points in frame `seq` (jitter, bump, distortion); NaN behind.

        Args:
            cam_id: camera. pts_world: (N, 3) or (3,). seq: capture sequence number.
            picked: groups lifted (for the bump); default the world's current count.
        """
        i = self.cam_index(cam_id)
        m = self.models[i]
        pts = np.atleast_2d(np.asarray(pts_world, dtype=float))
        pc = mul3(pts - m.C, self.R_world_cam_true(i, seq, picked))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            xn, yn = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        xd, yd = distort(xn, yn, m.k1)
        out = np.stack([m.f_px * xd + m.cx_px, m.f_px * yd + m.cy_px], axis=1)
        out[pc[:, 2] <= 1e-6] = np.nan
        return out

    def visible(
        self, cam_id: int | str, pts_world: FloatArray, seq: int, state: WorldState | None = None, tol_m: float = 0.004
    ) -> NDArray[np.bool_]:
        """Which world points the camera sees in frame `seq`: in the image and not occluded (stack, tool)."""
        i = self.cam_index(cam_id)
        pts = np.atleast_2d(np.asarray(pts_world, dtype=float))
        C = self.models[i].C
        px = self.project_true(i, pts, seq, None if state is None else state.picked)
        inside = (
            np.isfinite(px).all(axis=1)
            & (px[:, 0] >= -0.5)
            & (px[:, 0] <= self.width - 0.5)
            & (px[:, 1] >= -0.5)
            & (px[:, 1] <= self.height - 0.5)
        )
        vec = pts - C
        dist = np.linalg.norm(vec, axis=1)
        ok = inside & np.isfinite(dist)
        if not ok.any():
            return ok
        hits = self.world.raycast_detailed(
            np.repeat(C[None], int(ok.sum()), axis=0), vec[ok], include_tool=True, state=state
        )
        res = np.zeros(pts.shape[0], dtype=bool)
        res[np.nonzero(ok)[0]] = hits.distance_m >= dist[ok] - tol_m
        return res

    def laser_spot_truth(
        self, cam_id: int | str, seq: int, state: WorldState | None = None, which: str = "on"
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """The lasers' true hit points (B, 3), their true pixels in frame `seq` (B, 2), and visibility (B,)."""
        s = self.world.snapshot() if state is None else state
        hits = self.world.laser_hits(s, which)
        pts = hits.points
        px = self.project_true(cam_id, pts, seq, s.picked)
        vis = np.zeros(pts.shape[0], dtype=bool)
        fin = np.isfinite(pts).all(axis=1)
        if fin.any():
            vis[fin] = self.visible(cam_id, pts[fin], seq, s)
        return pts, px, vis

    def cue_truth(
        self, cam_id: int | str, seq: int, state: WorldState | None = None
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """True cue positions (C, 3), their true pixels (C, 2) and visibility (C,) (regardless of LED state)."""
        s = self.world.snapshot() if state is None else state
        pts = self.world.cue_positions_true(np.array(s.q))
        px = self.project_true(cam_id, pts, seq, s.picked)
        return pts, px, self.visible(cam_id, pts, seq, s, tol_m=self.world.scenario.tool.cue_diameter_m / 2 + 0.002)

    # --- rendering --------------------------------------------------------------------------------------------

    def _make_textures(self) -> dict[str, NDArray[np.float32]]:
        w = self.world
        rng = np.random.default_rng(np.random.SeedSequence([w.texture_seed, 7200]))
        kind = self.lighting.texture
        height = (w.n_groups + 1) * w.group_h_m
        return {
            "front": make_face_texture(kind, rng, (w.group_w_m + 0.1, height + 0.05), (w.group_w_m / 2, w.group_h_m)),
            "side": make_face_texture(kind, rng, (w.group_d_m + 0.1, height + 0.05), (w.group_d_m / 2, w.group_h_m)),
            "top": make_face_texture(kind, rng, (w.group_d_m + 0.1, w.group_w_m + 0.1), (w.group_d_m / 2, 0.45)),
            "floor": (0.33 + 0.03 * _smooth_noise(rng, (400, 400), 20)).astype(np.float32),
        }

    def albedo(
        self, surface: NDArray[np.int8], group: NDArray[np.int16], st: FloatArray, pts: FloatArray
    ) -> FloatArray:
        """Albedo (0..1) of surface points from the ray caster."""
        out = np.full(surface.shape[0], 0.0)
        tex = self._textures

        def lookup(name: str, s: FloatArray, t: FloatArray, mode: str = "clip") -> FloatArray:
            T = tex[name]
            i = np.floor(s / _TEXEL_M + 0.5).astype(np.intp)
            j = np.floor(t / _TEXEL_M + 0.5).astype(np.intp)
            if mode == "wrap":
                i %= T.shape[1]
                j %= T.shape[0]
            else:
                i = np.clip(i, 0, T.shape[1] - 1)
                j = np.clip(j, 0, T.shape[0] - 1)
            return T[j, i].astype(float)

        for code, name in ((SURF_FRONT, "front"), (SURF_SIDE, "side")):
            m = surface == code
            if m.any():
                out[m] = lookup(name, st[m, 0] + 0.05, st[m, 1])
        m = surface == SURF_TOP
        if m.any():
            # Each group's top shows a different part of the top texture.
            off = (group[m].astype(float) * 0.137) % 0.5
            out[m] = lookup("top", st[m, 0] + off, st[m, 1] + off, mode="wrap")
        out[(surface == SURF_SLOT) | (surface == SURF_BACK)] = 0.5
        m = surface == SURF_FLOOR
        if m.any():
            out[m] = lookup("floor", pts[m, 0] * 100.0 % 400, pts[m, 1] * 100.0 % 400, mode="wrap")
        m = surface == SURF_PALLET
        if m.any():
            plank = (np.floor((pts[m, 1] + 5.0) / 0.1) % 2).astype(float)
            gap = ((pts[m, 1] + 5.0) % 0.1) < 0.01
            out[m] = np.where(gap, 0.15, 0.48 + 0.06 * plank)
        out[surface == SURF_TOOL] = 0.28
        return out

    def shade(self, surface: NDArray[np.int8], normals: FloatArray, albedo: FloatArray) -> FloatArray:
        """Radiance in DN (before flicker and noise): ambient plus a diffuse ceiling light."""
        ndl = np.clip(mul3(normals, _LIGHT_DIR), 0.0, None)
        val = 255.0 * self.lighting.ambient * albedo * (0.45 + 0.8 * ndl)
        val[surface == SURF_SLOT] *= 0.3  # little light reaches into the slot
        val[surface == SURF_NONE] = 18.0
        return val

    def _rays_cam(self, i: int) -> NDArray[np.float32]:
        """Undistorted normalised ray directions [xn, yn] per pixel (H, W, 2), cached."""
        with self._rays_lock:
            r = self._rays[i]
            if r is None:
                m = self.models[i]
                xd = (self._grid_x.astype(float) - m.cx_px) / m.f_px
                yd = (self._grid_y.astype(float) - m.cy_px) / m.f_px
                xn, yn = undistort(xd, yd, m.k1)
                r = np.stack([xn, yn], axis=-1).astype(np.float32)
                self._rays[i] = r
            return r

    def _static(self, i: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """The static scene at the nominal pose (uint8 image, depth along the ray, m); re-cast on stack change.

        After groups were lifted only the pixels that showed them or the new top group are cast again: every
        other pixel's ray ended on something in front of them and still does.
        """
        cache = self._caches[i]
        with cache.lock:
            version = self.world.version
            picked = self.world.picked
            if cache.version == version and cache.base is not None and cache.depth is not None:
                return cache.base, cache.depth
            m = self.models[i]
            H, W = self.height, self.width
            rays = self._rays_cam(i).reshape(-1, 2)
            if cache.base is not None and cache.depth is not None and cache.group is not None and picked > cache.picked:
                img = cache.base.reshape(-1).astype(np.float32)
                depth = cache.depth.reshape(-1).copy()
                group = cache.group.reshape(-1).copy()
                todo = np.nonzero(group >= self.world.n_groups - picked)[0]
            else:
                img = np.empty(H * W, dtype=np.float32)
                depth = np.empty(H * W, dtype=np.float32)
                group = np.empty(H * W, dtype=np.int16)
                todo = np.arange(H * W)
            R = m.R
            chunk = 1 << 17
            for k in range(0, todo.size, chunk):
                sel = todo[k : k + chunk]
                rr = rays[sel].astype(float)
                d = mul3(np.concatenate([rr, np.ones((rr.shape[0], 1))], axis=1), R.T)
                o = np.broadcast_to(m.C, d.shape)
                hits = self.world.raycast_detailed(o, d)
                alb = self.albedo(hits.surface, hits.group, hits.face_st, hits.points)
                img[sel] = self.shade(hits.surface, hits.normals, alb)
                dist = hits.distance_m.copy()
                dist[~np.isfinite(dist)] = 1e3
                depth[sel] = dist
                group[sel] = hits.group
            cache.base = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(H, W)
            cache.depth = depth.reshape(H, W)
            cache.group = group.reshape(H, W)
            cache.version = version
            cache.picked = picked
            return cache.base, cache.depth

    def _warp(self, i: int, base: NDArray[np.uint8], R_f: FloatArray) -> NDArray[np.uint8]:
        """Resample the nominal-pose image into the frame rotated by R_f (exact map on a coarse grid)."""
        if np.allclose(R_f, np.eye(3), atol=1e-12, rtol=0):
            return base
        m = self.models[i]
        X, Y = np.meshgrid(self._coarse_x, self._coarse_y)
        key = ("coarse", i)
        d0 = self._coarse_rays.get(key)
        if d0 is None:
            xn, yn = undistort((X - m.cx_px) / m.f_px, (Y - m.cy_px) / m.f_px, m.k1)
            d0 = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
            self._coarse_rays[key] = d0
        d = d0 @ R_f.T
        xs, ys = distort(d[..., 0] / d[..., 2], d[..., 1] / d[..., 2], m.k1)
        disp = np.stack([m.f_px * xs + m.cx_px - X, m.f_px * ys + m.cy_px - Y], axis=-1).astype(np.float32)
        # One interleaved (x, y) map: a single resize, add and remap pass.
        maps = cv2.resize(disp, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        cv2.add(maps, self._grid_xy, dst=maps)
        out = cv2.remap(base, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.uint8)

    def flicker_gain(self, cam_id: int | str, seq: int) -> float:
        """Ambient light gain of frame `seq` (1 +- flicker)."""
        i = self.cam_index(cam_id)
        if self.lighting.flicker <= 0:
            return 1.0
        rng = np.random.default_rng(np.random.SeedSequence([self.world.seed, 7300, int(seq)]))
        # The light is shared by the cameras; each camera's exposure adds a little of its own.
        common = rng.uniform(-1.0, 1.0)
        own = np.random.default_rng(np.random.SeedSequence([self.world.seed, 7301, i, int(seq)])).uniform(-1, 1)
        return float(1.0 + self.lighting.flicker * (0.8 * common + 0.2 * own))

    def render(
        self, cam_id: int | str, t_s: float, seq: int, state: WorldState | None = None
    ) -> tuple[NDArray[np.uint8], int]:
        """Render frame `seq` of a camera: (mono8 image (H, W), acquisition time ns)."""
        i = self.cam_index(cam_id)
        s = self.world.snapshot() if state is None else state
        base, depth = self._static(i)
        R_f = self.frame_rotation(i, seq, s.picked)
        warped = self._warp(i, base, R_f)
        img: NDArray[np.float32] = np.asarray(
            cv2.multiply(warped, self.flicker_gain(i, seq), dtype=cv2.CV_32F), dtype=np.float32
        )
        self._draw_tool(i, img, depth, R_f, s, self.flicker_gain(i, seq))
        self._draw_spots(i, img, seq, s)
        self._draw_cues(i, img, seq, s)
        if self.spec.noise_sigma > 0:
            rng = np.random.default_rng(np.random.SeedSequence([self.world.seed, 7400, i, int(seq)]))
            off = int(rng.integers(0, _NOISE_BANK))
            cv2.add(img, self._noise()[off : off + img.size].reshape(img.shape), dst=img)
        cv2.max(img, 0.0, dst=img)
        out = np.asarray(cv2.convertScaleAbs(img), dtype=np.uint8)
        return out, round(t_s * 1e9)

    def _draw_tool(
        self,
        i: int,
        img: NDArray[np.float32],
        depth: NDArray[np.float32],
        R_f: FloatArray,
        s: WorldState,
        gain: float,
    ) -> None:
        """Tool silhouette: each box face turned to the camera is filled as a polygon and depth-tested per pixel
        (plane distance along the pixel's true ray) against the static scene and the faces drawn before it."""
        m = self.models[i]
        T = self.world.T_base_flange_true(np.array(s.q))
        R_t, t_t = T[:3, :3], T[:3, 3]
        R_true = m.R @ R_f
        C = m.C
        boxes = self.world.tool_boxes_flange(s.press_position)
        faces = []
        for _, lo, hi in boxes:
            for k in range(3):
                for side, v in ((-1.0, lo[k]), (1.0, hi[k])):
                    a, b = [j for j in range(3) if j != k]
                    quad = np.zeros((4, 3))
                    quad[:, k] = v
                    quad[:, a] = [lo[a], hi[a], hi[a], lo[a]]
                    quad[:, b] = [lo[b], lo[b], hi[b], hi[b]]
                    n_w = R_t[:, k] * side
                    P = quad @ R_t.T + t_t
                    if float(n_w @ (C - P[0])) <= 0.0:
                        continue  # turned away from the camera
                    faces.append((P, n_w))
        if not faces:
            return
        proj = []
        for P, _ in faces:
            pc = (P - C) @ R_true
            if (pc[:, 2] <= 0.05).any():
                return  # the tool reaches behind the camera's image plane: not drawn
            xd, yd = distort(pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2], m.k1)
            proj.append(np.stack([m.f_px * xd + m.cx_px, m.f_px * yd + m.cy_px], axis=1))
        allpx = np.concatenate(proj)
        X0, X1 = max(0, math.floor(allpx[:, 0].min())), min(self.width, math.ceil(allpx[:, 0].max()) + 1)
        Y0, Y1 = max(0, math.floor(allpx[:, 1].min())), min(self.height, math.ceil(allpx[:, 1].max()) + 1)
        if X1 <= X0 or Y1 <= Y0:
            return
        zbuf = depth[Y0:Y1, X0:X1].copy()  # z-buffer seeded with the static scene
        patch = img[Y0:Y1, X0:X1]
        rays = self._rays_cam(i)[Y0:Y1, X0:X1]
        for (P, n_w), px in zip(faces, proj, strict=True):
            # The face's own bounding box inside the patch: masks and their scans stay small.
            fx0, fy0 = max(X0, math.floor(px[:, 0].min())), max(Y0, math.floor(px[:, 1].min()))
            fx1, fy1 = min(X1, math.ceil(px[:, 0].max()) + 1), min(Y1, math.ceil(px[:, 1].max()) + 1)
            if fx1 <= fx0 or fy1 <= fy0:
                continue
            mask = np.zeros((fy1 - fy0, fx1 - fx0), dtype=np.uint8)
            cv2.fillConvexPoly(mask, np.round((px - [fx0, fy0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
            rr, cc = np.nonzero(mask)
            if not rr.size:
                continue
            rr += fy0 - Y0
            cc += fx0 - X0
            xy = rays[rr, cc].astype(float)
            n_c = R_true.T @ n_w
            denom = n_c[0] * xy[:, 0] + n_c[1] * xy[:, 1] + n_c[2]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                t_unit = float(n_w @ (P[0] - C)) / denom * np.sqrt(xy[:, 0] ** 2 + xy[:, 1] ** 2 + 1.0)
            front = (t_unit > 0) & (t_unit < zbuf[rr, cc])
            if not front.any():
                continue
            val = float(self.shade(np.array([SURF_TOOL], dtype=np.int8), n_w[None], np.array([0.28]))[0]) * gain
            patch[rr[front], cc[front]] = np.float32(val)
            zbuf[rr[front], cc[front]] = t_unit[front]

    def _draw_spots(self, i: int, img: NDArray[np.float32], seq: int, s: WorldState) -> None:
        """Laser spots: the beam's footprint on the surface (an ellipse, longer at grazing incidence) projected
        into the image, blurred by the optics, brightness by incidence angle, albedo and `laser.power`."""
        if not (s.do(0) or s.do(1)) or self.laser.power <= 0:
            return
        w = self.world
        # The three cameras of one moment see the same beams: cast them once per device state.
        key = (s.q, s.pan_rad, s.tilt_rad, s.digital_outputs & 0b11, s.press_position, s.version)
        with self._laser_lock:
            cached = self._laser_cache
        if cached is not None and cached[0] == key:
            o, d, hits = cached[1]
        else:
            o, d = w.laser_beams(s, "on")
            hits = w.raycast_detailed(o, d, include_tool=True, state=s)
            with self._laser_lock:
                self._laser_cache = (key, (o, d, hits))
        fin = np.isfinite(hits.distance_m)
        if not fin.any():
            return
        pts = hits.points[fin]
        vis = self.visible(i, pts, seq, s)
        if not vis.any():
            return
        n = hits.normals[fin][vis]
        b = d[fin][vis]
        p = pts[vis]
        cos_inc = np.abs(np.sum(n * b, axis=1))
        # Footprint axes on the surface: along the beam's in-plane direction r / cos(incidence), across it r.
        e_long = b - np.sum(b * n, axis=1, keepdims=True) * n
        norm = np.linalg.norm(e_long, axis=1, keepdims=True)
        fallback = np.cross(n, [0.0, 0.0, 1.0])
        e_long = np.where(norm > 1e-6, e_long / np.maximum(norm, 1e-12), fallback)
        e_long /= np.linalg.norm(e_long, axis=1, keepdims=True) + 1e-300
        e_perp = np.cross(n, e_long)
        r_b = self.laser.beam_radius_m
        a_len = r_b / np.maximum(cos_inc, 0.3)
        pp = np.concatenate([p, p + e_long * a_len[:, None], p + e_perp * r_b])
        px_all = self.project_true(i, pp, seq, s.picked)
        K = p.shape[0]
        c, A, B = px_all[:K], px_all[K : 2 * K] - px_all[:K], px_all[2 * K :] - px_all[:K]
        alb = self.albedo(hits.surface[fin][vis], hits.group[fin][vis], hits.face_st[fin][vis], p)
        peak = 255.0 * 1.6 * self.laser.power * (0.25 + 0.75 * cos_inc) * (0.4 + 0.6 * alb / 0.6)
        psf2 = 1.0  # optics and pixel blur, px^2
        # Covariance A A^T + B B^T + psf^2 I of every spot, its inverse and largest eigenvalue, all at once.
        sxx = A[:, 0] ** 2 + B[:, 0] ** 2 + psf2
        syy = A[:, 1] ** 2 + B[:, 1] ** 2 + psf2
        sxy = A[:, 0] * A[:, 1] + B[:, 0] * B[:, 1]
        det = sxx * syy - sxy**2
        lam = (sxx + syy) / 2 + np.sqrt(((sxx - syy) / 2) ** 2 + sxy**2)
        r = int(min(math.ceil(3.5 * math.sqrt(float(lam.max()))), 40))
        xi, yi = np.round(c[:, 0]).astype(int), np.round(c[:, 1]).astype(int)
        off = np.arange(-r, r + 1)
        dx = (xi[:, None] + off[None]) - c[:, 0:1]  # (K, 2r+1)
        dy = (yi[:, None] + off[None]) - c[:, 1:2]
        ia, ib, ic = (syy / det)[:, None, None], (-sxy / det)[:, None, None], (sxx / det)[:, None, None]
        q = ia * dx[:, None, :] ** 2 + 2 * ib * dy[:, :, None] * dx[:, None, :] + ic * dy[:, :, None] ** 2
        blobs = (peak[:, None, None] * np.exp(-0.5 * q)).astype(np.float32)
        for k in range(K):
            xa, xb = xi[k] - r, xi[k] + r + 1
            ya, yb = yi[k] - r, yi[k] + r + 1
            cxa, cxb, cya, cyb = max(xa, 0), min(xb, self.width), max(ya, 0), min(yb, self.height)
            if cxb <= cxa or cyb <= cya:
                continue
            img[cya:cyb, cxa:cxb] += blobs[k, cya - ya : cyb - ya, cxa - xa : cxb - xa]

    def _draw_cues(self, i: int, img: NDArray[np.float32], seq: int, s: WorldState) -> None:
        lit = [k for k in range(len(self.world.cue_positions_flange)) if s.do(DO_CUE0 + k)]
        if not lit:
            return
        pts, px, vis = self.cue_truth(i, seq, s)
        m = self.models[i]
        z_cam = (pts - m.C) @ self.R_world_cam_true(i, seq, s.picked)[:, 2]
        radius_m = self.world.scenario.tool.cue_diameter_m / 2
        for k in lit:
            if not vis[k]:
                continue
            r = m.f_px * radius_m / max(z_cam[k], 0.05)
            x, y = float(px[k, 0]), float(px[k, 1])
            R = math.ceil(r + 2)
            xi, yi = round(x), round(y)
            xa, xb = max(0, xi - R), min(self.width, xi + R + 1)
            ya, yb = max(0, yi - R), min(self.height, yi + R + 1)
            if xb <= xa or yb <= ya:
                continue
            XX, YY = np.meshgrid(np.arange(xa, xb) - x, np.arange(ya, yb) - y)
            cover = np.clip(r + 0.5 - np.hypot(XX, YY), 0.0, 1.0)
            img[ya:yb, xa:xb] += (230.0 * cover).astype(np.float32)


_RIG_LOCK = threading.Lock()


def rig_for(world: World) -> CameraRig:
    """The world's camera rig (created once, shared by threads)."""
    with _RIG_LOCK:
        rig = getattr(world, "_camera_rig", None)
        if rig is None:
            rig = CameraRig(world)
            world._camera_rig = rig  # type: ignore[attr-defined]
        return rig


def render_camera(world: World, cam_id: int | str, t_s: float, seq: int) -> tuple[NDArray[np.uint8], int]:
    """Render one frame of a ceiling camera: (mono8 image (H, W), acquisition time ns = t_s in ns).

    Deterministic for (scenario seed, camera, seq) and the world's device state.
    """
    return rig_for(world).render(cam_id, t_s, seq)


def project_true(world: World, cam_id: int | str, pts_world: FloatArray, seq: int) -> FloatArray:
    """True pixels (N, 2) of world points in frame `seq` of a camera (see `CameraRig.project_true`)."""
    return rig_for(world).project_true(cam_id, pts_world, seq)
