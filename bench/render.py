"""Twin camera rendering: time per 1280x1024 frame (median, p95) and frames per second for 3 cameras.

The scene is a working one: default scenario (printed bags, jitter, flicker, noise, distortion), the grid laser
on and aimed at the corner, the tool near the top gap with all six cue LEDs lit. The static scene is cast once
per camera before timing (reported separately, as is the partial re-cast after a pick), then each camera
renders `--frames` frames with fresh sequence numbers. Also reports a ToF capture and the judge's check.
Prints one JSON document. The machine is shared: read medians and note the load average printed with them.

Usage: .venv/bin/python bench/render.py [--frames 40]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.csm.kinematics import inverse_numeric
from cellctl.twin.judge import InsertionJudge
from cellctl.twin.render import rig_for
from cellctl.twin.scenario import Scenario
from cellctl.twin.tof import render_tof
from cellctl.twin.world import World


def _stats_ms(ts: list[float]) -> dict[str, float]:
    a = np.array(ts) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="frames per camera")
    args = ap.parse_args()

    w = World(Scenario())
    rig = rig_for(w)
    t0 = time.perf_counter()
    static = []
    for cam in range(3):
        t = time.perf_counter()
        rig._static(cam)
        static.append(time.perf_counter() - t)
    warm_s = time.perf_counter() - t0

    # Tool 6 cm above the top gap's mouth in the insertion posture, cues lit, grid laser on the corner.
    R = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array(w.group_truth(8).gap_centre_m) + np.array([0.0, 0.0, 0.06]) - R @ w.tool_juncture_flange
    q = inverse_numeric(w.true_dh, T, np.array([2.11, -1.97, 2.76, -0.79, 0.54, 0.0]))
    w.set_joints(q)
    corner = np.array(w.group_truth(8).corner_m)
    w.set_ptu(*w.aim_ptu(corner + np.array([0.02, 0.1, -0.07]), laser="grid"))
    w.set_digital_outputs(0b10 | (0b111111 << 3))

    per_cam: dict[str, list[float]] = {f"cam{i}": [] for i in range(3)}
    triplets: list[float] = []
    for k in range(args.frames):
        t_trip = time.perf_counter()
        for cam in range(3):
            t = time.perf_counter()
            rig.render(cam, 0.0, 1000 + k)
            per_cam[f"cam{cam}"].append(time.perf_counter() - t)
        triplets.append(time.perf_counter() - t_trip)
    all_frames = [x for v in per_cam.values() for x in v]

    # Lasers and cues off (the CSM's "off" frames).
    w.set_digital_outputs(0)
    dark = []
    for k in range(args.frames // 2):
        t = time.perf_counter()
        rig.render(k % 3, 0.0, 5000 + k)
        dark.append(time.perf_counter() - t)

    tof = []
    for k in range(3):
        t = time.perf_counter()
        render_tof(w, k)
        tof.append(time.perf_counter() - t)

    judge = InsertionJudge(w)
    checks = []
    for _ in range(500):
        t = time.perf_counter()
        judge.check(q)
        checks.append(time.perf_counter() - t)

    t = time.perf_counter()
    w.remove_top_group()
    for cam in range(3):
        rig._static(cam)
    recast_s = time.perf_counter() - t

    out = {
        "bench": "render",
        "resolution": list(w.scenario.cameras.resolution),
        "frames_per_camera": args.frames,
        "frame": _stats_ms(all_frames),
        "frame_per_camera": {k: _stats_ms(v) for k, v in per_cam.items()},
        "frame_lasers_cues_off": _stats_ms(dark),
        "fps_3_cameras": float(3.0 / np.median(triplets)),
        "triplet": _stats_ms(triplets),
        "static_cast_s": [round(s, 3) for s in static],
        "warm_up_s": warm_s,
        "recast_after_pick_3_cameras_s": recast_s,
        "tof_capture": _stats_ms(tof),
        "judge_check_us": {
            "median": float(np.median(checks) * 1e6),
            "p95": float(np.percentile(checks, 95) * 1e6),
        },
        "target_median_ms": 50.0,
        "meets_target": bool(np.median(all_frames) * 1e3 <= 50.0),
        "load_average": list(os.getloadavg()),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
