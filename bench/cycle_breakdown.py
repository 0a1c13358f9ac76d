"""Where a group's cycle goes, state by state, from a `cellctl sim` output directory. Prints JSON.

Reads the daemon's JSON log (`daemon.log`: one transition per line) and the report (`report.json`) and gives,
per state, the mean time spent in it per picked group (wall seconds times the sim's speed = cell seconds, as
in the report) and how much of it the arm moved (each transition carries the daemon's arm motion meter:
time with a joint turning, from the robot's own joint speeds; pan/tilt moves, the press stroke, captures and
vision while the arm stands still are not motion), beside the report's motion and cycle figures, and the
steps of the `timing` events (laser_scan, insert, sample_cues: seconds per group). Run a sim at `--speed 1`
for cell-time figures the compute can be compared with:

    .venv/bin/cellctl sim --scenario config/scenarios/default.toml --out runs/cycle --layers 2 --speed 1
    .venv/bin/python bench/cycle_breakdown.py runs/cycle
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from datetime import datetime
from itertools import pairwise
from pathlib import Path
from typing import Any


def transitions(log_path: Path) -> list[tuple[float, str, float | None]]:
    """(epoch s, destination state, arm motion meter s or None) of every transition in a daemon log."""
    out: list[tuple[float, str, float | None]] = []
    for line in log_path.read_text(encoding="utf-8", errors="replace").splitlines():
        body = line[line.index(">") + 1 :] if line.startswith("<") else line
        try:
            ev = json.loads(body)
        except json.JSONDecodeError:
            continue
        if ev.get("event") == "transition":
            t = datetime.fromisoformat(ev["timestamp"].replace("Z", "+00:00")).timestamp()
            m = ev.get("arm_motion_s")
            out.append((t, str(ev["dest"]), None if m is None else float(m)))
    return out


def timing_steps(log_path: Path) -> dict[str, dict[str, float]]:
    """Per `timing` event kind (`what`), the wall seconds of each step summed over the log, and `count`."""
    total: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for line in log_path.read_text(encoding="utf-8", errors="replace").splitlines():
        body = line[line.index(">") + 1 :] if line.startswith("<") else line
        try:
            ev = json.loads(body)
        except json.JSONDecodeError:
            continue
        if ev.get("event") == "timing" and isinstance(ev.get("steps"), dict):
            agg = total[str(ev.get("what"))]
            agg["count"] += 1
            agg["total"] += float(ev.get("total_s") or 0.0)
            for k, v in ev["steps"].items():
                agg[k] += float(v)
    return {k: dict(v) for k, v in total.items()}


def per_state_seconds(trs: list[tuple[float, str, float | None]]) -> dict[str, float]:
    """Total wall seconds spent in each state (the last state, still current, is not counted)."""
    total: dict[str, float] = defaultdict(float)
    for (t0, state, _), (t1, _, _) in pairwise(trs):
        total[state] += t1 - t0
    return dict(total)


def per_state_motion(trs: list[tuple[float, str, float | None]]) -> dict[str, float]:
    """Arm motion seconds in each state (from the meter's readings at its entry and exit; logs without it: {})."""
    total: dict[str, float] = defaultdict(float)
    for (_, state, m0), (_, _, m1) in pairwise(trs):
        if m0 is not None and m1 is not None:
            total[state] += m1 - m0
    return dict(total)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a `cellctl sim --out` directory")
    args = ap.parse_args()
    report = json.loads((args.out / "report.json").read_text())
    endpoints = json.loads((args.out / "endpoints.json").read_text())
    speed = float(endpoints.get("twin", endpoints).get("speed", 1.0))  # the twin's section says it
    picked = [lay for lay in report["layers"] if lay["outcome"] == "picked"]
    n = max(1, len(picked))
    trs = transitions(args.out / "daemon.log")
    states = per_state_seconds(trs)
    motion = per_state_motion(trs)
    result: dict[str, Any] = {
        "dir": str(args.out),
        "speed": speed,
        "picked": len(picked),
        "state_s_per_group": {k: round(v * speed / n, 3) for k, v in sorted(states.items(), key=lambda kv: -kv[1])},
        "state_motion_s_per_group": {k: round(motion.get(k, 0.0) * speed / n, 3) for k in states} if motion else None,
        "state_not_motion_s_per_group": (
            {k: round((v - motion.get(k, 0.0)) * speed / n, 3) for k, v in sorted(states.items(), key=lambda x: -x[1])}
            if motion
            else None
        ),
        "steps_s_per_group": {
            what: {k: (int(v) if k == "count" else round(v * speed / n, 3)) for k, v in steps.items()}
            for what, steps in timing_steps(args.out / "daemon.log").items()
        },
        "cycle_s_mean": round(sum(lay["cycle_s"] for lay in picked) / n, 3),
        "motion_s_mean": round(sum(lay.get("motion_s") or 0.0 for lay in picked) / n, 3),
        "not_motion_s_mean": round(sum(lay["cycle_s"] - (lay.get("motion_s") or 0.0) for lay in picked) / n, 3),
        "vision_ms_mean": round(sum(lay.get("vision_ms") or 0.0 for lay in picked) / n, 1),
    }
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
