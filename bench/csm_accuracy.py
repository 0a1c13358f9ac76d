"""CSM vs calibrate-once baseline: true positioning error of the tool juncture, before and after a camera bump.

Protocol (issue 6), per random seed (one simulated cell each: the twin's `World` and `CameraRig`, i.e. its
perspective cameras with radial distortion, its true-vs-nominal kinematic errors and its bump model):
- cue xyz = nominal FK(q) @ cue offset; observed cue pixels = the twin's true projection of TRUE FK(q) @ cue
  offset + N(0, cue_noise_px); cues the twin says are occluded or off-image are not observed;
- baseline: a pinhole + k1 per camera fitted ONCE from samples spread over the corner region (before the bump);
- target = the gap centre (mouth) of a random group, observed through its true projection + the same noise;
- CSM samples near the target (`plan_samples`, hint = truth + 1 cm error) and locates the target;
- the juncture (blade tip) is commanded there with the nominal IK along the insertion direction;
- error = |TRUE FK(q_cmd) @ juncture - target|.
After a bump of `--bump-deg` of the twin's bump camera (bump_after_group=1), CSM re-samples (its sample store
detects the bump and drops the older samples), the baseline keeps its calibration.
Prints one JSON document. Timing: per-call wall time of CSM estimation (solver construction with the first fit)
and of `locate` (machine is shared: read medians).

Usage: .venv/bin/python bench/csm_accuracy.py [--seeds 20] [--targets 3] [--jitter-deg 0]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.csm.baseline import BaselineSolver
from cellctl.csm.kinematics import forward, inverse, rotvec_to_matrix
from cellctl.csm.positioning import flange_pose_for_juncture, joints_for_juncture
from cellctl.csm.sampling import SampleStore, cue_positions_nominal, plan_samples
from cellctl.csm.solver import CsmSolver
from cellctl.faults import CellFault, NoIkSolution
from cellctl.twin.render import CameraRig
from cellctl.twin.scenario import parse_scenario
from cellctl.twin.world import World

CAMERA_OVERRIDES: dict[str, object] = {}
ROBOT_OVERRIDES: dict[str, object] = {}
Q_HOME = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0])


class Cell:
    """One simulated cell: world, cameras, noise stream, and a frame counter."""

    def __init__(self, seed: int, bump_deg: float, jitter_deg: float, noise_px: float) -> None:
        rng = np.random.default_rng(seed)
        sc = parse_scenario(
            {
                "scenario": {"seed": seed, "name": f"bench-{seed}"},
                "stack": {
                    "yaw_deg": float(rng.uniform(-4, 4)),
                    "offset_m": [float(v) for v in rng.uniform(-0.03, 0.03, 2)],
                },
                "cameras": {"bump_deg": bump_deg, "bump_after_group": 1, "jitter_deg": jitter_deg, **CAMERA_OVERRIDES},
                "robot": dict(ROBOT_OVERRIDES),
            }
        )
        self.world = World(sc, clock=lambda: 0.0)
        self.rig = CameraRig(self.world)
        self.cams = [f"cam{i}" for i in range(len(self.rig.models))]
        self.rng = rng
        self.noise_px = noise_px
        self.seq = 0
        self.cues = self.world.cue_positions_flange
        self.juncture = self.world.tool_juncture_flange
        self.nominal = self.world.nominal_dh
        self.true = self.world.true_dh

    def observe_cues(self, q: np.ndarray, picked: int) -> dict[str, np.ndarray]:
        """Pixels (C, 2) of the tool cues per camera at q (true pose, bump state `picked`); NaN where not seen."""
        self.world.set_joints(q)
        state = self.world.snapshot()
        pts = self.world.cue_positions_true(q)
        tol = self.world.scenario.tool.cue_diameter_m / 2 + 0.002
        self.seq += 1
        out = {}
        for cam in self.cams:
            px = self.rig.project_true(cam, pts, self.seq, picked=picked)
            vis = self.rig.visible(cam, pts, self.seq, state, tol_m=tol)
            px = px + self.rng.normal(0.0, self.noise_px, px.shape)
            inside = (
                (px[:, 0] > 2) & (px[:, 1] > 2) & (px[:, 0] < self.rig.width - 3) & (px[:, 1] < self.rig.height - 3)
            )
            px[~(vis & inside)] = np.nan
            out[cam] = px
        return out

    def observe_point(self, xyz: np.ndarray, picked: int, frames: int = 1) -> dict[str, np.ndarray]:
        """The target's pixels per camera, averaged over `frames` frames (each with its own jitter and noise)."""
        out = {cam: np.zeros(2) for cam in self.cams}
        for _ in range(frames):
            self.seq += 1
            for cam in self.cams:
                px = self.rig.project_true(cam, xyz[None, :], self.seq, picked=picked)[0]
                out[cam] += (px + self.rng.normal(0.0, self.noise_px, 2)) / frames
        return out

    def error_mm(self, q_cmd: np.ndarray, target: np.ndarray) -> float:
        T = forward(self.true, q_cmd)
        return float(np.linalg.norm(T[:3, :3] @ self.juncture + T[:3, 3] - target) * 1e3)


def calibration_samples(cell: Cell, n_poses: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Baseline calibration: tool poses spread over the corner region, near the insertion posture."""
    gt = cell.world.group_truth(cell.world.n_groups)
    approach = np.array(gt.insertion_dir)
    corner = np.array(gt.corner_m)
    xyz: dict[str, list] = {c: [] for c in cell.cams}
    xy: dict[str, list] = {c: [] for c in cell.cams}
    got = 0
    q_seed = Q_HOME
    while got < n_poses:
        p = corner + np.array(
            [cell.rng.uniform(-0.35, -0.05), cell.rng.uniform(-0.05, 0.45), cell.rng.uniform(-0.9, 0.0)]
        )
        T = flange_pose_for_juncture(p, approach)
        R = rotvec_to_matrix(cell.rng.normal(0, math.radians(8), 3)) @ T[:3, :3]
        T[:3, :3] = R
        T[:3, 3] = p - R @ cell.juncture
        try:
            q = inverse(cell.nominal, T, q_seed)
        except NoIkSolution:
            continue
        px = cell.observe_cues(q, picked=0)
        cue_xyz = cue_positions_nominal(cell.nominal, q, cell.cues)
        for c in cell.cams:
            ok = np.all(np.isfinite(px[c]), axis=1)
            xyz[c].append(cue_xyz[ok])
            xy[c].append(px[c][ok])
        got += 1
    return {c: (np.vstack(xyz[c]), np.vstack(xy[c])) for c in cell.cams}


def sample_near(
    cell: Cell, target_hint: np.ndarray, approach: np.ndarray, picked: int, n_poses: int
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Run a sampling plan near the target: {camera: (cue xyz nominal, pixels, joint angles per sample)}."""
    plan = plan_samples(
        cell.nominal,
        target_hint,
        approach,
        Q_HOME_NEAR(cell, target_hint, approach),
        n_poses=n_poses,
        seed=int(cell.rng.integers(0, 2**31 - 1)),
    )
    batch: dict[str, tuple[list, list, list]] = {c: ([], [], []) for c in cell.cams}
    for q in plan.poses:
        px = cell.observe_cues(q, picked)
        cue_xyz = cue_positions_nominal(cell.nominal, q, cell.cues)
        for c in cell.cams:
            ok = np.all(np.isfinite(px[c]), axis=1)
            batch[c][0].append(cue_xyz[ok])
            batch[c][1].append(px[c][ok])
            batch[c][2].append(np.tile(q, (int(ok.sum()), 1)))
    return {c: (np.vstack(a), np.vstack(b), np.vstack(qs)) for c, (a, b, qs) in batch.items()}


def Q_HOME_NEAR(cell: Cell, target: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """A seed with the arm in the insertion posture's branch: IK of the target from the home posture."""
    return joints_for_juncture(cell.nominal, target, approach, Q_HOME)


def stats(v: list[float]) -> dict[str, float]:
    a = np.array([x for x in v if math.isfinite(x)])
    if len(a) == 0:
        return {"n": 0}
    return {
        "n": len(a),
        "median_mm": round(float(np.median(a)), 3),
        "p95_mm": round(float(np.percentile(a, 95)), 3),
        "max_mm": round(float(a.max()), 3),
    }


def run(args: argparse.Namespace) -> dict[str, object]:
    res: dict[str, list[float]] = {
        k: [] for k in ("csm_before", "baseline_before", "csm_after", "baseline_after", "csm_after_stale")
    }
    t_est: list[float] = []
    t_loc: list[float] = []
    faults: dict[str, int] = {}
    bump_detected = 0
    bump_checks = 0
    for seed in range(args.seeds):
        cell = Cell(seed, args.bump_deg, args.jitter_deg, args.noise_px)
        base = BaselineSolver(calibration_samples(cell, args.calib_poses))
        groups = cell.rng.choice(np.arange(1, cell.world.n_groups + 1), size=args.targets, replace=False)
        for g in groups:
            gt = cell.world.group_truth(int(g))
            target = np.array(gt.gap_centre_m)
            approach = np.array(gt.insertion_dir)
            hint = target + cell.rng.normal(0, 0.01, 3)
            store = SampleStore(half_life_s=900.0)
            for phase, picked in (("before", 0), ("after", 1)):
                t_s = 0.0 if phase == "before" else 60.0
                batch = sample_near(cell, hint, approach, picked, args.poses)
                if phase == "after":
                    stale = None
                    # What CSM would do without re-sampling (diagnostic): keep every old sample, no checks.
                    with contextlib.suppress(CellFault):
                        stale = CsmSolver(
                            store.samples(),
                            target_hint=hint,
                            sample_weights=store.weights(t_s),
                            max_target_residual_px=math.inf,
                        )
                    for c, (xyz, xy, _) in batch.items():
                        if stale is not None:
                            bump_checks += 1
                            bump_detected += int(store.check_bump(stale, c, xyz, xy, t_s))
                for c, (xyz, xy, qs) in batch.items():
                    store.add(c, xyz, xy, t_s, qs)
                obs = cell.observe_point(target, picked, args.target_frames)
                q_seed = Q_HOME_NEAR(cell, hint, approach)  # also the planned insertion pose: joint weights
                weights = store.weights(t_s, q_ref=q_seed)
                try:
                    t0 = time.perf_counter()
                    solver = CsmSolver(
                        store.samples(),
                        target_hint=hint,
                        sample_weights=weights,
                        principal_sigma_px=args.principal_sigma,
                    )
                    t1 = time.perf_counter()
                    xyz = solver.locate(obs)
                    t2 = time.perf_counter()
                    t_est.append(t1 - t0)
                    t_loc.append(t2 - t1)
                    q = joints_for_juncture(cell.nominal, xyz, approach, q_seed)
                    res[f"csm_{phase}"].append(cell.error_mm(q, target))
                except CellFault as exc:
                    faults[type(exc).__name__] = faults.get(type(exc).__name__, 0) + 1
                    res[f"csm_{phase}"].append(math.inf)
                if phase == "after" and stale is not None:
                    try:
                        xs = stale.locate(obs)
                        res["csm_after_stale"].append(
                            cell.error_mm(joints_for_juncture(cell.nominal, xs, approach, q_seed), target)
                        )
                    except CellFault:
                        res["csm_after_stale"].append(math.inf)
                try:
                    xb = base.locate(obs)
                    qb = joints_for_juncture(cell.nominal, xb, approach, q_seed)
                    res[f"baseline_{phase}"].append(cell.error_mm(qb, target))
                except CellFault:
                    res[f"baseline_{phase}"].append(math.inf)
    return {
        "bench": "csm_accuracy",
        "protocol": {
            "seeds": args.seeds,
            "targets_per_seed": args.targets,
            "cue_noise_px": args.noise_px,
            "jitter_deg": args.jitter_deg,
            "target_frames": args.target_frames,
            "bump_deg": args.bump_deg,
            "sampling_poses": args.poses,
            "principal_sigma_px": args.principal_sigma,
            "calibration_poses": args.calib_poses,
            "robot": "ur10e, twin's perturbed kinematics (1 mm, 0.05 deg sigma)",
            "cameras": "twin CameraRig: pinhole + k1 = -0.05, 1280x1024, true projection",
            "target": "gap mouth centre of a random group, observed with the same pixel noise",
        },
        "error_mm": {k: stats(v) for k, v in res.items()},
        "failures": {k: int(sum(1 for x in v if not math.isfinite(x))) for k, v in res.items()},
        "faults": faults,
        "bump_detected": f"{bump_detected}/{bump_checks} camera checks after the bump (one camera is bumped)",
        "timing_ms": {
            "estimate_median": round(float(np.median(t_est)) * 1e3, 2) if t_est else None,
            "locate_median": round(float(np.median(t_loc)) * 1e3, 2) if t_loc else None,
            "note": "wall time on a shared, loaded 2-core machine",
        },
        "targets_met": None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--poses", type=int, default=31)
    ap.add_argument("--calib-poses", type=int, default=30)
    ap.add_argument("--noise-px", type=float, default=0.2)
    ap.add_argument("--jitter-deg", type=float, default=0.0)
    ap.add_argument("--bump-deg", type=float, default=0.5)
    ap.add_argument(
        "--principal-sigma",
        type=float,
        default=None,
        help="estimate each camera's principal point in the CSM fit (the image centre a prior of this sigma, px)",
    )
    ap.add_argument("--target-frames", type=int, default=1, help="frames averaged for the target's pixels")
    args = ap.parse_args()
    out = run(args)
    e = out["error_mm"]
    cb, ca, bb, ba = e["csm_before"], e["csm_after"], e["baseline_before"], e["baseline_after"]  # type: ignore[index]
    out["targets_met"] = {
        "csm_median_le_1mm": cb.get("median_mm", 1e9) <= 1.0 and ca.get("median_mm", 1e9) <= 1.0,
        "csm_p95_le_2mm": cb.get("p95_mm", 1e9) <= 2.0 and ca.get("p95_mm", 1e9) <= 2.0,
        "csm_after_no_worse": ca.get("median_mm", 1e9) <= 1.1 * cb.get("median_mm", 0) + 0.05,
        "baseline_degrades": ba.get("median_mm", 0) > bb.get("median_mm", 1e9),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
