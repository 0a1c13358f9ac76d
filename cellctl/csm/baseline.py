"""Calibrate-once baseline: a full pinhole camera per camera fitted once, then triangulation.

This is what CSM is compared against (paper 000, section II: "calibration relies entirely on an accurate
camera model and robot kinematics model ... a slight shift ... will corrupt the whole elaborate global model").
Each camera gets a pinhole model (fx, fy, cx, cy, rotation, translation, optional radial k1) from the first
cue samples over the workspace: a normalised DLT (Hartley) for the start, decomposed by RQ, then a nonlinear
reprojection fit. Targets are triangulated with the models kept fixed: when a camera is bumped, the baseline
does not know.

Distortion model: normalised coordinates n = (X/Z, Y/Z), distorted n_d = n (1 + k1 |n|^2), pixel
(fx n_dx + cx, fy n_dy + cy).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import rq
from scipy.optimize import least_squares

from cellctl.csm.kinematics import matrix_to_rotvec, rotvec_to_matrix
from cellctl.faults import CsmFitFailed, CsmNotEnoughCameras, CsmTooFewSamples

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera with radial distortion k1: world point X maps to camera R X + t."""

    fx: float
    fy: float
    cx: float
    cy: float
    R: FloatArray
    t: FloatArray
    k1: float = 0.0
    rms_px: float = 0.0

    def project(self, xyz: FloatArray) -> FloatArray:
        """Pixels (N, 2) of world points (N, 3)."""
        P = np.atleast_2d(np.asarray(xyz, dtype=float)) @ self.R.T + self.t
        n = P[:, :2] / P[:, 2:3]
        n = n * (1.0 + self.k1 * np.sum(n * n, axis=1, keepdims=True))
        return np.column_stack([self.fx * n[:, 0] + self.cx, self.fy * n[:, 1] + self.cy])

    def undistort_normalised(self, xy: FloatArray, iterations: int = 10) -> FloatArray:
        """Undistorted normalised coordinates (N, 2) of pixels (fixed-point inversion of the k1 model)."""
        pix = np.atleast_2d(np.asarray(xy, dtype=float))
        nd = np.column_stack([(pix[:, 0] - self.cx) / self.fx, (pix[:, 1] - self.cy) / self.fy])
        n = nd.copy()
        for _ in range(iterations):
            n = nd / (1.0 + self.k1 * np.sum(n * n, axis=1, keepdims=True))
        return n

    @property
    def centre_m(self) -> FloatArray:
        """Optical centre in the world frame."""
        return -self.R.T @ self.t


def _normalise(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Hartley normalisation: centroid to 0, mean distance sqrt(dim); returns (points, T)."""
    dim = pts.shape[1]
    c = pts.mean(axis=0)
    s = math.sqrt(dim) / max(float(np.mean(np.linalg.norm(pts - c, axis=1))), 1e-12)
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * c
    return (pts - c) * s, T


def dlt(xyz: FloatArray, xy: FloatArray) -> FloatArray:
    """The 3x4 projection matrix by normalised direct linear transform (>= 6 points in general position)."""
    X, TX = _normalise(xyz)
    x, Tx = _normalise(xy)
    rows = []
    for (a, b, c), (u, v) in zip(X, x, strict=True):
        rows.append([a, b, c, 1, 0, 0, 0, 0, -u * a, -u * b, -u * c, -u])
        rows.append([0, 0, 0, 0, a, b, c, 1, -v * a, -v * b, -v * c, -v])
    _, _, Vt = np.linalg.svd(np.array(rows))
    Pn = Vt[-1].reshape(3, 4)
    return np.linalg.inv(Tx) @ Pn @ TX


def _decompose(P: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """K, R, t of P = K [R | t] with a positive diagonal of K and det R = +1."""
    K, R = rq(P[:, :3])
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    if np.linalg.det(R) < 0:
        R, t = -R, -t
    return K / K[2, 2], R, t


def fit_pinhole(xyz: FloatArray, xy: FloatArray, *, with_k1: bool = True) -> PinholeCamera:
    """A pinhole camera (optionally with radial k1) fitted to point correspondences.

    Args:
        xyz: world points (N, 3), N >= 6, not coplanar.
        xy: their pixels (N, 2).
        with_k1: also estimate radial distortion.

    Raises:
        CsmTooFewSamples: fewer than 6 correspondences.
        CsmFitFailed: the correspondences do not determine a camera.
        ValueError: bad shapes or non-finite values.
    """
    pts = np.asarray(xyz, dtype=float)
    pix = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pix.shape != (pts.shape[0], 2):
        raise ValueError(f"xyz must be (N, 3) and xy (N, 2), got {pts.shape} and {pix.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(pix))):
        raise ValueError("correspondences must be finite")
    if len(pts) < 6:
        raise CsmTooFewSamples(f"a pinhole fit needs 6 correspondences, got {len(pts)}", samples=len(pts))
    P = dlt(pts, pix)
    K, R, t = _decompose(P)
    if not np.all(np.isfinite(K)) or (pts @ R.T + t)[:, 2].min() <= 0:
        raise CsmFitFailed("DLT gave no camera in front of the samples")
    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], matrix_to_rotvec(R), t, [0.0]])

    def unpack(x: FloatArray) -> PinholeCamera:
        return PinholeCamera(
            float(x[0]),
            float(x[1]),
            float(x[2]),
            float(x[3]),
            rotvec_to_matrix(x[4:7]),
            x[7:10].copy(),
            float(x[10]) if with_k1 else 0.0,
        )

    def fun(x: FloatArray) -> FloatArray:
        return (unpack(x).project(pts) - pix).ravel()

    n_par = 11 if with_k1 else 10
    res = least_squares(
        lambda x: fun(np.concatenate([x, [0.0]]) if not with_k1 else x),
        x0[:n_par],
        method="lm",
        x_scale="jac",
        max_nfev=2000,
    )
    x = res.x if with_k1 else np.concatenate([res.x, [0.0]])
    cam = unpack(x)
    r = cam.project(pts) - pix
    rms = math.sqrt(float(np.mean(np.sum(r * r, axis=1))))
    return PinholeCamera(cam.fx, cam.fy, cam.cx, cam.cy, cam.R, cam.t, cam.k1, rms)


def triangulate(cameras: Mapping[str, PinholeCamera], targets_px: Mapping[str, FloatArray]) -> FloatArray:
    """A 3D point from two or more calibrated cameras: linear (undistorted rays) then reprojection LSQ.

    Raises:
        CsmNotEnoughCameras: fewer than two cameras saw the target.
        ValueError: a camera without a model.
    """
    unknown = [c for c in targets_px if c not in cameras]
    if unknown:
        raise ValueError(f"no calibration for camera(s) {unknown}")
    used = [c for c, x in targets_px.items() if x is not None and np.all(np.isfinite(np.asarray(x, dtype=float)))]
    if len(used) < 2:
        raise CsmNotEnoughCameras(f"target seen by {len(used)} camera(s); need two", cameras=used)
    rows = []
    for c in used:
        cam = cameras[c]
        n = cam.undistort_normalised(np.asarray(targets_px[c], dtype=float).reshape(1, 2))[0]
        P = np.hstack([cam.R, cam.t[:, None]])
        rows.append(n[0] * P[2] - P[0])
        rows.append(n[1] * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.array(rows))
    X0 = Vt[-1][:3] / Vt[-1][3]

    def fun(X: FloatArray) -> FloatArray:
        return np.concatenate(
            [cameras[c].project(X[None, :])[0] - np.asarray(targets_px[c], dtype=float).reshape(2) for c in used]
        )

    return np.asarray(least_squares(fun, X0, method="lm").x)


class BaselineSolver:
    """Calibrate once from the first samples, then triangulate with the fixed models.

    Args:
        samples: {camera_id: (xyz (N, 3) nominal world, xy (N, 2) pixels)}, as for `CsmSolver`.
        with_k1: estimate radial distortion.

    Raises:
        CsmTooFewSamples, CsmFitFailed: as `fit_pinhole`.
    """

    def __init__(self, samples: Mapping[str, tuple[FloatArray, FloatArray]], *, with_k1: bool = True) -> None:
        self.cameras_model: dict[str, PinholeCamera] = {
            cam: fit_pinhole(xyz, xy, with_k1=with_k1) for cam, (xyz, xy) in samples.items()
        }

    @property
    def residuals_px(self) -> dict[str, float]:
        """Calibration rms residual per camera, px."""
        return {c: m.rms_px for c, m in self.cameras_model.items()}

    def locate(self, targets_px: Mapping[str, FloatArray]) -> FloatArray:
        """Triangulated target (3,), nominal world frame of the calibration, m."""
        return triangulate(self.cameras_model, targets_px)

    def project(self, xyz: FloatArray) -> dict[str, FloatArray]:
        """Pixels (x, y) of a world point in each calibrated camera."""
        p = np.asarray(xyz, dtype=float).reshape(1, 3)
        return {c: m.project(p)[0] for c, m in self.cameras_model.items()}
