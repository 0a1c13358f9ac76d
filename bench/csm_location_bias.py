"""What the CSM model itself gets wrong where the spots are: noise-free location bias by sampling design. JSON.

No images, no noise: the cue samples are the twin's true projections of the true cue positions at each pose of a
sampling design (no jitter beyond the frame's deterministic one, no detection error), and known points of the
top group (on the face above the slot, on the slot's floor, on the top face, the corner, the mouth) are located
from their true pixels. Error = located minus the nominal-frame point that commands the juncture onto the true
point (`vision_accuracy.nominal_of`), in the true gap frame (s along the face, h up, d into the stack), mm. What
is left is the model's misfit: the arm's kinematic error field varying over the samples' poses, the lens
distortion the model does not have, the principal point it assumes at the image centre.

Designs: `daemon` (one plan about the mouth with the `[csm]` defaults, as `states.sample`), `regions` (14 poses
at each of the mouth, the corner and both slot ends, as `bench/vision_accuracy.py` samples); each with the
principal point fixed at the image centre and estimated (`--principal-sigma`, px prior).

    .venv/bin/python bench/csm_location_bias.py [--scenario config/scenarios/default.toml] [--skip-groups 0]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from vision_accuracy import nominal_of, true_gap_frame

from cellctl.csm.kinematics import within_limits
from cellctl.csm.positioning import joints_for_juncture
from cellctl.csm.sampling import cue_positions_nominal, plan_samples
from cellctl.csm.solver import CsmSolver
from cellctl.settings import CsmSettings, RobotSettings
from cellctl.twin.render import rig_for
from cellctl.twin.scenario import load_scenario
from cellctl.twin.world import World
from states.sample import work_seed

Design = Callable[[np.ndarray, np.ndarray, np.ndarray], list[tuple[np.ndarray, dict]]]


def daemon_design(mouth: np.ndarray, corner: np.ndarray, e_s: np.ndarray) -> list[tuple[np.ndarray, dict]]:
    cs = CsmSettings()
    kw = {
        "n_poses": cs.samples_per_target,
        "standoff_m": cs.sample_standoff_m,
        "spread_m": cs.sample_radius_m,
        "tilt_rad": math.radians(cs.sample_tilt_deg),
    }
    return [(mouth, kw)]


def regions_design(mouth: np.ndarray, corner: np.ndarray, e_s: np.ndarray) -> list[tuple[np.ndarray, dict]]:
    up = np.array([0.0, 0.0, 1.0])
    hints = (mouth, corner + 0.05 * e_s - 0.04 * up, mouth - 0.11 * e_s, mouth + 0.11 * e_s)
    return [(h, {"n_poses": 14}) for h in hints]


DESIGNS: dict[str, Design] = {"daemon": daemon_design, "regions": regions_design}


def location_bias(world: World, design: Design, principal_sigma_px: float | None) -> dict:
    rig = rig_for(world)
    cams = [f"cam{i}" for i in range(len(rig.models))]
    gt = world.group_truth(world.top_group)  # type: ignore[arg-type]
    approach = np.array(gt.insertion_dir)
    e_s = np.cross([0.0, 0.0, 1.0], approach)
    up = np.array([0.0, 0.0, 1.0])
    mouth, corner = np.array(gt.gap_centre_m), np.array(gt.corner_m)
    q_seed = joints_for_juncture(world.nominal_dh, mouth, approach, work_seed(RobotSettings().home_q_rad))
    poses: list[np.ndarray] = []
    for hint, kw in design(mouth, corner, e_s):
        qs = joints_for_juncture(world.nominal_dh, hint - kw.get("standoff_m", 0.02) * approach, approach, q_seed)
        plan = plan_samples(
            world.nominal_dh,
            hint,
            approach,
            qs,
            min_poses=2,
            visible=lambda q: within_limits(world.nominal_dh, q),
            seed=3,
            **kw,
        )
        poses += list(plan.poses)
    xyz: dict[str, list] = {c: [] for c in cams}
    xy: dict[str, list] = {c: [] for c in cams}
    for q in poses:
        world.set_joints(q)
        state = world.snapshot()
        true_cues = world.cue_positions_true(q)
        nominal_cues = cue_positions_nominal(world.nominal_dh, q, world.cue_positions_flange)
        for c in cams:
            px = rig.project_true(c, true_cues, 0)
            ok = rig.visible(c, true_cues, 0, state, tol_m=0.01) & np.isfinite(px).all(axis=1)
            xyz[c].append(nominal_cues[ok])
            xy[c].append(px[ok])
    world.set_joints(np.array(RobotSettings().home_q_rad))
    samples = {c: (np.vstack(xyz[c]), np.vstack(xy[c])) for c in cams}
    solver = CsmSolver(
        samples,
        target_hint=mouth,
        weight_scale_m=CsmSettings().weight_radius_m,
        principal_sigma_px=principal_sigma_px,
        max_target_distance_m=0.5,
    )
    along = np.outer(np.linspace(-0.12, 0.12, 5), e_s)
    points = {
        "face_above_slot": mouth + 0.035 * up + along,
        "slot_floor": mouth - 0.5 * gt.gap_height_m * up + 0.04 * approach + along,
        "top_face": corner + 0.05 * approach + np.outer(np.linspace(0.02, 0.2, 5), e_s),
        "corner": corner[None],
        "mouth": mouth[None],
    }
    R = true_gap_frame(gt)
    bias = {}
    for name, P in points.items():
        errs = []
        for p in P:
            px = {c: rig.project_true(c, p[None], 0)[0] for c in cams}
            located = solver.locate({c: v for c, v in px.items() if np.isfinite(v).all()})
            errs.append(R @ (located - nominal_of(world, p, approach, q_seed)) * 1e3)
        bias[name] = np.round(np.mean(errs, axis=0), 2).tolist()
    return {
        "poses": len(poses),
        "residual_px": {c: round(v, 3) for c, v in solver.residuals_px.items()},
        "bias_shd_mm": bias,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenario", type=Path, default=Path(__file__).resolve().parents[1] / "config/scenarios/default.toml"
    )
    ap.add_argument("--skip-groups", type=int, default=0, help="lift this many top groups first")
    ap.add_argument(
        "--principal-sigma", type=float, default=50.0, help="prior sigma when the principal point is fitted"
    )
    args = ap.parse_args()
    out: dict = {"bench": "csm_location_bias", "scenario": str(args.scenario), "skip_groups": args.skip_groups}
    for name, design in DESIGNS.items():
        for pp in (None, args.principal_sigma):
            world = World(load_scenario(args.scenario))
            for _ in range(args.skip_groups):
                world.remove_top_group()
            key = f"{name}, principal point {'fixed' if pp is None else f'fitted ({pp:g} px prior)'}"
            out[key] = location_bias(world, design, pp)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
