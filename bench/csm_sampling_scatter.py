"""How the CSM sampling plan and the cue pixels' source scatter the located laser spots. Prints JSON.

One layer of a twin scenario is scanned once (rendered frames, spots detected and moved into the cameras' mean
pose as in `bench/vision_accuracy.py`); the same detected spots are then matched and located through CSM models
built from different cue samples, and the corner and gap are fitted on each set:

- plan `daemon`: the sample state's plan (`csm.*` settings: poses, standoff, tilt, spread about the gap centre;
  `--spreads` lists the spreads to try), or `regions`: the vision bench's (14 poses in each of 4 regions: the
  gap, the corner, both slot ends, +-0.06 m each);
- cues `ideal` (the true projection of the true cue positions + 0.1 px noise, averaged over the frames: the
  vision bench's) or `rendered` (the twin renders the coded LED frames, the daemon's `detect_spots` +
  `decode_cues` on frame means: the daemon's before `csm.register_cue_frames`) or `registered` (the same
  frames, each capture's shake measured and the cues moved into the mean pose of the pose's captures:
  `cellctl.vision.cue_frames.decode_pose`, the daemon's now).

Per model: the located floor spots' spread (`floor_spread_mm`, the noise the slot's top bound multiplies by the
beam slope), the gap's uncertainty terms and claimed clearance, the CSM's own location sigma at the gap, and the
located spots' error against the twin's true hit points (rms and median per axis: s along the face, h up, d in).

    .venv/bin/python bench/csm_sampling_scatter.py --scenario-file S.toml [--skip-groups 1] [--spreads 0.06,0.15]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from vision_accuracy import (
    Q_HOME,
    nominal_of,
    scenario_mount,
    scenario_recipe,
    spot_errors,
    true_gap_frame,
)

from cellctl.csm.positioning import joints_for_juncture
from cellctl.csm.sampling import cue_positions_nominal, plan_samples
from cellctl.csm.solver import CsmSolver
from cellctl.faults import CellFault
from cellctl.settings import CsmSettings, ToolSettings, VisionSettings
from cellctl.twin.render import rig_for
from cellctl.twin.scenario import load_scenario
from cellctl.twin.world import World
from cellctl.vision.cue_frames import decode_pose
from cellctl.vision.cues import frames_needed, lit_in_frame
from cellctl.vision.laser import detect_spots
from cellctl.vision.matching import linearise, match_spots, region_roi
from cellctl.vision.scan import beam_origin, grid_beams, plan_scan
from cellctl.vision.shake import frame_shift, mean_pose_shift, to_mean_pose
from cellctl.vision.stack import fit_corner, frame_uncertainty, locate_gap

DO_CUE0 = 3


class Layer:
    """The twin, the rough corner and gap the scan and sampling are planned from, and a frame counter."""

    def __init__(self, scenario: Path, skip: int, seed: int) -> None:
        self.world = World(load_scenario(scenario))
        for _ in range(skip):
            self.world.remove_top_group()
        self.rig = rig_for(self.world)
        self.cams = [f"cam{i}" for i in range(len(self.rig.models))]
        self.rng = np.random.default_rng(seed)
        top = self.world.top_group
        assert top is not None
        self.gt = self.world.group_truth(top)
        self.recipe, self.mount = scenario_recipe(self.world), scenario_mount(self.world)
        self.rough = np.array(self.gt.corner_m) + self.rng.normal(0, 0.01, 3)
        self.yaw = math.radians(self.world.scenario.stack.yaw_deg) + self.rng.normal(0, math.radians(0.5))
        self.approach = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        self.e_s = np.array([-math.sin(self.yaw), math.cos(self.yaw), 0.0])
        r = self.recipe
        drop = np.array([0.0, 0.0, -r.group_size_m[2] + r.gap_height_m / 2])
        self.rough_gap = self.rough + (r.gap_offset_m + r.gap_width_m / 2) * self.e_s + drop
        self.seq = 1_000_000

    def frame(self, cam: str) -> np.ndarray:
        img = self.rig.render(cam, 0.0, self.seq)[0]
        self.seq += 1
        return img


def sample_poses(L: Layer, plan: str, spread_m: float) -> list[np.ndarray]:
    """Joint angles of a sampling plan (see the module docstring)."""
    dh, a = L.world.nominal_dh, L.approach
    if plan == "regions":
        corner_region = L.rough + 0.05 * L.e_s - np.array([0.0, 0.0, 0.04])
        poses: list[np.ndarray] = []
        for h in (L.rough_gap, corner_region, L.rough_gap - 0.11 * L.e_s, L.rough_gap + 0.11 * L.e_s):
            qs = joints_for_juncture(dh, h, a, Q_HOME)
            poses += list(plan_samples(dh, h, a, qs, n_poses=14, seed=int(L.rng.integers(0, 2**31 - 1))).poses)
        return poses
    s, j = CsmSettings(), np.asarray(ToolSettings().juncture_m)
    qs = joints_for_juncture(dh, L.rough_gap - s.sample_standoff_m * a, a, Q_HOME, juncture_flange_m=j)
    return list(
        plan_samples(
            dh,
            L.rough_gap,
            a,
            qs,
            n_poses=s.samples_per_target,
            min_poses=max(3, s.samples_per_target // 2),
            standoff_m=s.sample_standoff_m,
            spread_m=spread_m,
            tilt_rad=math.radians(s.sample_tilt_deg),
            juncture_flange_m=j,
            seed=0,
        ).poses
    )


def cue_pixels(L: Layer, q: np.ndarray, cues: str, frames: int) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
    """Each camera's pixel per cue (NaN: not seen) at pose q; with rendered cues also their errors against the
    mean true projection over the frames."""
    w, rig = L.world, L.rig
    w.set_joints(q)
    pts = w.cue_positions_true(q)
    out: dict[str, np.ndarray] = {}
    errs: list[np.ndarray] = []
    if cues == "ideal":
        state, tol = w.snapshot(), w.scenario.tool.cue_diameter_m / 2 + 0.002
        for c in L.cams:
            px = np.mean(
                [rig.project_true(c, pts, L.seq + k) + L.rng.normal(0, 0.1, (len(pts), 2)) for k in range(frames)],
                axis=0,
            )
            px[~(rig.visible(c, pts, L.seq, state, tol_m=tol) & np.all(np.isfinite(px), axis=1))] = np.nan
            out[c] = px
            L.seq += frames
        return out, errs
    n = len(w.cue_positions_flange)
    w.set_digital_outputs(0)
    truth: dict[str, list[np.ndarray]] = {c: [] for c in L.cams}
    dark: dict[str, list[np.ndarray]] = {c: [] for c in L.cams}
    for c in L.cams:
        for _ in range(frames):
            truth[c].append(rig.project_true(c, pts, L.seq))
            dark[c].append(L.frame(c))
    coded: dict[str, list[list[np.ndarray]]] = {c: [] for c in L.cams}
    for b in range(frames_needed(n)):
        w.set_digital_outputs(sum(1 << (DO_CUE0 + k) for k in lit_in_frame(n, b)))
        for c in L.cams:
            imgs = []
            for _ in range(frames):
                truth[c].append(rig.project_true(c, pts, L.seq))
                imgs.append(L.frame(c))
            coded[c].append(imgs)
    w.set_digital_outputs(0)
    for c in L.cams:
        # `rendered`: each pattern's mean image as it is; `registered`: moved into the mean pose of all the
        # pose's captures (the daemon's `csm.register_cue_frames`). Errors against the mean true projection
        # over all the captures (the mean pose).
        out[c], _ = decode_pose(dark[c], coded[c], n, register=cues == "registered")
        ok = np.all(np.isfinite(out[c]), axis=1)
        errs.append((out[c] - np.mean(truth[c], axis=0))[ok])
    return out, errs


def build(L: Layer, plan: str, cues: str, spread_m: float, weight_m: float, frames: int) -> tuple[CsmSolver, dict]:
    """A CSM model from one sampling plan and cue source, and what went into it."""
    xyz: dict[str, list[np.ndarray]] = {c: [] for c in L.cams}
    xy: dict[str, list[np.ndarray]] = {c: [] for c in L.cams}
    errs: list[np.ndarray] = []
    poses = sample_poses(L, plan, spread_m)
    for q in poses:
        px, e = cue_pixels(L, q, cues, frames)
        errs += e
        nom = cue_positions_nominal(L.world.nominal_dh, q, L.world.cue_positions_flange)
        for c in L.cams:
            ok = np.all(np.isfinite(px[c]), axis=1)
            xyz[c].append(nom[ok])
            xy[c].append(px[c][ok])
    L.world.set_joints(Q_HOME)
    samples = {c: (np.vstack(xyz[c]), np.vstack(xy[c])) for c in L.cams}
    info: dict[str, Any] = {"poses": len(poses), "samples_per_camera": {c: len(samples[c][0]) for c in L.cams}}
    if errs:
        e = np.linalg.norm(np.vstack(errs), axis=1)
        info["cue_px_error"] = {"rms": float(np.sqrt(np.mean(e**2))), "p95": float(np.percentile(e, 95))}
    solver = CsmSolver(samples, target_hint=L.rough_gap, weight_scale_m=weight_m, max_target_distance_m=0.30)
    return solver, info


def scan(L: Layer, ref: CsmSolver, dark_frames: int = 6) -> list[tuple[Any, dict[str, np.ndarray], np.ndarray]]:
    """One pass of the scan plan: per shot the detected spots per camera (in the mean pose) and the true hits."""
    w, rig = L.world, L.rig
    size = (rig.width, rig.height)
    plan = plan_scan(L.rough, L.yaw, L.recipe, L.mount, pitch_deg=w.scenario.laser.pitch_deg)
    w.set_digital_outputs(0)
    darks = {c: [L.frame(c) for _ in range(dark_frames)] for c in L.cams}
    sv = linearise(ref, L.cams, 0.5 * (L.rough + L.rough_gap), 0.2)
    to_mean = {}
    for c in L.cams:
        roi = region_roi(sv, c, 0.2, size)
        to_mean[c] = mean_pose_shift(darks[c], roi=roi) if roi is not None else (0.0, 0.0)
    shots = []
    for shot in plan.shots:
        w.set_ptu(shot.pan_rad, shot.tilt_rad)
        w.set_digital_outputs(1 << 1)
        views = linearise(ref, L.cams, np.array(shot.aim_m), 0.15)
        found = {}
        for c in L.cams:
            on = L.frame(c)
            roi = region_roi(views, c, 0.14, size)
            xy = detect_spots(on, darks[c][0], roi=roi) if roi is not None else np.zeros((0, 2))
            if len(xy) and roi is not None:
                xy = to_mean_pose(xy, frame_shift(on, darks[c][0], roi=roi), to_mean[c])
            found[c] = xy
        shots.append((shot, found, rig.laser_spot_truth(L.cams[0], L.seq - 1)[0]))
    w.set_digital_outputs(0)
    return shots


def evaluate(L: Layer, csm: CsmSolver, shots: list) -> dict[str, Any]:
    """Locate the scan's spots through one model; the corner and gap fits on them; errors against the truth."""
    w = L.world
    pts, origins, hits = [], [], []
    for shot, found, hit in shots:
        beams = grid_beams(
            shot.pan_rad, shot.tilt_rad, L.mount, tuple(w.scenario.laser.grid), w.scenario.laser.pitch_deg
        )
        views = linearise(csm, L.cams, np.array(shot.aim_m), 0.15)
        loc = match_spots(found, csm, region_centre_m=np.array(shot.aim_m), beams=beams, gate_px=3.0, views=views)
        pts.append(loc.xyz)
        hits.append(hit)
        origins.append(np.repeat(beam_origin(shot.pan_rad, shot.tilt_rad, L.mount)[None], len(loc), axis=0))
    P, O = np.vstack(pts), np.vstack(origins)
    q_seed = joints_for_juncture(w.nominal_dh, L.rough_gap, L.approach, Q_HOME)
    g_nom = nominal_of(w, np.array(L.gt.gap_centre_m), np.array(L.gt.insertion_dir), q_seed)
    ev = spot_errors(pts, hits, np.array(L.gt.gap_centre_m) - g_nom) @ true_gap_frame(L.gt).T
    sigma = csm.location_sigma_m(L.rough_gap)
    row: dict[str, Any] = {
        "located": len(P),
        "csm_residual_px": round(max(csm.residuals_px.values()), 3),
        "csm_sigma_mm": round(float(sigma[2]) * 1e3, 3),
        "spot_rms_shd_mm": (np.sqrt(np.mean(ev**2, axis=0)) * 1e3).round(3).tolist(),
        "spot_median_shd_mm": (np.median(ev, axis=0) * 1e3).round(3).tolist(),
    }
    try:
        r = L.recipe
        corner = fit_corner(P, weights_toward=L.rough, yaw_rad=L.yaw, max_depth_m=r.group_size_m[2] - 0.01)
        tool = w.scenario.tool
        try:
            gap = locate_gap(
                P,
                corner,
                r,
                beam_origins=O,
                finger_thickness_m=tool.finger_thickness_m,
                finger_width_m=tool.finger_width_m,
                min_clearance_m=VisionSettings().min_clearance_m,
                frame_uncertainty_m=frame_uncertainty(float(sigma[2])),
                location_sigma_m=float(sigma[2]),
            )
            chk, row["outcome"] = gap.checks, "found"
            row["claimed_clearance_mm"] = round(gap.clearance_m * 1e3, 2)
        except CellFault as e:
            chk, row["outcome"] = e.context.get("gap", {}).get("checks", {}), type(e).__name__
        row["floor_spread_mm"] = round(chk.get("floor_spread_m", float("nan")) * 1e3, 3)
        row["u_mm"] = {k[2:-2]: round(v * 1e3, 2) for k, v in chk.items() if k.startswith("u_")}
    except CellFault as e:
        row["outcome"] = f"{type(e).__name__}: {e.message[:100]}"
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario-file", type=Path, required=True)
    ap.add_argument("--skip-groups", type=int, default=0, help="lift this many top groups first")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--spreads", default="0.06,0.15", help="sample-state spreads to try, m")
    ap.add_argument("--cues", default="ideal,rendered")
    ap.add_argument("--cue-frames", type=int, default=CsmSettings().cue_frames)
    ap.add_argument("--weight", type=float, default=CsmSettings().weight_radius_m, help="CSM weight radius, m")
    args = ap.parse_args()
    L = Layer(args.scenario_file, args.skip_groups, args.seed)
    ref, _ = build(L, "regions", "ideal", 0.0, 0.10, args.cue_frames)
    shots = scan(L, ref)
    rows = []
    variants = [("regions", 0.06)] + [("daemon", float(v)) for v in args.spreads.split(",")]
    for cues in args.cues.split(","):
        for plan, spread in variants:
            csm, info = build(L, plan, cues, spread, args.weight, args.cue_frames)
            rows.append({"plan": plan, "spread_m": spread, "cues": cues, **info, **evaluate(L, csm, shots)})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    out = {
        "bench": "csm_sampling_scatter",
        "scenario": str(args.scenario_file),
        "skip_groups": args.skip_groups,
        "true_gap_height_mm": round(L.gt.gap_height_m * 1e3, 2),
        "rows": rows,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
