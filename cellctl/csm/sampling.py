"""Where to sample the tool's cues for CSM, and the store that keeps samples current.

Sampling plan. The orthographic model with flattening is only exact near the samples (the paper's
"asymptotic-limit region", in physical and in joint space), so the samples for a target are taken with the
tool close to the posture it will have at the target: the juncture spread over a small box pulled back from the
target along the approach direction (the tool must not touch the stack while sampling), orientations tilted a
few degrees about the insertion posture (the spread in orientation makes the six cues cover depth, which the fit
needs), every pose reachable near the current joint angles (no wrist flips) and, if a visibility test is given,
with its cues visible. Poses follow a scrambled Sobol design so that any prefix is spread out; they are ordered
for a short path.

Sample store. Every time the cue LEDs are lit and the cameras see them (the sampling poses, but also ordinary
motions that pass through the camera region), the nominal cue positions and their pixels go into the store with
a timestamp. The solver gets age weights (half-life), so old samples fade; samples beyond `max_age_s` and the
oldest beyond `max_per_camera` are dropped. A camera that moved (a bump) makes fresh samples disagree with the
model from the older ones; `check_bump` detects that and drops that camera's samples older than the fresh ones,
so the next model is built only from samples taken after the bump.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import qmc

from cellctl.csm.kinematics import DhParams, forward, rotvec_to_matrix
from cellctl.csm.kinematics import inverse as ik_inverse
from cellctl.csm.positioning import (
    DEFAULT_JUNCTURE_FLANGE_M,
    DEFAULT_Y_REFERENCE,
    flange_pose_for_juncture,
    juncture_position,
)
from cellctl.faults import CsmTooFewSamples, NoIkSolution

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SamplingPlan:
    """Joint angles to visit for CSM samples near a target.

    Attributes:
        poses: joint angles (K, 6), rad, in visiting order.
        juncture_m: where the juncture is at each pose, nominal world (K, 3), m.
        skipped: candidate poses dropped (unreachable, joint jump, cues not visible).
    """

    poses: FloatArray
    juncture_m: FloatArray
    skipped: int

    def __len__(self) -> int:
        return int(self.poses.shape[0])


def plan_samples(
    dh: DhParams,
    target_m: FloatArray,
    approach: FloatArray,
    q_seed: FloatArray,
    *,
    n_poses: int = 31,
    min_poses: int = 6,
    standoff_m: float = 0.02,
    depth_m: float = 0.0,
    spread_m: float = 0.06,
    spread_y_m: float | None = None,
    tilt_rad: float = math.radians(3.0),
    roll_rad: float = 0.0,
    juncture_flange_m: ArrayLike = DEFAULT_JUNCTURE_FLANGE_M,
    y_reference: ArrayLike = DEFAULT_Y_REFERENCE,
    max_joint_step_rad: float = 1.0,
    min_juncture_z_m: float | None = None,
    visible: Callable[[FloatArray], bool] | None = None,
    seed: int = 0,
) -> SamplingPlan:
    """A sampling plan: `n_poses` reachable poses with the tool near the target in its insertion posture.

    Args:
        dh: nominal DH table.
        target_m: the (estimated) target, nominal world, m.
        approach: insertion direction (flange z at the target).
        q_seed: current joint angles, rad.
        n_poses: poses wanted (each gives one sample per visible cue per camera).
        min_poses: fewer reachable poses than this raise `CsmTooFewSamples`.
        standoff_m: the juncture stays at least this far back from the target along the approach, m (the tool
            never enters the stack while sampling).
        depth_m: the juncture is spread over a further `depth_m` back along the approach, m.
        spread_m: half-size of the spread across the approach direction, m (along the flange x axis, and along
            flange y too unless `spread_y_m` is given). The model is exact only near the samples: the spots it
            locates lie over the whole corner-and-slot region (0.5 m along the face), and a spread much smaller
            than that leaves it extrapolating (measured on the twin: +-0.06 m scatters the located floor spots
            by 1.4 mm, +-0.15 m by 0.3 mm, for the same number of poses).
        spread_y_m: half-size of the spread along the flange y axis (vertical in the insertion posture), m;
            None: `spread_m`.
        tilt_rad: largest tilt of the tool away from the insertion posture, rad. Keep it small: the arm's
            kinematic error is partly fixed to the tool, and rotates with it, so samples at other orientations
            see a different nominal-to-true offset than the insertion posture will (the paper's asymptotic
            region in joint space).
        roll_rad: roll of the insertion posture about the approach.
        juncture_flange_m: the juncture in the flange frame.
        y_reference: see `positioning.tool_rotation`.
        max_joint_step_rad: a pose whose joints differ from the seed by more is dropped (no flips).
        min_juncture_z_m: a pose whose juncture (nominal) is lower than this is dropped, m (the tool hangs below
            the juncture: on the lowest layers the spread would take it down to the pallet); the centre pose is
            kept whatever its height (the finger goes there anyway). None: no limit.
        visible: optional test `visible(q) -> bool` (e.g. enough cues in every camera).
        seed: scrambling seed of the design.

    Raises:
        CsmTooFewSamples: fewer than `min_poses` usable poses.
        ValueError: bad arguments.
    """
    spread_y = spread_m if spread_y_m is None else spread_y_m
    if n_poses < 1 or min_poses < 1 or min(spread_m, spread_y, depth_m, tilt_rad, standoff_m) < 0:
        raise ValueError("n_poses, min_poses must be positive; spread, depth, tilt, standoff non-negative")
    t = np.asarray(target_m, dtype=float).reshape(3)
    a = np.asarray(approach, dtype=float).reshape(3)
    a = a / np.linalg.norm(a)
    seed_q = np.asarray(q_seed, dtype=float).reshape(6)
    centre = t - standoff_m * a
    T0 = flange_pose_for_juncture(
        centre, a, roll_rad=roll_rad, juncture_flange_m=juncture_flange_m, y_reference=y_reference
    )
    # Axes of the spread: two across the approach (the flange x and y at the insertion posture), one back along it.
    across = T0[:3, :2]
    j_fl = np.asarray(juncture_flange_m, dtype=float).reshape(3)
    # Candidates: the centre pose first, then antithetic pairs (u, -u) of a Sobol design over (across the approach)
    # x (back along it) x (tilt about the juncture). Pairs keep the samples' mean pose, in joint space too, at the
    # centre pose: the arm's kinematic error varies smoothly with q, and a fit to samples symmetric about q* is
    # right at q* to first order (the same reason the weighted samples should surround the target in space).
    n_cand = 1 << max(4, math.ceil(math.log2(2 * n_poses)))
    design = qmc.Sobol(d=6, scramble=True, seed=seed).random(n_cand) * 2.0 - 1.0
    design[0] = 0.0
    poses: list[FloatArray] = []
    junctures: list[FloatArray] = []
    skipped = 0

    def pose_for(u: FloatArray, z_limit: bool = True) -> tuple[FloatArray, FloatArray] | None:
        p = centre + across @ (u[:2] * (spread_m, spread_y)) - depth_m * 0.5 * (u[2] + 1.0) * a
        R = rotvec_to_matrix(u[3:] * tilt_rad / math.sqrt(3.0)) @ T0[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p - R @ j_fl  # tilt about the juncture: it stays clear of the stack
        if z_limit and min_juncture_z_m is not None and float(p[2]) < min_juncture_z_m:
            return None
        try:
            q = ik_inverse(dh, T, seed_q)
        except NoIkSolution:
            return None
        if float(np.max(np.abs(q - seed_q))) > max_joint_step_rad or (visible is not None and not visible(q)):
            return None
        return q, p

    q_centre_p = pose_for(design[0], z_limit=False)  # the target's own pose: where the finger will go anyway
    if q_centre_p is None:
        raise CsmTooFewSamples(
            f"the centre sampling pose near {np.round(t, 3).tolist()} is not reachable", usable=0, needed=min_poses
        )
    q_centre = q_centre_p[0]
    # The tip must stay clear of the stack: at least half the standoff in front of the target plane.
    clear_limit = float(t @ a) - 0.5 * standoff_m
    for k, u in enumerate(design):
        if len(poses) >= n_poses:
            break
        if k == 0:
            poses.append(q_centre)
            junctures.append(q_centre_p[1])
            continue
        if len(poses) + 2 > n_poses:
            break
        plus = pose_for(u)
        if plus is None:
            skipped += 2
            continue
        # Mirror in joint space: the pair's mean is exactly the centre pose (first-order cancellation of the
        # arm's error), where a Cartesian mirror would not be near the shoulder singularity.
        q_minus = 2.0 * q_centre - plus[0]
        p_minus = juncture_position(dh, q_minus, j_fl)
        too_low = min_juncture_z_m is not None and float(p_minus[2]) < min_juncture_z_m
        if too_low or float(p_minus @ a) > clear_limit or float(np.max(np.abs(q_minus - seed_q))) > max_joint_step_rad:
            skipped += 2
            continue
        if visible is not None and not visible(q_minus):
            skipped += 2
            continue
        poses.extend([plus[0], q_minus])
        junctures.extend([plus[1], p_minus])
    if len(poses) < min_poses:
        raise CsmTooFewSamples(
            f"only {len(poses)} of the sampling poses near {np.round(t, 3).tolist()} are usable (need {min_poses})",
            usable=len(poses),
            needed=min_poses,
        )
    order = _short_path(np.array(poses), seed_q)
    return SamplingPlan(poses=np.array(poses)[order], juncture_m=np.array(junctures)[order], skipped=skipped)


def _short_path(poses: FloatArray, start: FloatArray) -> list[int]:
    """Greedy nearest-neighbour order through the poses in joint space, from the start."""
    left = list(range(len(poses)))
    order: list[int] = []
    cur = start
    while left:
        k = min(left, key=lambda i: float(np.max(np.abs(poses[i] - cur))))
        order.append(k)
        left.remove(k)
        cur = poses[k]
    return order


def cue_positions_nominal(dh: DhParams, q: FloatArray, cues_flange_m: FloatArray) -> FloatArray:
    """Nominal-world positions (C, 3) of the tool cues at joint angles q: the xyz side of a sample."""
    T = forward(dh, q)
    return np.asarray(cues_flange_m, dtype=float) @ T[:3, :3].T + T[:3, 3]


class SampleStore:
    """Timestamped cue samples per camera, with age weights and bump handling.

    Args:
        half_life_s: age at which a sample's weight is one half, s.
        max_age_s: older samples are dropped, s.
        max_per_camera: beyond this the oldest samples of a camera are dropped.
        bump_residual_px: fresh samples whose median miss against the current model exceeds this mean the
            camera moved.
    """

    def __init__(
        self,
        *,
        half_life_s: float = 900.0,
        max_age_s: float = 4 * 3600.0,
        max_per_camera: int = 600,
        bump_residual_px: float = 2.0,
    ) -> None:
        if half_life_s <= 0 or max_age_s <= 0 or max_per_camera < 1 or bump_residual_px <= 0:
            raise ValueError("half_life_s, max_age_s, bump_residual_px must be positive, max_per_camera >= 1")
        self.half_life_s = float(half_life_s)
        self.max_age_s = float(max_age_s)
        self.max_per_camera = int(max_per_camera)
        self.bump_residual_px = float(bump_residual_px)
        self._xyz: dict[str, FloatArray] = {}
        self._xy: dict[str, FloatArray] = {}
        self._t: dict[str, FloatArray] = {}
        self._q: dict[str, FloatArray] = {}

    @property
    def cameras(self) -> tuple[str, ...]:
        """Cameras with at least one sample."""
        return tuple(c for c, t in self._t.items() if len(t))

    def count(self, camera_id: str) -> int:
        """Samples held for a camera."""
        return len(self._t.get(camera_id, ()))

    def add(self, camera_id: str, xyz: FloatArray, xy: FloatArray, t_s: float, q: FloatArray | None = None) -> int:
        """Add samples of one camera taken at time t_s; rows with NaN pixels (cue not seen) are skipped.

        Args:
            camera_id: the camera.
            xyz: nominal cue positions (N, 3), m.
            xy: their pixels (N, 2); NaN rows where the cue was not seen.
            t_s: when the samples were taken, s.
            q: the joint angles they were taken at, (6,) or per sample (N, 6) (for joint-space weights); None
                if unknown.

        Returns:
            The number of samples added.

        Raises:
            ValueError: shapes do not match or xyz is not finite.
        """
        pts = np.atleast_2d(np.asarray(xyz, dtype=float))
        pix = np.atleast_2d(np.asarray(xy, dtype=float))
        if pts.shape[1] != 3 or pix.shape != (pts.shape[0], 2):
            raise ValueError(f"xyz must be (N, 3) and xy (N, 2), got {pts.shape} and {pix.shape}")
        if not np.all(np.isfinite(pts)) or not math.isfinite(t_s):
            raise ValueError("sample positions and time must be finite")
        qa = np.full((len(pts), 6), np.nan) if q is None else np.asarray(q, dtype=float)
        if qa.shape == (6,):
            qa = np.tile(qa, (len(pts), 1))
        if qa.shape != (len(pts), 6):
            raise ValueError(f"q must be (6,) or (N, 6) with N={len(pts)}, got {qa.shape}")
        ok = np.all(np.isfinite(pix), axis=1)
        pts, pix, qa = pts[ok], pix[ok], qa[ok]
        self._q[camera_id] = np.vstack([self._q.get(camera_id, np.zeros((0, 6))), qa])
        old_xyz = self._xyz.get(camera_id, np.zeros((0, 3)))
        old_xy = self._xy.get(camera_id, np.zeros((0, 2)))
        old_t = self._t.get(camera_id, np.zeros(0))
        self._xyz[camera_id] = np.vstack([old_xyz, pts])
        self._xy[camera_id] = np.vstack([old_xy, pix])
        self._t[camera_id] = np.concatenate([old_t, np.full(len(pts), float(t_s))])
        self._trim(camera_id, float(t_s))
        return len(pts)

    def add_pose(
        self, dh: DhParams, q: FloatArray, cues_flange_m: FloatArray, pixels: Mapping[str, FloatArray], t_s: float
    ) -> int:
        """Add the cues seen at one pose: nominal cue positions from q, pixels per camera (C, 2), NaN unseen."""
        xyz = cue_positions_nominal(dh, q, cues_flange_m)
        return sum(self.add(cam, xyz, xy, t_s, q) for cam, xy in pixels.items())

    def _trim(self, camera_id: str, now_s: float) -> None:
        t = self._t[camera_id]
        keep = t >= now_s - self.max_age_s
        if int(keep.sum()) > self.max_per_camera:
            idx = np.flatnonzero(keep)
            keep[idx[: len(idx) - self.max_per_camera]] = False
        self._xyz[camera_id] = self._xyz[camera_id][keep]
        self._xy[camera_id] = self._xy[camera_id][keep]
        self._q[camera_id] = self._q[camera_id][keep]
        self._t[camera_id] = t[keep]

    def drop_before(self, t_s: float, camera_id: str | None = None) -> int:
        """Drop samples older than t_s (of one camera, or all): after a bump, keep only what followed it.

        Returns:
            Samples dropped.
        """
        dropped = 0
        for cam in [camera_id] if camera_id is not None else list(self._t):
            if cam not in self._t:
                continue
            keep = self._t[cam] >= t_s
            dropped += int((~keep).sum())
            self._xyz[cam], self._xy[cam], self._t[cam] = self._xyz[cam][keep], self._xy[cam][keep], self._t[cam][keep]
            self._q[cam] = self._q[cam][keep]
        return dropped

    def samples(self) -> dict[str, tuple[FloatArray, FloatArray]]:
        """{camera_id: (xyz, xy)} for `CsmSolver`."""
        return {c: (self._xyz[c].copy(), self._xy[c].copy()) for c in self.cameras}

    def weights(
        self, now_s: float, q_ref: FloatArray | None = None, joint_scale_rad: float = 0.1
    ) -> dict[str, FloatArray]:
        """Per-camera sample weights aligned with `samples()`: age, and closeness in joint space.

        Age: 0.5 ** (age / half_life). Joint space (if `q_ref`, e.g. the planned insertion pose, is given):
        1 / (1 + (|q - q_ref| / joint_scale)^2); the arm's kinematic error varies with the joints, so samples
        taken in a posture like the one the tool will have at the target see the same nominal-to-true offset
        (the paper's asymptotic-limit region "both in physical space and joint space"). Samples stored without
        joint angles get joint weight 1.
        """
        out = {}
        for c in self.cameras:
            w = 0.5 ** (np.maximum(now_s - self._t[c], 0.0) / self.half_life_s)
            if q_ref is not None:
                d = np.linalg.norm(self._q[c] - np.asarray(q_ref, dtype=float).reshape(6), axis=1)
                w = w * np.where(np.isfinite(d), 1.0 / (1.0 + (np.nan_to_num(d) / joint_scale_rad) ** 2), 1.0)
            out[c] = w
        return out

    def check_bump(self, model: object, camera_id: str, xyz: FloatArray, xy: FloatArray, t_s: float) -> bool:
        """Compare fresh samples with a camera's current model; on a large miss drop the older samples.

        Args:
            model: a `CsmSolver` (anything with `project_many(xyz, origin=...)`) built from older samples.
            camera_id: the camera the fresh samples are from.
            xyz: fresh samples' nominal positions (N, 3); xy their pixels (N, 2).
            t_s: when the fresh samples were taken (samples from t_s on are kept).

        Returns:
            True if the camera is judged moved (and its older samples were dropped).
        """
        pts = np.atleast_2d(np.asarray(xyz, dtype=float))
        pix = np.atleast_2d(np.asarray(xy, dtype=float))
        ok = np.all(np.isfinite(pix), axis=1)
        if not np.any(ok):
            return False
        pred = model.project_many(pts[ok], origin=pts[ok].mean(axis=0))[camera_id]  # type: ignore[attr-defined]
        miss = float(np.median(np.linalg.norm(pred - pix[ok], axis=1)))
        if miss > self.bump_residual_px:
            self.drop_before(t_s, camera_id)
            return True
        return False

    def to_dict(self) -> dict[str, object]:
        """Plain data for the state directory (the last CSM samples survive a restart)."""
        return {
            "half_life_s": self.half_life_s,
            "cameras": {
                c: {
                    "xyz": self._xyz[c].tolist(),
                    "xy": self._xy[c].tolist(),
                    "t_s": self._t[c].tolist(),
                    "q": [[float(v) if math.isfinite(v) else None for v in row] for row in self._q[c]],
                }
                for c in self.cameras
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, object], **kwargs: float) -> SampleStore:
        """A store from `to_dict` output.

        Raises:
            ValueError: malformed data.
        """
        store = cls(**kwargs)  # type: ignore[arg-type]
        cams = data.get("cameras", {})
        if not isinstance(cams, Mapping):
            raise ValueError("'cameras' must be a mapping")
        for cam, d in cams.items():
            try:
                xyz = np.asarray(d["xyz"], dtype=float).reshape(-1, 3)
                xy = np.asarray(d["xy"], dtype=float).reshape(-1, 2)
                t = np.asarray(d["t_s"], dtype=float).reshape(-1)
                qv = d.get("q")
                q = (
                    np.full((len(t), 6), np.nan)
                    if qv is None
                    else np.array([[np.nan if v is None else v for v in row] for row in qv], dtype=float).reshape(-1, 6)
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"camera {cam!r}: malformed samples ({exc})") from None
            if not len(xyz) == len(xy) == len(t) == len(q):
                raise ValueError(f"camera {cam!r}: xyz, xy, t_s and q differ in length")
            store._xyz[str(cam)], store._xy[str(cam)], store._t[str(cam)] = xyz, xy, t
            store._q[str(cam)] = q
        return store
