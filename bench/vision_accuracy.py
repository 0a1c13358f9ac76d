"""Vision accuracy on the twin: spots, corner, gap, insertion target, compute time per group. Prints JSON.

For every seed and scenario (default, hard) and every group from the top down: the scan plan from a rough
corner (truth plus a ToF-like error), the twin renders every camera for the laser-off frame and each shot's
laser-on frame, spots are detected, matched among the cameras and located, the corner is fitted and the gap
located and verified; then the top group is lifted. Errors are against the twin's ground truth.

3D location (`--locate`):
- `csm` (default): `cellctl.csm.CsmSolver` from tool-cue samples taken near the rough gap (`plan_samples`;
  cue xyz = nominal FK, pixels = the twin's true projection of the true cue positions + 0.1 px noise). Spots,
  corner and gap are then in the nominal world frame; the insertion target error is end to end: the juncture
  commanded to the located gap centre with the nominal IK, error = |TRUE FK(q) @ juncture - true gap centre|.
  Corner error compares nominal-frame corner with the true corner (includes the frames' mm-level difference).
- `true`: the twin's TRUE cameras (per-frame jitter included) behind the same locate/project API: the vision
  error alone, without the CSM model.
Compute time per group = spot detection (all frames) + shake registration + matching/location + corner and gap
fits (wall time; the machine is shared, read medians). Rendering, sampling and truth bookkeeping are not counted.
Scan time: `shots_per_group` (each shot is a pan/tilt move and a capture; rescans included).

Camera shake (CSM mode; `--no-shake` turns it off): every frame has its own small camera rotation (the twin's
`cameras.jitter_deg`). The CSM models describe the cameras' mean pose (fitted to cue samples from many frames,
each sample pose's cue pixels averaged over `--cue-frames` frames), so each shot's spots are moved into that pose
(`cellctl.vision.shake`: the frame's image shift against the dark frame, the dark frame's against the mean of
the `--dark-frames` dark frames and the pass's laser-on frames, as the daemon; `--scan-mean dark`: of the dark
frames alone). `--registered-detect`: the detector differences the frames with that same registration instead of
its own one-step estimate (`shake.detect_spots_registered`).

Error budget per found group (`decomp_mm`, nominal frame, components along the true gap frame s (along the
face), h (up), d (into the stack)): `total_shd` the located gap centre minus the nominal-frame truth (the point
that commands the juncture onto the true centre), `corner_shd` the same for the corner, `gap_in_corner_shd`
their difference; `spot3d_bias_shd_mm` / `spot3d_rms_shd_mm`: the located spots against their true hit points
(median, rms: the CSM location and shake part). Honesty of the claim: `needed_uncertainty_mm` is the uncertainty
that would make the claimed clearance equal the true one; `claimed_over_true_clearance_max_mm` must stay <= 0.

Usage: .venv/bin/python bench/vision_accuracy.py [--seeds 3] [--groups 8] [--scenarios default,hard] [--locate csm]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from gap_offline import FINGER_MOVES, finger_moves

from cellctl.csm.kinematics import forward, within_limits
from cellctl.csm.positioning import joints_for_juncture
from cellctl.csm.sampling import cue_positions_nominal, plan_samples
from cellctl.csm.solver import CsmSolver
from cellctl.faults import CellFault
from cellctl.settings import CsmSettings, RobotSettings, VisionSettings
from cellctl.twin.render import rig_for
from cellctl.twin.scenario import load_scenario, parse_scenario
from cellctl.twin.world import GroupTruth, World
from cellctl.vision.laser import detect_spots
from cellctl.vision.matching import linearise, match_spots, region_roi
from cellctl.vision.scan import PtuMount, ScanPlan, beam_origin, grid_beams, plan_scan, rescan_plan, slot_shots
from cellctl.vision.shake import detect_spots_registered, frame_shift, mean_pose_shift, to_mean_pose, to_pass_mean_pose
from cellctl.vision.stack import Recipe, frame_uncertainty, locate_gap, refit_or_keep
from states.laser_scan import MATCH_RADIUS_M
from states.sample import work_seed

HARD = {
    "stack": {
        "yaw_deg": 8.0,
        "offset_m": [0.04, -0.03],
        "lean_m": 0.005,
        "roughness_m": 0.003,
        "edge_round_m": 0.015,
        "crunch": 0.4,
    },
    "cameras": {"jitter_deg": 0.05, "noise_sigma": 4.0},
    "lighting": {"flicker": 0.25, "texture": "printed", "ambient": 0.75},
    "laser": {"power": 0.5},
}


DUMP_DIR: Path | None = None  # --dump
REGISTERED_DETECT = False  # --registered-detect
DAEMON_SAMPLING = False  # --daemon-sampling
PRINCIPAL_SIGMA_PX: float | None = CsmSettings().principal_sigma_px  # --principal-sigma
SCAN_MEAN = "all"  # --scan-mean


class TrueCameras:
    """`locate`/`project` with the twin's true cameras for one shot's frames (seq per camera)."""

    def __init__(self, world: World, seqs: dict[str, int]) -> None:
        self.rig = rig_for(world)
        self.seqs = seqs

    def project(self, xyz: np.ndarray) -> dict[str, np.ndarray]:
        return {c: self.rig.project_true(c, np.asarray(xyz)[None], s)[0] for c, s in self.seqs.items()}

    def project_many(self, xyz: np.ndarray, *, origin: np.ndarray | None = None) -> dict[str, np.ndarray]:
        return {c: self.rig.project_true(c, np.atleast_2d(xyz), s) for c, s in self.seqs.items()}

    def locate(self, targets_px: dict[str, np.ndarray]) -> np.ndarray:
        cams = [c for c, v in targets_px.items() if np.all(np.isfinite(v))]

        def res(X: np.ndarray) -> np.ndarray:
            return np.concatenate([self.rig.project_true(c, X[None], self.seqs[c])[0] - targets_px[c] for c in cams])

        x0 = np.array([0.7, -0.1, 0.2])
        return least_squares(res, x0, method="lm").x

    def locate_many(self, targets_px: dict[str, np.ndarray], *, origin: np.ndarray | None = None) -> np.ndarray:
        """Vectorised Gauss-Newton on the true projections (numerical Jacobian), all targets at once."""
        cams = list(targets_px)
        M = next(iter(targets_px.values())).shape[0]
        seen = np.stack([np.all(np.isfinite(targets_px[c]), axis=1) for c in cams], axis=1)  # (M, C)
        X = np.repeat((np.zeros(3) if origin is None else np.asarray(origin, float))[None], M, axis=0)
        eps = 1e-6
        for _ in range(8):
            J = np.zeros((M, 2 * len(cams), 3))
            r = np.zeros((M, 2 * len(cams)))
            for k, c in enumerate(cams):
                p0 = self.rig.project_true(c, X, self.seqs[c])
                rk = np.where(seen[:, k : k + 1], p0 - np.nan_to_num(targets_px[c]), 0.0)
                r[:, 2 * k : 2 * k + 2] = rk
                for a in range(3):
                    Xa = X.copy()
                    Xa[:, a] += eps
                    pa = self.rig.project_true(c, Xa, self.seqs[c])
                    J[:, 2 * k : 2 * k + 2, a] = np.where(seen[:, k : k + 1], (pa - p0) / eps, 0.0)
            JtJ = np.einsum("mij,mik->mjk", J, J) + 1e-9 * np.eye(3)
            Jtr = np.einsum("mij,mi->mj", J, r)
            dX = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
            X = X - dX
            if np.nanmax(np.abs(dX)) < 1e-8:
                break
        X[seen.sum(axis=1) < 2] = np.nan
        return X


def reach_true(world: World, x_nom: np.ndarray, approach: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """Where the juncture truly goes when commanded (nominal IK) to a nominal-frame point."""
    q = joints_for_juncture(world.nominal_dh, x_nom, approach, q_seed)
    T = forward(world.true_dh, q)
    return np.asarray(T[:3, :3] @ world.tool_juncture_flange + T[:3, 3])


def nominal_of(world: World, p_true: np.ndarray, approach: np.ndarray, q_seed: np.ndarray | None) -> np.ndarray:
    """The nominal-frame point that commands the juncture onto a true point (what a perfect CSM would report)."""
    p = np.asarray(p_true, float)
    if q_seed is None:  # locate=true: the vision works in the true frame
        return p.copy()
    x = p.copy()
    for _ in range(3):
        x = x - (reach_true(world, x, approach, q_seed) - p)
    return x


def true_gap_frame(gt: GroupTruth) -> np.ndarray:
    """Rows (s along the front face away from the side, h up, d into the stack) of the true group."""
    d = np.array(gt.insertion_dir, dtype=float)
    h = np.array([0.0, 0.0, 1.0])
    s = np.cross(h, d)
    if float(s @ -np.array(gt.normals[1], dtype=float)) < 0:
        s = -s
    return np.array([s, h, d])


def spot_errors(
    located: list[np.ndarray], hits: list[np.ndarray], shift: np.ndarray, gate_m: float = 0.006
) -> np.ndarray:
    """Error vectors (M, 3) of located spots against the nearest true hit of their shot (moved by `shift` into
    the nominal frame); spots farther than the gate from every hit (wrong matches) are left out."""
    T = matched_truth(located, hits, shift, gate_m)
    if not len(T):
        return np.zeros((0, 3))
    ok = np.all(np.isfinite(T), axis=1)
    return np.vstack(located)[ok] - T[ok]


def matched_truth(
    located: list[np.ndarray], hits: list[np.ndarray], shift: np.ndarray, gate_m: float = 0.006
) -> np.ndarray:
    """Per located spot (all shots, in order), the nearest true hit of its shot moved by `shift` into the nominal
    frame (as `spot_errors`), NaN where none is within the gate (a wrong match): saved with `--dump` so that the
    offline fits can see each spot's own error."""
    out = []
    for X, H in zip(located, hits, strict=True):
        T = np.full((len(X), 3), np.nan)
        H = H[np.all(np.isfinite(H), axis=1)] - shift
        if len(X) and len(H):
            dm = np.linalg.norm(X[:, None] - H[None], axis=2)
            k = dm.argmin(axis=1)
            ok = dm[np.arange(len(X)), k] < gate_m
            T[ok] = H[k[ok]]
        out.append(T)
    return np.vstack(out) if out else np.zeros((0, 3))


Q_HOME = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])


def csm_for_group(
    world: World,
    rng: np.random.Generator,
    hint: np.ndarray,
    approach: np.ndarray,
    seq: int,
    extra_hints: tuple[np.ndarray, ...] = (),
    cue_frames: int = 1,
    n_poses: int = 14,
    weight_scale_m: float = 0.10,
    daemon_sampling: bool = False,
) -> tuple[CsmSolver, np.ndarray, int]:
    """CSM from cue samples near the hint (and the extra hints, e.g. the corner): (solver, joint seed, next seq).

    `daemon_sampling`: one plan about the hint with the daemon's `[csm]` defaults instead (`states.sample`:
    `samples_per_target` poses, `sample_radius_m`, `sample_standoff_m`, `sample_tilt_deg`; the model weighted
    with `weight_radius_m`), the extra hints ignored: the bench then measures the daemon's sampling design.
    """
    rig = rig_for(world)
    cams = [f"cam{i}" for i in range(len(rig.models))]
    # One IK branch for every region and the insertion, as the daemon (`states.sample.branch_seed`): seeded from
    # Q_HOME the regions of one group fell in different branches since the elbow is limited to +-pi (seed 0,
    # group 8: the gap and one slot end with the shoulder at -3.8 rad, the corner and the other end with the base
    # turned 2.3 rad), and one model cannot fit the arm's kinematic error of both (cam1 residual 1.6-2.2 px).
    q_seed = joints_for_juncture(world.nominal_dh, hint, approach, work_seed(RobotSettings().home_q_rad))
    poses = []
    if daemon_sampling:
        cs = CsmSettings()
        qs = joints_for_juncture(world.nominal_dh, hint - cs.sample_standoff_m * approach, approach, q_seed)
        poses += list(
            plan_samples(
                world.nominal_dh,
                hint,
                approach,
                qs,
                n_poses=cs.samples_per_target,
                min_poses=max(3, cs.samples_per_target // 2),
                standoff_m=cs.sample_standoff_m,
                spread_m=cs.sample_radius_m,
                tilt_rad=math.radians(cs.sample_tilt_deg),
                visible=lambda q: within_limits(world.nominal_dh, q),
                seed=int(rng.integers(0, 2**31 - 1)),
            ).poses
        )
        weight_scale_m = cs.weight_radius_m
    for h in () if daemon_sampling else (hint, *extra_hints):
        qs = joints_for_juncture(world.nominal_dh, h, approach, q_seed)
        poses += list(
            plan_samples(
                world.nominal_dh,
                h,
                approach,
                qs,
                n_poses=n_poses,
                # the joint-space mirror of a pose can leave the joint limits (as in states.sample)
                visible=lambda q: within_limits(world.nominal_dh, q),
                seed=int(rng.integers(0, 2**31 - 1)),
            ).poses
        )
    xyz: dict[str, list] = {c: [] for c in cams}
    xy: dict[str, list] = {c: [] for c in cams}
    tol = world.scenario.tool.cue_diameter_m / 2 + 0.002
    for q in poses:
        world.set_joints(q)
        state = world.snapshot()
        pts = world.cue_positions_true(q)
        nom = cue_positions_nominal(world.nominal_dh, q, world.cue_positions_flange)
        for c in cams:
            # Each cue's pixels averaged over `cue_frames` frames at the pose (each frame has its own shake and
            # 0.1 px detection noise): the shake, not the detector, dominates the CSM's residual.
            px = np.mean(
                [rig.project_true(c, pts, seq + k) + rng.normal(0, 0.1, (len(pts), 2)) for k in range(cue_frames)],
                axis=0,
            )
            ok = rig.visible(c, pts, seq, state, tol_m=tol) & np.all(np.isfinite(px), axis=1)
            xyz[c].append(nom[ok])
            xy[c].append(px[ok])
            seq += cue_frames
    world.set_joints(Q_HOME)
    samples = {c: (np.vstack(xyz[c]), np.vstack(xy[c])) for c in cams}
    return (
        CsmSolver(samples, target_hint=hint, weight_scale_m=weight_scale_m, principal_sigma_px=PRINCIPAL_SIGMA_PX),
        q_seed,
        seq,
    )


def scenario_recipe(world: World) -> Recipe:
    """The recipe the cell would have for the scenario's stack (its gap geometry, uncompressed)."""
    st = world.scenario.stack
    return Recipe(
        group_size_m=tuple(st.group_size_m),  # type: ignore[arg-type]
        gap_height_m=st.gap_height_m,
        gap_depth_m=st.gap_depth_m,
        gap_width_m=st.gap_width_m,
        gap_offset_m=st.gap_offset_m,
    )


def scenario_mount(world: World) -> PtuMount:
    """The pan/tilt unit where the scenario's cell has it."""
    return PtuMount(position_m=tuple(world.scenario.cell.ptu_mount_m))  # type: ignore[arg-type]


def run_group(
    world: World,
    rng: np.random.Generator,
    seq0: int,
    locate: str = "csm",
    use_roi: bool = True,
    max_rescans: int = 2,
    cue_frames: int = 1,
    dark_frames: int = 1,
    shake: bool = False,
    min_clearance_m: float = VisionSettings().min_clearance_m,
    n_poses: int = 14,
    weight_scale_m: float = 0.10,
    edge_fits: list[float] | None = None,
    finger_move: str = "daemon",
) -> tuple[dict, int]:
    """One group (the top one) end to end. `edge_fits`: the edge-radius fits of the pallet's groups before it (each
    group's latest attempt's), which each attempt gets as `edge_radius_fits_m`, and to which this group's latest is
    added at the end, as in the daemon (states/locate_gap.py). `finger_move`: which attempts may move the finger
    toward the better-bounded edge (`bench/gap_offline.py`'s `FINGER_MOVES`; `daemon`: as states/locate_gap.py,
    the `max_rescans` attempts being one round)."""
    edge_fits = [] if edge_fits is None else edge_fits
    own_fit: float | None = None
    rig = rig_for(world)
    cams = [f"cam{i}" for i in range(len(rig.models))]
    top = world.top_group
    assert top is not None
    gt = world.group_truth(top)
    st = world.scenario.stack
    recipe, mount = scenario_recipe(world), scenario_mount(world)
    rough = np.array(gt.corner_m) + rng.normal(0, 0.01, 3)
    yaw = math.radians(st.yaw_deg) + rng.normal(0, math.radians(0.5))
    plan = plan_scan(rough, yaw, recipe, mount, pitch_deg=world.scenario.laser.pitch_deg)
    seq = seq0
    approach = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    rough_gap = (
        rough
        + (recipe.gap_offset_m + recipe.gap_width_m / 2) * np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        + np.array([0.0, 0.0, -recipe.group_size_m[2] + recipe.gap_height_m / 2])
    )
    csm = q_seed = None
    if locate == "csm":
        # Samples where the spots will be: the corner and both ends of the slot as well as its centre (the
        # CSM model is local: it weights samples near each region's origin).
        e_s = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        corner_region = rough + 0.05 * e_s - np.array([0.0, 0.0, 0.04])
        ends = tuple(rough_gap + k * 0.11 * e_s for k in (-1, 1))
        try:
            csm, q_seed, seq = csm_for_group(
                world,
                rng,
                rough_gap,
                approach,
                seq,
                (corner_region, *ends),
                cue_frames=cue_frames,
                n_poses=n_poses,
                weight_scale_m=weight_scale_m,
                daemon_sampling=DAEMON_SAMPLING,
            )
        except CellFault as e:  # the CSM model itself failed (e.g. residual above its limit): no vision
            return fault_row(top, e), seq + 1000
    if csm is not None:
        out_csm_res = max(csm.residuals_px.values())
        csm_sigma = csm.location_sigma_m(rough_gap)
    world.set_digital_outputs(0)
    off = {}
    darks: dict[str, list[np.ndarray]] = {}
    for c in cams:
        darks[c] = []
        for _ in range(max(1, dark_frames)):
            darks[c].append(rig.render(c, 0.0, seq)[0])
            seq += 1
        off[c] = darks[c][0]
    # Shake correction (CSM mode only: the true cameras already move with each frame): every spot is moved
    # into the cameras' mean pose, by its frame's shift against the dark frame and the dark frame's shake about
    # the mean of the dark frames, measured over the region around the corner and the slot.
    ref_to_mean: dict[str, tuple[float, float]] = {}
    scan_views = None
    t_shake = 0.0
    if shake and csm is not None:
        t0 = time.perf_counter()
        scan_views = linearise(csm, cams, 0.5 * (rough + rough_gap), 0.2)
        for c in cams:
            roi_c = region_roi(scan_views, c, 0.2, (rig.width, rig.height))
            ref_to_mean[c] = mean_pose_shift(darks[c], roi=roi_c) if roi_c is not None else (0.0, 0.0)
        t_shake += time.perf_counter() - t0
    spot_err: list[float] = []
    n_true = n_found = n_false = 0
    t_detect = t_match = 0.0
    pts: list[np.ndarray] = []
    origins: list[np.ndarray] = []
    true_hits: list[np.ndarray] = []  # per shot: the beams' true hit points (for the 3D spot error)
    lin_cache: dict = {}
    lin_rms: list[float] = []
    gate_px = 3.0 if csm is not None else 2.0
    # The beams are known in the PTU's (world) frame, the CSM spots in the robot's nominal frame: they differ
    # by the arm's kinematic error field (a few mm), so the beam gate is wider with CSM.
    beam_tol_m = 0.006

    def shoot(cur: ScanPlan) -> None:
        nonlocal seq, t_detect, t_match, n_true, n_found, n_false
        # Acquire the pass (frames, spots and each frame's shift against the dark frame), then move the spots
        # into the mean pose and locate them: with `--scan-mean all` that pose is the mean over the dark frames
        # AND the pass's laser-on frames, whose shifts are measured anyway.
        acquired = []
        for shot in cur.shots:
            world.set_ptu(shot.pan_rad, shot.tilt_rad)
            world.set_digital_outputs(1 << 1)
            raw: dict[str, np.ndarray] = {}
            shifts: dict[str, tuple[float, float]] = {}
            seqs = {c: seq + k for k, c in enumerate(cams)}
            solver = csm if csm is not None else TrueCameras(world, seqs)
            # Where to look: the models about the shot's aim point (one CSM fit per aim point, shared by its shots).
            t0 = time.perf_counter()
            if shot.aim_m not in lin_cache:
                lin_cache[shot.aim_m] = linearise(solver, cams, np.array(shot.aim_m), 0.15)
                if csm is not None:
                    lin_rms.append(max(lin_cache[shot.aim_m].rms_px.values()))
            views = lin_cache[shot.aim_m]
            t_match += time.perf_counter() - t0
            for c in cams:
                on = rig.render(c, 0.0, seq)[0]
                _, px, vis = rig.laser_spot_truth(c, seq)
                seqs[c] = seq
                seq += 1
                t0 = time.perf_counter()
                roi = region_roi(views, c, 0.14, (rig.width, rig.height)) if use_roi else None
                if c in ref_to_mean and roi is not None and REGISTERED_DETECT:
                    # One registration differences the frames and moves the spots into the mean pose.
                    found_c, reg = detect_spots_registered(on, off[c], roi=roi, to_mean=(0.0, 0.0))
                    # This frame's pixels again for the score below (to_mean_pose added the shift).
                    xy = found_c if reg is None else found_c - np.array(reg.shift_px)
                    if reg is not None:
                        shifts[c] = reg.shift_px
                else:
                    # As the daemon: the detector's own registration, then the frame's shift for the spots.
                    xy = detect_spots(on, off[c], roi=roi) if roi is not None or not use_roi else np.zeros((0, 2))
                    if c in ref_to_mean and len(xy) and roi is not None:
                        shifts[c] = frame_shift(on, off[c], roi=roi)
                raw[c] = xy
                t_detect += time.perf_counter() - t0
                tru = px[vis & np.isfinite(px).all(axis=1)]
                if roi is not None:  # recall within the region the detector was asked to search
                    tru = tru[
                        (tru[:, 0] >= roi[0] + 4)
                        & (tru[:, 0] < roi[2] - 4)
                        & (tru[:, 1] >= roi[1] + 4)
                        & (tru[:, 1] < roi[3] - 4)
                    ]
                tru = tru[
                    (tru[:, 0] > 4) & (tru[:, 0] < rig.width - 5) & (tru[:, 1] > 4) & (tru[:, 1] < rig.height - 5)
                ]
                n_true += len(tru)
                if len(xy) and len(tru):
                    dm = np.linalg.norm(xy[:, None] - tru[None], axis=2)
                    near = dm.min(axis=1)
                    spot_err.extend(near[near < 2.0].tolist())
                    n_found += int((dm.min(axis=0) < 2.0).sum())
                    n_false += int((near >= 2.0).sum())
                else:
                    n_false += len(xy)
            hits = rig.laser_spot_truth(cams[0], seq - 1)[0]
            acquired.append((shot, raw, shifts, solver, views, hits))
        world.set_digital_outputs(0)
        raws, shifts_all = [a[1] for a in acquired], [a[2] for a in acquired]
        if SCAN_MEAN == "all":  # the dark frames' and the pass's laser-on frames' mean, as the daemon
            moved, _ = to_pass_mean_pose(raws, shifts_all, ref_to_mean, max(1, dark_frames))
        else:
            moved = [
                {
                    c: to_mean_pose(xy, sh[c], ref_to_mean[c]) if c in sh and c in ref_to_mean else xy
                    for c, xy in r.items()
                }
                for r, sh in zip(raws, shifts_all, strict=True)
            ]
        for (shot, _raw, _shifts, solver, views, hits), found in zip(acquired, moved, strict=True):
            t0 = time.perf_counter()
            beams = grid_beams(
                shot.pan_rad, shot.tilt_rad, mount, tuple(world.scenario.laser.grid), world.scenario.laser.pitch_deg
            )
            loc = match_spots(
                found,
                solver,
                region_centre_m=np.array(shot.aim_m),
                region_radius_m=MATCH_RADIUS_M,  # the daemon's (`states.laser_scan.match_shot`)
                beams=beams,
                views=views,
                gate_px=gate_px,
                beam_tol_m=beam_tol_m,
                # True cameras move with each frame (jitter): locate with the frame's own cameras, not the cached map.
                linear_tol_px=0.05 if csm is not None else -1.0,
            )
            t_match += time.perf_counter() - t0
            pts.append(loc.xyz)
            true_hits.append(hits)
            origins.append(np.repeat(beam_origin(shot.pan_rad, shot.tilt_rad, mount)[None], len(loc), axis=0))

    out: dict = {"group": top}
    if csm is not None:
        out["csm_residual_px"] = float(out_csm_res)
        out["csm_sigma_mm"] = (csm_sigma * 1e3).round(3).tolist()
        out["dark_shake_px"] = {c: [round(v, 3) for v in ref_to_mean.get(c, (0.0, 0.0))] for c in cams}
    # the nominal-frame point that commands the juncture onto the true gap centre, and the kinematic error field
    # there (nominal -> true): what the located spots are compared with
    g_nom = nominal_of(world, np.array(gt.gap_centre_m), np.array(gt.insertion_dir), q_seed)
    e_pos = np.array(gt.gap_centre_m) - g_nom
    cur = full = plan
    corner_prev = None  # the corner of an earlier attempt of this group: rescans then shoot the slot only
    t_fit = 0.0
    for attempt in range(1 + max_rescans):
        slot_only = cur is not full
        shoot(cur)
        out["shots"] = out.get("shots", 0) + len(cur)
        out["rescans"] = attempt
        P = np.concatenate(pts)
        O = np.concatenate(origins)
        out.update(
            {
                "spots_located": len(P),
                "spot_err_px": spot_err,
                "spot_recall": n_found / max(1, n_true),
                "spot_false": n_false,
                "linearisation_rms_px": max(lin_rms) if lin_rms else None,
            }
        )
        if DUMP_DIR is not None:  # the located spots of each attempt, to re-run the fits offline
            meta = world.scenario.scenario
            DUMP_DIR.mkdir(parents=True, exist_ok=True)
            np.savez(
                DUMP_DIR / f"{meta.name}-s{meta.seed}-g{top}-a{attempt}-{seq0}.npz",
                points=P,
                origins=O,
                rough=rough,
                yaw=yaw,
                frame_sigma_m=0.0 if csm is None else float(csm_sigma[2]),
                gap_centre=np.array(gt.gap_centre_m),
                gap_height=gt.gap_height_m,
                corner_true=np.array(gt.corner_m),
                recipe=np.array([*recipe.group_size_m, recipe.gap_height_m, recipe.gap_depth_m]),
                recipe_lateral=np.array([recipe.gap_width_m, recipe.gap_offset_m]),
                finger=world.scenario.tool.finger_thickness_m,
                finger_width=world.scenario.tool.finger_width_m,
                gap_centre_nominal=g_nom,
                true_points=matched_truth(pts, true_hits, e_pos),  # each spot's true hit, nominal frame (NaN: none)
                edge_round_m=world.scenario.stack.edge_round_m,  # the twin's (nominal) edge radius
                slot_only=slot_only,  # this attempt's new shots were the slot's only (the corner was found before)
            )
        t0 = time.perf_counter()
        gap_checks: dict = {}
        try:
            # as the daemon (states/fit_corner.py): after a slot-only rescan the corner found before may stand
            corner, _ = refit_or_keep(
                P,
                corner_prev if slot_only else None,
                weights_toward=rough,
                yaw_rad=yaw,
                max_depth_m=recipe.group_size_m[2] - 0.01,
            )
            corner_prev = corner
            if csm is not None:
                q_c = joints_for_juncture(world.nominal_dh, corner.point, -corner.normals[0], q_seed)
                T_c = forward(world.true_dh, q_c)
                corner_true_reach = T_c[:3, :3] @ world.tool_juncture_flange + T_c[:3, 3]
            else:
                corner_true_reach = corner.point
            out["corner_err_mm"] = float(np.linalg.norm(corner_true_reach - np.array(gt.corner_m)) * 1e3)
            gap = locate_gap(
                P,
                corner,
                recipe,
                beam_origins=O,
                finger_thickness_m=world.scenario.tool.finger_thickness_m,
                finger_width_m=world.scenario.tool.finger_width_m,
                min_clearance_m=min_clearance_m,
                frame_uncertainty_m=0.0 if csm is None else frame_uncertainty(float(csm_sigma[2])),
                location_sigma_m=0.0 if csm is None else float(csm_sigma[2]),
                edge_radius_fits_m=list(edge_fits),
                offset_finger=finger_moves(finger_move, attempt, max_rescans),
            )
            gap_checks = gap.checks
            if csm is not None:
                # End to end: command the juncture to the located (nominal-frame) centre, see where it truly goes.
                q_cmd = joints_for_juncture(world.nominal_dh, gap.centre, gap.insertion_dir, q_seed)
                T = forward(world.true_dh, q_cmd)
                target = T[:3, :3] @ world.tool_juncture_flange + T[:3, 3]
            else:
                target = gap.centre
            err = target - np.array(gt.gap_centre_m)
            # Where the error comes from, in the true gap frame (s along the face, h up, d in), nominal frame:
            # the corner, the gap relative to the corner, and the located spots' own bias near the gap (the
            # CSM location error plus the frames' jitter; it moves corner and gap alike).
            Rg = true_gap_frame(gt)
            c_nom = nominal_of(world, np.array(gt.corner_m), np.array(gt.insertion_dir), q_seed)
            v_c = corner.point - c_nom
            v_t = gap.centre - g_nom
            out["decomp_mm"] = {
                "total_shd": (Rg @ v_t * 1e3).round(3).tolist(),
                "corner_shd": (Rg @ v_c * 1e3).round(3).tolist(),
                "gap_in_corner_shd": (Rg @ (v_t - v_c) * 1e3).round(3).tolist(),
            }
            ev = spot_errors(pts, true_hits, e_pos)
            if len(ev):
                out["spot3d_err_mm"] = float(np.median(np.linalg.norm(ev, axis=1)) * 1e3)
                out["spot3d_bias_shd_mm"] = (Rg @ np.median(ev, axis=0) * 1e3).round(3).tolist()
                out["spot3d_rms_shd_mm"] = (np.sqrt(np.mean((ev @ Rg.T) ** 2, axis=0)) * 1e3).round(3).tolist()
            out["found"] = True
            out.pop("fault", None)
            out["target_err_mm"] = float(np.linalg.norm(err) * 1e3)
            out["target_err_vertical_mm"] = float(err[2] * 1e3)
            out["height_err_mm"] = float((gap.height_m - gt.gap_height_m) * 1e3)
            # The slot's bottom and top against the truth, relative to the fitted corner's top plane.
            G = recipe.group_size_m[2]
            out["bottom_err_mm"] = float((gap.bottom_h_m + G) * 1e3)
            out["top_err_mm"] = float((gap.top_h_m + G - gt.gap_height_m) * 1e3)
            out["uncertainty_mm"] = float(gap.uncertainty_m * 1e3)
            out["gap_checks"] = {k: round(float(v), 5) for k, v in gap.checks.items()}
            # True clearance of a finger centred on our target: the truth slot's top/bottom minus the blade.
            t_f = world.scenario.tool.finger_thickness_m
            z_true_bot = gt.gap_centre_m[2] - gt.gap_height_m / 2
            z_true_top = gt.gap_centre_m[2] + gt.gap_height_m / 2
            out["true_clearance_mm"] = float(
                min(z_true_top - (target[2] + t_f / 2), (target[2] - t_f / 2) - z_true_bot) * 1e3
            )
            out["claimed_clearance_mm"] = float(gap.clearance_m * 1e3)
            out["needed_uncertainty_mm"] = (
                out["uncertainty_mm"] + out["claimed_clearance_mm"] - out["true_clearance_mm"]
            )
        except CellFault as e:
            out["found"] = False
            out["fault"] = f"{type(e).__name__}: {e.message[:160]}"
            gap_checks = e.context.get("gap", e.context).get("checks") or gap_checks
        t_fit += time.perf_counter() - t0
        if "edge_radius_fit_m" in gap_checks:
            own_fit = float(gap_checks["edge_radius_fit_m"])
        if out["found"]:  # (GapTooSmall too is a rescan in the daemon: more spots narrow the uncertainty)
            break
        # As the daemon's rescans (states.laser_scan.scan_plan): the whole plan shifted, and once the corner is
        # found only its shots across the slot.
        full = rescan_plan(full, world.scenario.laser.pitch_deg)
        cur = full if corner_prev is None else slot_shots(full)
    if own_fit is not None:
        edge_fits.append(own_fit)
    out["compute_ms"] = (t_detect + t_match + t_fit + t_shake) * 1e3
    out["detect_ms"] = t_detect * 1e3
    out["match_ms"] = t_match * 1e3
    out["fit_ms"] = t_fit * 1e3
    return out, seq


def pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def fault_row(group: int | None, exc: CellFault) -> dict:
    """The row of a group the vision could not be run on (a CSM model that cannot be fitted): not found."""
    return {
        "group": group,
        "found": False,
        "fault": f"{type(exc).__name__}: {exc.message[:160]}",
        "shots": 0,
        "spot_err_px": [],
        "spot_recall": float("nan"),
        "spot_false": 0,
        **{f"{k}_ms": float("nan") for k in ("compute", "detect", "match", "fit")},
    }


def summarise(rows: list[dict]) -> dict:
    found = [r for r in rows if r.get("found")]
    te = [r["target_err_mm"] for r in found]
    he = [abs(r["height_err_mm"]) for r in found]
    se = [e for r in rows for e in r["spot_err_px"]]
    ce = [r["corner_err_mm"] for r in rows if "corner_err_mm" in r]
    return {
        "groups": len(rows),
        "found_verified_fraction": len(found) / max(1, len(rows)),
        "spot_err_px": {"median": pct(se, 50), "p95": pct(se, 95), "n": len(se)},
        "spot_recall": float(np.nanmean([r["spot_recall"] for r in rows])),
        "spot_false_per_group": float(np.mean([r["spot_false"] for r in rows])),
        "corner_err_mm": {"median": pct(ce, 50), "p95": pct(ce, 95)},
        "target_err_mm": {"median": pct(te, 50), "p95": pct(te, 95), "max": max(te) if te else None},
        "gap_height_err_mm": {"median": pct(he, 50), "p95": pct(he, 95), "max": max(he) if he else None},
        "min_true_clearance_mm": min((r["true_clearance_mm"] for r in found), default=None),
        "unsafe_found": sum(1 for r in found if r["true_clearance_mm"] < 0),
        "compute_ms": {
            k: pct([r[f"{k}_ms"] for r in rows if math.isfinite(r[f"{k}_ms"])], 50)
            for k in ("compute", "detect", "match", "fit")
        },
        "compute_ms_per_shot_median": pct(
            [r["compute_ms"] / r["shots"] for r in rows if r["shots"] and math.isfinite(r["compute_ms"])], 50
        ),
        "rescans_mean": float(np.mean([r.get("rescans", 0) for r in rows])),
        "claimed_over_true_clearance_max_mm": max(
            (r["claimed_clearance_mm"] - r["true_clearance_mm"] for r in found), default=None
        ),
        "shots_per_group": float(np.mean([r["shots"] for r in rows])),
        # Claimed uncertainty against the one that would have been exact (>= 1: a true bound; ~1: not padded).
        "uncertainty_over_needed": {
            "min": min((r["uncertainty_mm"] / max(r["needed_uncertainty_mm"], 0.1) for r in found), default=None),
            "median": pct([r["uncertainty_mm"] / max(r["needed_uncertainty_mm"], 0.1) for r in found], 50),
        },
        "uncertainty_mm_median": pct([r["uncertainty_mm"] for r in found], 50),
        "needed_uncertainty_mm": {
            "median": pct([r["needed_uncertainty_mm"] for r in found], 50),
            "max": max((r["needed_uncertainty_mm"] for r in found), default=None),
        },
        # Error budget of the insertion target (found groups; nominal frame, true gap frame s/h/d): median |.|
        # per component of the corner, the gap relative to the corner, and the located spots' bias.
        "decomp_median_abs_mm": {
            part: (
                np.median(np.abs([r["decomp_mm"][part] for r in found]), axis=0).round(3).tolist() if found else None
            )
            for part in ("total_shd", "corner_shd", "gap_in_corner_shd")
        }
        | {
            "spot3d_bias_shd": (
                np.median(np.abs([r["spot3d_bias_shd_mm"] for r in found if "spot3d_bias_shd_mm" in r]), axis=0)
                .round(3)
                .tolist()
                if any("spot3d_bias_shd_mm" in r for r in found)
                else None
            )
        },
        "spot3d_err_mm_median": pct([r["spot3d_err_mm"] for r in rows if "spot3d_err_mm" in r], 50),
        "faults": sorted({r["fault"].split(":")[0] for r in rows if "fault" in r}),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--groups", type=int, default=8)
    ap.add_argument("--scenarios", default="default,hard")
    ap.add_argument("--locate", choices=("csm", "true"), default="csm")
    ap.add_argument("--max-groups", type=int, default=0, help="measure at most this many groups per seed (0: all)")
    ap.add_argument("--rescans", type=int, default=2, help="rescans (shifted PTU, spots accumulated) per group")
    ap.add_argument("--no-roi", action="store_true", help="detect spots on whole frames (default: the shot's ROI)")
    ap.add_argument("--cue-frames", type=int, default=4, help="frames averaged per CSM sample pose")
    ap.add_argument("--dark-frames", type=int, default=6, help="laser-off frames per scan (mean camera pose)")
    ap.add_argument("--no-shake", action="store_true", help="no shake correction of the spots (CSM mode)")
    ap.add_argument("--poses", type=int, default=14, help="CSM sample poses per sampling region")
    ap.add_argument("--weight-scale", type=float, default=0.10, help="CSM sample weighting scale about the target, m")
    ap.add_argument(
        "--scenario-file",
        type=Path,
        default=None,
        help="a scenario TOML (e.g. bench/pallet.py's) instead of --scenarios; --seeds then varies the bench's RNG",
    )
    ap.add_argument("--skip-groups", type=int, default=0, help="lift this many top groups before measuring")
    ap.add_argument("--dump", type=Path, default=None, help="save each attempt's located spots here (npz)")
    ap.add_argument(
        "--registered-detect",
        action="store_true",
        help="one registration per frame differences it for the detector and moves its spots "
        "(shake.detect_spots_registered) instead of the detector's own and frame_shift",
    )
    ap.add_argument(
        "--daemon-sampling",
        action="store_true",
        help="sample the CSM as the daemon does (one plan about the rough gap, the [csm] defaults) instead of "
        "four regions (gap, corner, both slot ends)",
    )
    ap.add_argument(
        "--principal-sigma",
        type=float,
        default=CsmSettings().principal_sigma_px,
        help="the CSM fit's principal point prior, px (default: the daemon's csm.principal_sigma_px; 0: fixed at "
        "the image centre)",
    )
    ap.add_argument(
        "--scan-mean",
        choices=("dark", "all"),
        default="all",
        help="the pose the spots are moved into: the mean of the dark and all laser-on frames of the pass (the "
        "daemon's, `shake.pass_mean_pose`) or of the dark frames alone (the daemon before session 9)",
    )
    ap.add_argument(
        "--finger-move",
        choices=FINGER_MOVES,
        default="daemon",
        help="which attempts may move the finger toward the better-bounded edge: as the daemon (from the round's "
        "second gap rescan on; before session 13 this bench moved it on every attempt), every one, none",
    )
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--rows", action="store_true", help="add every group's row to the JSON (bench/pallet_vision.py)")
    args = ap.parse_args()
    global DUMP_DIR, REGISTERED_DETECT, DAEMON_SAMPLING, PRINCIPAL_SIGMA_PX, SCAN_MEAN
    SCAN_MEAN = args.scan_mean
    DAEMON_SAMPLING = args.daemon_sampling
    PRINCIPAL_SIGMA_PX = args.principal_sigma or None
    DUMP_DIR = args.dump
    REGISTERED_DETECT = args.registered_detect
    result: dict = {"bench": "vision_accuracy", "args": vars(args), "scenarios": {}}
    names = [str(args.scenario_file)] if args.scenario_file else args.scenarios.split(",")
    for name in names:
        rows: list[dict] = []
        for seed in range(args.seeds):
            if args.scenario_file:
                world = World(load_scenario(args.scenario_file))
            else:
                data: dict = {"scenario": {"name": name, "seed": seed, "groups": args.groups}}
                if name == "hard":
                    data.update(HARD)
                world = World(parse_scenario(data, f"<{name}>"))
            for _ in range(args.skip_groups):
                world.remove_top_group()
            rng = np.random.default_rng(seed + 1000)
            seq = 0
            done = 0
            edge_fits: list[float] = []  # the pallet's (states/locate_gap.py keeps them per recipe)
            while world.top_group is not None and (args.max_groups <= 0 or done < args.max_groups):
                done += 1
                try:
                    r, seq = run_group(
                        world,
                        rng,
                        seq,
                        args.locate,
                        not args.no_roi,
                        args.rescans,
                        cue_frames=args.cue_frames,
                        dark_frames=args.dark_frames,
                        shake=not args.no_shake,
                        n_poses=args.poses,
                        weight_scale_m=args.weight_scale,
                        edge_fits=edge_fits,
                        finger_move=args.finger_move,
                    )
                except CellFault as exc:
                    # A model that cannot be fitted about an aim point (the daemon re-samples on it): the group
                    # counts as not found, and the bench goes on with the next one.
                    r = fault_row(world.top_group, exc)
                    seq += 100_000  # fresh frame numbers for the next group
                r["seed"] = seed
                r["true_gap_height_mm"] = world.group_truth(int(world.top_group)).gap_height_m * 1e3
                rows.append(r)
                if args.verbose:
                    print(json.dumps({k: v for k, v in r.items() if k != "spot_err_px"}), file=sys.stderr)
                r.pop("gap_checks", None)
                world.remove_top_group()
        result["scenarios"][name] = summarise(rows)
        if args.rows:
            result["scenarios"][name]["rows"] = [{k: v for k, v in r.items() if k != "spot_err_px"} for r in rows]
    print(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
