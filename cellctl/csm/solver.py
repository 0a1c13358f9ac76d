"""CSM solver: per-camera view parameters from tool-cue samples, 3D location of targets, projection.

The procedure of paper 000, section II:

1. choose a local origin, the closer to the target the better (the hint, else the samples' centroid);
2. for each camera estimate C1..C6 from samples flattened about that origin, weighted toward it;
3. estimate the target relative to the origin from the cameras' eqs 1-2;
4. move the origin onto the estimate and repeat from 2 until the shift is negligible.

Projection of a nominal-world point takes the point itself as the local origin: C5, C6 are then its pixels.
Everything is in the "nominal world frame" (the robot's nominal kinematics), never in a calibrated frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.view_params import (
    ViewParams,
    estimate_view_params,
    estimate_view_params_flattened,
    estimate_view_params_z0,
    locate_linear,
)
from cellctl.faults import CsmFitFailed, CsmNotEnoughCameras, CsmTargetOutsideModel, CsmTooFewSamples

FloatArray = NDArray[np.float64]
Samples = Mapping[str, tuple[FloatArray, FloatArray]]

DEFAULT_PRINCIPAL_PX = (639.5, 511.5)  # centre of the cell's 1280 x 1024 cameras


def distance_weights(xyz: FloatArray, origin: FloatArray, scale_m: float) -> FloatArray:
    """Weights that favour samples near the target: 1 / (1 + (d / scale)^2), d = distance to the origin.

    A Cauchy profile rather than a Gaussian: near samples dominate, far ones still keep the fit conditioned
    (the orthographic model needs samples spread in 3D).
    """
    d = np.linalg.norm(np.asarray(xyz, dtype=float) - np.asarray(origin, dtype=float), axis=1)
    return 1.0 / (1.0 + (d / scale_m) ** 2)


@dataclass(frozen=True)
class LocateResult:
    """A located target with the diagnostics of the last iteration.

    Attributes:
        xyz_m: the target in the nominal world frame, m (3,).
        iterations: origin-shift iterations done.
        shift_m: the last origin shift, m.
        residual_px: per camera, distance between the observed target and its reprojection, px.
        nearest_sample_m: distance from the target to the nearest sample, m.
        views: the view parameters about the final origin, per camera.
    """

    xyz_m: FloatArray
    iterations: int
    shift_m: float
    residual_px: dict[str, float]
    nearest_sample_m: float
    views: dict[str, ViewParams] = field(repr=False)


class CsmSolver:
    """Camera-space manipulation from tool-cue samples of two or more uncalibrated cameras.

    Args:
        samples: {camera_id: (xyz (N, 3) nominal world, m; xy (N, 2) pixels)} of tool cues.
        target_hint: where the target is expected (nominal world, m); the first local origin.
        sample_weights: optional {camera_id: (N,)} extra weights (e.g. age weights from a `SampleStore`).
        z0_m: estimated depth of the first local origin along each camera's optical axis, m (one value or per
            camera). It only scales the flattening correction; the layout's 1.5-2.5 m makes 2.0 a fair default.
        principal_px: estimated principal point, px (one pair or per camera); the image centre by default.
        flatten: use the flattening procedure (False: the pure orthographic model of eqs 1-2).
        estimate_z0: estimate each camera's flattening depth Z0 from the samples' perspective (z0_m is then
            the prior); False keeps z0_m, moved along the optical axis with the origin.
        z0_sigma_rel: relative uncertainty of the z0_m prior when estimating Z0.
        principal_sigma_px: if given, the principal point is estimated as well, with principal_px as a prior of
            this sigma, px.
        pixel_sigma_px: assumed cue pixel noise (weighs the priors against the samples), px.
        weight_scale_m: distance at which a sample's weight has dropped to one half, m.
        min_samples: fewer samples than this in a camera raise `CsmTooFewSamples`.
        max_residual_px: a camera whose weighted fit residual is above this raises `CsmFitFailed`.
        max_target_distance_m: a target farther than this from every sample raises `CsmTargetOutsideModel`.
        max_target_residual_px: a located target whose reprojection misses an observation by more than this
            raises `CsmFitFailed` (inconsistent observations, e.g. mismatched spots).
        origin_tol_m: the origin iteration stops when it moves less than this, m.
        max_iterations: the origin iteration raises `CsmFitFailed` after this many rounds without converging.

    Raises:
        ValueError: malformed samples or arguments.
        CsmTooFewSamples: a camera has fewer than `min_samples` samples.
        CsmFitFailed: a camera's model cannot be estimated or fits worse than `max_residual_px`.
    """

    def __init__(
        self,
        samples: Samples,
        *,
        target_hint: FloatArray | None = None,
        sample_weights: Mapping[str, FloatArray] | None = None,
        z0_m: float | Mapping[str, float] = 2.0,
        principal_px: tuple[float, float] | Mapping[str, tuple[float, float]] = DEFAULT_PRINCIPAL_PX,
        flatten: bool = True,
        estimate_z0: bool = True,
        z0_sigma_rel: float = 0.25,
        principal_sigma_px: float | None = None,
        pixel_sigma_px: float = 0.3,
        weight_scale_m: float = 0.10,
        min_samples: int = 8,
        max_residual_px: float = 1.5,
        max_target_distance_m: float = 0.15,
        max_target_residual_px: float = 3.0,
        origin_tol_m: float = 1e-5,
        max_iterations: int = 12,
    ) -> None:
        if not samples:
            raise ValueError("samples is empty: need tool-cue samples from at least one camera")
        if min_samples < 4:
            raise ValueError(f"min_samples must be at least 4 (the model has 6 parameters), got {min_samples}")
        if weight_scale_m <= 0 or origin_tol_m <= 0 or max_iterations < 1:
            raise ValueError("weight_scale_m and origin_tol_m must be positive, max_iterations at least 1")
        self._xyz: dict[str, FloatArray] = {}
        self._xy: dict[str, FloatArray] = {}
        self._w: dict[str, FloatArray] = {}
        for cam, pair in samples.items():
            try:
                xyz_raw, xy_raw = pair
            except (TypeError, ValueError):
                raise ValueError(f"samples[{cam!r}] must be a pair (xyz (N, 3), xy (N, 2))") from None
            xyz = np.asarray(xyz_raw, dtype=float)
            xy = np.asarray(xy_raw, dtype=float)
            if xyz.ndim != 2 or xyz.shape[1] != 3 or xy.shape != (xyz.shape[0], 2):
                raise ValueError(f"samples[{cam!r}]: xyz must be (N, 3) and xy (N, 2), got {xyz.shape} and {xy.shape}")
            if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(xy))):
                raise ValueError(f"samples[{cam!r}] contain non-finite values")
            w = np.ones(len(xyz))
            if sample_weights is not None and cam in sample_weights:
                w = np.asarray(sample_weights[cam], dtype=float)
                if w.shape != (len(xyz),) or not np.all(np.isfinite(w)) or np.any(w < 0):
                    raise ValueError(f"sample_weights[{cam!r}] must be (N,) finite and non-negative")
            n_used = int(np.count_nonzero(w > 0))
            if n_used < min_samples:
                raise CsmTooFewSamples(
                    f"camera {cam} has {n_used} usable samples, the model needs {min_samples}",
                    camera=cam,
                    samples=n_used,
                    needed=min_samples,
                )
            self._xyz[cam], self._xy[cam], self._w[cam] = xyz, xy, w
        self.cameras: tuple[str, ...] = tuple(self._xyz)
        self._z0 = {c: float(z0_m[c] if isinstance(z0_m, Mapping) else z0_m) for c in self.cameras}
        pp = {c: principal_px[c] if isinstance(principal_px, Mapping) else principal_px for c in self.cameras}
        self._pp = {c: (float(v[0]), float(v[1])) for c, v in pp.items()}
        if any(not z > 0 for z in self._z0.values()):
            raise ValueError(f"z0_m must be positive, got {self._z0}")
        self.flatten = flatten
        self.estimate_z0 = estimate_z0
        self.z0_sigma_rel = float(z0_sigma_rel)
        self.principal_sigma_px = principal_sigma_px
        self.pixel_sigma_px = float(pixel_sigma_px)
        self.weight_scale_m = float(weight_scale_m)
        self.max_residual_px = float(max_residual_px)
        self.max_target_distance_m = float(max_target_distance_m)
        self.max_target_residual_px = float(max_target_residual_px)
        self.origin_tol_m = float(origin_tol_m)
        self.max_iterations = int(max_iterations)
        self._all_xyz = np.vstack(list(self._xyz.values()))
        if target_hint is not None:
            hint = np.asarray(target_hint, dtype=float).reshape(-1)
            if hint.shape != (3,) or not np.all(np.isfinite(hint)):
                raise ValueError(f"target_hint must be 3 finite coordinates, got {target_hint!r}")
            self._origin0 = hint
        else:
            self._origin0 = self._all_xyz.mean(axis=0)
        # Z0 is given for the first origin; for others it follows the origin along the optical axis.
        self._axis_ref: dict[str, FloatArray] = {}
        self._cache: dict[tuple[float, float, float], dict[str, ViewParams]] = {}
        self._last: dict[str, ViewParams] = self.fit(self._origin0)

    # --- models ---------------------------------------------------------------------------------------------

    def fit(self, origin: FloatArray) -> dict[str, ViewParams]:
        """Each camera's view parameters about a local origin, weighted toward it (cached per origin).

        Raises:
            CsmFitFailed: a camera's samples cannot be fitted, or its residual is above the limit.
        """
        o = np.asarray(origin, dtype=float).reshape(3)
        key = (round(float(o[0]), 9), round(float(o[1]), 9), round(float(o[2]), 9))
        if key in self._cache:
            return self._cache[key]
        out: dict[str, ViewParams] = {}
        for cam in self.cameras:
            out[cam] = self._fit_camera(cam, o)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = out
        self._last = out
        return out

    def _fit_camera(self, cam: str, o: FloatArray) -> ViewParams:
        xyz, xy = self._xyz[cam], self._xy[cam]
        w = self._w[cam] * distance_weights(xyz, o, self.weight_scale_m)
        prev = self._last.get(cam) if hasattr(self, "_last") else None
        try:
            if not self.flatten:
                view = estimate_view_params(xyz, xy, w, o, prev)
            else:
                axis_ref = self._axis_ref.get(cam)
                z0 = self._z0[cam]
                if axis_ref is not None:
                    z0 += float(axis_ref @ (o - self._origin0))
                if self.estimate_z0:
                    view = estimate_view_params_z0(
                        xyz,
                        xy,
                        w,
                        o,
                        z0,
                        np.asarray(self._pp[cam]),
                        prev,
                        z0_sigma_rel=self.z0_sigma_rel,
                        pixel_sigma_px=self.pixel_sigma_px,
                        principal_sigma_px=self.principal_sigma_px,
                    )
                else:
                    view = estimate_view_params_flattened(xyz, xy, w, o, z0, np.asarray(self._pp[cam]), prev)
                if axis_ref is None:
                    self._axis_ref[cam] = view.optical_axis
        except ValueError as exc:
            raise CsmFitFailed(f"camera {cam}: {exc}", camera=cam) from exc
        if not math.isfinite(view.rms_px) or view.rms_px > self.max_residual_px:
            raise CsmFitFailed(
                f"camera {cam}: fit residual {view.rms_px:.3f} px is above {self.max_residual_px} px",
                camera=cam,
                rms_px=view.rms_px,
                origin_m=o.tolist(),
            )
        return view

    def location_sigma_m(self, point_m: FloatArray) -> FloatArray:
        """Standard deviation (3,) of a point located from one observation per camera with the fits' noise, m.

        The models about the point (`fit`), each camera's 2x3 map from the point to its pixels, and each camera's
        fit residual as its pixel noise: the covariance of the least-squares location. The fit residual carries
        what the models cannot follow (sample noise, each sample frame's camera shake), so this is the scale of
        the location error near the point; callers calibrate a multiple of it against the twin.

        Raises:
            CsmFitFailed: the models about the point cannot be fitted.
            ValueError: fewer than two cameras.
        """
        views = self.fit(np.asarray(point_m, dtype=float).reshape(3))
        if len(views) < 2:
            raise ValueError(f"a location needs at least two cameras, got {len(views)}")
        info = np.zeros((3, 3))
        for v in views.values():
            J = v.A  # at the origin itself the flattening factor is one
            info += J.T @ J / max(v.rms_px, 0.05) ** 2
        return np.sqrt(np.diag(np.linalg.inv(info)))

    @property
    def residuals_px(self) -> dict[str, float]:
        """Weighted rms residual of each camera's latest fit, px."""
        return {cam: v.rms_px for cam, v in self._last.items()}

    @property
    def views(self) -> dict[str, ViewParams]:
        """Each camera's latest view parameters."""
        return dict(self._last)

    def nearest_sample_m(self, xyz: FloatArray) -> FloatArray:
        """Distance from each point (M, 3) or one point (3,) to the nearest sample, m."""
        pts = np.atleast_2d(np.asarray(xyz, dtype=float))
        d2 = ((pts[:, None, :] - self._all_xyz[None, :, :]) ** 2).sum(axis=2)
        return np.sqrt(d2.min(axis=1))

    # --- locate ---------------------------------------------------------------------------------------------

    def _observations(self, targets_px: Mapping[str, FloatArray]) -> tuple[list[str], FloatArray]:
        unknown = [c for c in targets_px if c not in self._xyz]
        if unknown:
            raise ValueError(f"no samples for camera(s) {unknown}; known cameras: {list(self.cameras)}")
        cams = [c for c in self.cameras if c in targets_px and targets_px[c] is not None]
        obs = [np.asarray(targets_px[c], dtype=float) for c in cams]
        return cams, np.stack(obs) if obs else np.zeros((0, 0, 2))

    def locate(self, targets_px: Mapping[str, FloatArray]) -> FloatArray:
        """The target's nominal-world position (3,), m, from its pixels in two or more cameras.

        Args:
            targets_px: {camera_id: (x, y)} of the target.

        Raises:
            CsmNotEnoughCameras: fewer than two cameras saw the target.
            CsmFitFailed: a fit failed, the origin iteration did not converge, or the observations disagree.
            CsmTargetOutsideModel: the target is too far from every sample; re-sample near it.
        """
        return self.locate_detailed(targets_px).xyz_m

    def locate_detailed(self, targets_px: Mapping[str, FloatArray]) -> LocateResult:
        """`locate` with its diagnostics (iterations, per-camera residual, distance to the samples)."""
        cams, obs = self._observations(targets_px)
        obs = obs.reshape(len(cams), -1) if len(cams) else obs
        if len(cams) and obs.shape[1] != 2:
            raise ValueError("each target observation must be one (x, y) pair")
        ok = [c for c, x in zip(cams, obs, strict=True) if np.all(np.isfinite(x))]
        if len(ok) < 2:
            raise CsmNotEnoughCameras(f"target seen by {len(ok)} camera(s) {ok}; need two", cameras=ok)
        obs = np.stack([x for c, x in zip(cams, obs, strict=True) if c in ok])[:, None, :]
        origin = self._origin0.copy()
        shift = math.inf
        it = 0
        for it in range(1, self.max_iterations + 1):  # noqa: B007
            views = self.fit(origin)
            xyz, _ = locate_linear([views[c] for c in ok], obs)
            est = xyz[0]
            if not np.all(np.isfinite(est)):
                raise CsmFitFailed("the cameras' models give no unique target position", cameras=ok)
            shift = float(np.linalg.norm(est - origin))
            origin = est
            if shift < self.origin_tol_m:
                break
        else:
            raise CsmFitFailed(
                f"origin iteration did not converge in {self.max_iterations} rounds (last shift {shift * 1e3:.3f} mm)",
                shift_m=shift,
            )
        views = self.fit(origin)
        residual = {c: float(np.linalg.norm(views[c].project(origin)[0] - obs[i, 0])) for i, c in enumerate(ok)}
        nearest = float(self.nearest_sample_m(origin)[0])
        if nearest > self.max_target_distance_m:
            raise CsmTargetOutsideModel(
                f"target {np.round(origin, 4).tolist()} m is {nearest:.3f} m from the nearest sample "
                f"(limit {self.max_target_distance_m} m)",
                target_m=origin.tolist(),
                nearest_sample_m=nearest,
            )
        worst = max(residual, key=lambda c: residual[c])
        if residual[worst] > self.max_target_residual_px:
            raise CsmFitFailed(
                f"target observations disagree: camera {worst} misses the located target by {residual[worst]:.2f} px",
                camera=worst,
                residual_px=residual,
            )
        return LocateResult(
            xyz_m=origin, iterations=it, shift_m=shift, residual_px=residual, nearest_sample_m=nearest, views=views
        )

    def locate_many(
        self,
        targets_px: Mapping[str, FloatArray],
        *,
        origin: FloatArray | None = None,
        max_distance_m: float | None = None,
        rounds: int = 2,
    ) -> FloatArray:
        """Many targets at once (e.g. laser spots) with one model per camera, vectorised.

        The local origin starts at `origin` (default: the target hint) and moves to the median of the located
        points for each further round; flattening keeps a single model accurate over a region of a few
        decimetres. Use `locate` for the one target that the tool must reach.

        Args:
            targets_px: {camera_id: (M, 2)} with the same M targets in every camera; NaN rows where a camera
                did not see a target.
            origin: first local origin, m.
            max_distance_m: targets farther than this from every sample become NaN (None: no check).
            rounds: model refits about the moving origin.

        Returns:
            (M, 3) nominal-world positions, m; NaN rows for targets seen by fewer than two cameras or outside.

        Raises:
            CsmNotEnoughCameras: fewer than two cameras given.
            CsmFitFailed: a camera's fit failed.
        """
        cams, obs = self._observations(targets_px)
        if len(cams) < 2:
            raise CsmNotEnoughCameras(f"observations from {len(cams)} camera(s); need two", cameras=cams)
        if obs.ndim != 3 or obs.shape[2] != 2:
            raise ValueError(f"each camera's targets must be (M, 2), got {obs.shape[1:]}")
        o = self._origin0.copy() if origin is None else np.asarray(origin, dtype=float).reshape(3)
        xyz = np.full((obs.shape[1], 3), np.nan)
        for _ in range(max(1, rounds)):
            views = self.fit(o)
            xyz, _ = locate_linear([views[c] for c in cams], obs)
            good = np.all(np.isfinite(xyz), axis=1)
            if not np.any(good):
                break
            o = np.median(xyz[good], axis=0)
        if max_distance_m is not None:
            good = np.all(np.isfinite(xyz), axis=1)
            far = np.zeros(len(xyz), dtype=bool)
            far[good] = self.nearest_sample_m(xyz[good]) > max_distance_m
            xyz[far] = np.nan
        return xyz

    # --- project --------------------------------------------------------------------------------------------

    def project(self, xyz: FloatArray) -> dict[str, FloatArray]:
        """Each camera's pixels (x, y) of a nominal-world point: the point itself is the local origin.

        Raises:
            ValueError: xyz is not 3 finite coordinates.
            CsmFitFailed: a camera's fit failed.
        """
        p = np.asarray(xyz, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"xyz must be 3 finite coordinates, got {xyz!r}")
        views = self.fit(p)
        return {cam: np.array(v.c[4:6]) for cam, v in views.items()}

    def project_many(self, xyz: FloatArray, *, origin: FloatArray | None = None) -> dict[str, FloatArray]:
        """Pixels (M, 2) per camera of many points with one model about `origin` (default: their mean)."""
        pts = np.atleast_2d(np.asarray(xyz, dtype=float))
        if pts.shape[1] != 3:
            raise ValueError(f"xyz must be (M, 3), got {pts.shape}")
        o = pts.mean(axis=0) if origin is None else np.asarray(origin, dtype=float).reshape(3)
        views = self.fit(o)
        return {cam: v.project(pts) for cam, v in views.items()}

    def summary(self) -> dict[str, object]:
        """Plain data for the `/csm/model` topic and decisions."""
        return {
            "cameras": {cam: {**v.summary(), "samples": len(self._xyz[cam])} for cam, v in self._last.items()},
            "worst_residual_px": max(self.residuals_px.values()),
        }
