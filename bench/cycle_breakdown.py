"""Where a group's cycle goes, state by state, from a `cellctl sim` output directory. Prints JSON.

Reads the daemon's JSON log (`daemon.log`: one transition per line) and the report (`report.json`) and gives,
per state, the mean time spent in it per picked group (wall seconds times the sim's speed = cell seconds, as
in the report) and how much of it the arm moved (each transition carries the daemon's arm motion meter:
time with a joint turning, from the robot's own joint speeds; pan/tilt moves, the press stroke, captures and
vision while the arm stands still are not motion), beside the report's motion and cycle figures, and the
steps of the `timing` events (laser_scan, insert, sample_cues: seconds per group). Run a sim at `--speed 1`
for cell-time figures the compute can be compared with:

    .venv/bin/cellctl sim --scenario config/scenarios/default.toml --out runs/cycle --layers 2 --speed 1
    .venv/bin/python bench/cycle_breakdown.py runs/cycle [--after-first]

Beside the motion, the not-motion time by what the cell waited on (`still_s_per_group`, from the activity
meter of `cellctl.activity` that each transition logs): the pan/tilt unit, camera rounds, ToF, robot outputs,
the press stroke, the PLC, fixed settle sleeps, compute (this machine's), other. A twin capture round takes as
long as its rendering; `real_cell_estimate` puts each round at `--frame-s` instead (a real camera's next frame),
so the twin's rendering is reported apart (`twin_rendering_s_per_group`).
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

import numpy as np


def transitions(log_path: Path) -> list[tuple[float, str, float | None]]:
    """(epoch s, destination state, arm motion meter s or None) of every transition in a daemon log."""
    return [(t, dest, m) for t, dest, m, _ in transition_events(log_path)]


def transition_events(log_path: Path) -> list[tuple[float, str, float | None, dict[str, Any]]]:
    """As `transitions`, with each transition's whole log event (the activity meter's `still_s`, `started`,
    `busy_s`: cumulative, `cellctl.activity`)."""
    out: list[tuple[float, str, float | None, dict[str, Any]]] = []
    for t, ev in _log_events(log_path):
        if ev.get("event") == "transition":
            m = ev.get("arm_motion_s")
            out.append((t, str(ev["dest"]), None if m is None else float(m), ev))
    return out


def per_state_activity(
    events: list[tuple[float, str, float | None, dict[str, Any]]], key: str
) -> dict[str, dict[str, float]]:
    """Per state, the increase of the cumulative meter `key` (`still_s`, `started`, `busy_s`) while in it, by
    kind (logs without the meter: {})."""
    total: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for (_, state, _, e0), (_, _, _, e1) in pairwise(events):
        a, b = e0.get(key), e1.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            for k, v in b.items():
                total[state][k] += float(v) - float(a.get(k, 0.0))
    return {s: dict(v) for s, v in total.items()}


def real_cell_estimate(
    still: dict[str, float], started: dict[str, float], busy: dict[str, float], frame_s: float
) -> dict[str, float]:
    """The still time a real cell would spend where the twin renders: each camera (ToF) round's share scaled from
    the twin's mean round (busy_s / started: render, transfer, the modelled exposure) down to `frame_s` (never
    up); the other kinds as measured. `compute` is this machine's, as measured."""
    out = dict(still)
    for kind in ("camera", "tof"):
        n, b = started.get(kind, 0.0), busy.get(kind, 0.0)
        if n > 0 and b > 0 and kind in out:
            out[kind] = out[kind] * min(1.0, frame_s * n / b)
    return out


def timing_steps(log_path: Path, since: float | None = None) -> dict[str, dict[str, float]]:
    """Per `timing` event kind (`what`), the wall seconds of each step summed over the log (from epoch s `since`),
    and `count`."""
    total: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for t, ev in _log_events(log_path):
        if since is not None and t < since:
            continue
        if ev.get("event") == "timing" and isinstance(ev.get("steps"), dict):
            agg = total[str(ev.get("what"))]
            agg["count"] += 1
            agg["total"] += float(ev.get("total_s") or 0.0)
            for k, v in ev["steps"].items():
                agg[k] += float(v)
    return {k: dict(v) for k, v in total.items()}


def move_events(log_path: Path, since: float | None = None) -> list[dict[str, Any]]:
    """Every `move` event of a daemon log (`states.common`: one per arm move, with its state), from epoch s
    `since`."""
    return [ev for t, ev in _log_events(log_path) if ev.get("event") == "move" and (since is None or t >= since)]


def _log_events(log_path: Path) -> list[tuple[float, dict[str, Any]]]:
    """(epoch s, event) of every JSON event of a daemon log (a journald priority prefix `<N>` is skipped)."""
    out = []
    for line in log_path.read_text(encoding="utf-8", errors="replace").splitlines():
        body = line[line.index(">") + 1 :] if line.startswith("<") else line
        try:
            ev = json.loads(body)
        except json.JSONDecodeError:
            continue
        if isinstance(ev, dict) and "timestamp" in ev:
            out.append((datetime.fromisoformat(ev["timestamp"].replace("Z", "+00:00")).timestamp(), ev))
    return out


# `states.place`'s log when it starts a pass: "... along the place move" or "... along the move to the waiting pose".
PASS_START = "next layer's scan starts along"


def background_passes(log_path: Path, since: float | None = None, speed: float = 1.0) -> list[dict[str, Any]]:
    """Each next-layer pass `place` started in the background that ended after epoch s `since`: along which move,
    from which fraction of it (`clear_from`: from where the rest of the move keeps every sight line of the pass
    clear; `at_fraction`: where the arm was when it started), the pass's seconds, and how many of them the arm was
    moving (the pass's span against each `move` event's span: its call's wall seconds up to its log), cell s."""
    evs = _log_events(log_path)
    moves = [(t - float(e.get("wall_s") or 0.0), t) for t, e in evs if e.get("event") == "move"]
    out = []
    for i, (t0, ev) in enumerate(evs):
        if not str(ev.get("event", "")).startswith(PASS_START):
            continue
        t1 = next((t for t, e in evs[i + 1 :] if e.get("event") == "timing" and e.get("what") == "scan_pass"), None)
        if t1 is None or (since is not None and t1 < since):
            continue
        moving = sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in moves)
        out.append(
            {
                "along": str(ev["event"])[len(PASS_START) :].strip(),
                "clear_from": ev.get("clear_from"),
                "at_fraction": ev.get("at_fraction"),
                "pass_s": round((t1 - t0) * speed, 3),
                "during_motion_s": round(moving * speed, 3),
                "share_during_motion": round(moving / (t1 - t0), 3) if t1 > t0 else None,
            }
        )
    return out


def priced_move(ev: dict[str, Any], dh: Any) -> dict[str, Any]:
    """One move with its size and the controller's rest-to-rest profile for it (the twin's UR emulator's
    trapezoid, cell s): a joint move's leading joint (rad) and the flange's chord (m), a linear move's path (m)."""
    from cellctl.csm.kinematics import forward, matrix_to_pose
    from cellctl.twin.ur_emulator_motion import joint_move_profile, linear_move_profile

    q0 = np.asarray(ev["q0"], dtype=float)
    to = np.asarray(ev["to"], dtype=float)
    T0 = forward(dh, q0)
    if ev["kind"] == "path":
        return _priced_path(ev, dh)
    if ev["kind"] == "joint":
        prof = joint_move_profile(q0, to, float(ev["speed"]), float(ev["accel"]), dh)
        lead = int(np.argmax(np.abs(to - q0)))
        size = {"lead_joint": lead, "lead_rad": round(float(abs(to - q0)[lead]), 3)}
        chord = float(np.linalg.norm(forward(dh, to)[:3, 3] - T0[:3, 3]))
    else:
        prof = linear_move_profile(matrix_to_pose(T0), to, float(ev["speed"]), float(ev["accel"]))
        chord = float(np.linalg.norm(to[:3] - T0[:3, 3]))
        size = {}
    peak = prof.v_max * (1.0 if ev["kind"] == "joint" else chord)  # normalised path: times its length (linear)
    return {
        "kind": ev["kind"],
        **size,
        "flange_m": round(chord, 3),
        "speed": ev["speed"],
        "accel": ev["accel"],
        "planned_s": round(prof.duration_s, 3),
        "cruise_share": round(1.0 - 2 * prof.t_accel_s / prof.duration_s, 2) if prof.duration_s > 0 else 0.0,
        "peak_speed_share": round(peak / float(ev["speed"]), 2) if ev["kind"] == "linear" else None,
        "wall_s": ev.get("wall_s"),
    }


def _priced_path(ev: dict[str, Any], dh: Any) -> dict[str, Any]:
    """A blended path (`states.common.move_path`: its moves, each with its blend radius) priced as the twin's UR
    emulator runs it (`BlendedPath`: the blends' overlaps off the moves' rest-to-rest sum), with that sum beside it."""
    from cellctl.csm.kinematics import forward
    from cellctl.twin.ur_emulator_motion import BlendedPath, PathSegment

    q0 = np.asarray(ev["q0"], dtype=float)
    segs = [
        PathSegment(
            "movej" if m["kind"] == "joint" else "movel",
            np.asarray(m["to"], dtype=float),
            False,
            float(m["speed"]),
            float(m["accel"]),
            float(m["blend_m"]),
        )
        for m in ev["moves"]
    ]
    blended = BlendedPath(q0, segs, dh, np.eye(4))
    stops = BlendedPath(q0, [PathSegment(g.kind, g.target, False, g.speed, g.accel, 0.0) for g in segs], dh, np.eye(4))
    to = np.asarray(ev["moves"][-1]["to"], dtype=float)
    return {
        "kind": "path",
        "moves": [m["kind"] for m in ev["moves"]],
        "blend_m": [m["blend_m"] for m in ev["moves"]],
        "flange_m": round(float(np.linalg.norm(forward(dh, to)[:3, 3] - forward(dh, q0)[:3, 3])), 3),
        "speed": None,
        "accel": None,
        "planned_s": round(blended.duration_s, 3),
        "unblended_s": round(stops.duration_s, 3),
        "cruise_share": None,
        "peak_speed_share": None,
        "wall_s": ev.get("wall_s"),
    }


def motion_budget(moves: list[dict[str, Any]], dh: Any, speed: float, n: int) -> dict[str, Any]:
    """Per state, the planned and the measured seconds per group (the call's wall time times the sim's speed: the
    command's round trip and the end check included), and the moves in order (all of them: `group_moves` splits
    them by group)."""
    per: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for ev in moves:
        per[str(ev.get("state"))].append(priced_move(ev, dh))
    out: dict[str, Any] = {}
    for st, ms in per.items():
        out[st] = {
            "moves_per_group": round(len(ms) / n, 2),
            "planned_s_per_group": round(sum(m["planned_s"] for m in ms) / n, 3),
            "call_s_per_group": round(sum((m["wall_s"] or 0.0) for m in ms) * speed / n, 3),
            "moves": ms,
        }
    return out


def group_moves(moves: list[dict[str, Any]], dh: Any) -> list[dict[str, Any]]:
    """The moves split by group, each group ending with its `place` moves (the move to a waiting pose that `place`
    starts after the delivery is logged in `place` too; what follows the last `place`, such as the park at home,
    comes out as a last group of its own), with the group's planned seconds."""
    groups: list[list[dict[str, Any]]] = [[]]
    prev = None
    for ev in moves:
        state = str(ev.get("state"))
        if prev == "place" and state != "place":
            groups.append([])
        groups[-1].append(ev)
        prev = state
    out = []
    for evs in groups:
        priced = [{"state": str(ev.get("state")), **priced_move(ev, dh)} for ev in evs]
        out.append({"planned_s": round(sum(m["planned_s"] for m in priced), 3), "moves": priced})
    return out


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


def _by_kind(per_state: dict[str, dict[str, float]], scale: float) -> dict[str, float]:
    """Summed over the states, by kind, times `scale`."""
    out: dict[str, float] = defaultdict(float)
    for kinds in per_state.values():
        for k, v in kinds.items():
            out[k] += v
    return {k: round(v * scale, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}


def _real_estimate(
    still: dict[str, dict[str, float]],
    started: dict[str, dict[str, float]],
    busy: dict[str, dict[str, float]],
    speed: float,
    n: int,
    frame_s: float,
) -> dict[str, Any]:
    """Per group: the still time with the twin's capture rounds at `frame_s` each (`real_cell_estimate`)."""
    tot_still = _by_kind(still, speed / n)
    est = real_cell_estimate(
        tot_still, {k: v / n for k, v in _by_kind(started, 1.0).items()}, _by_kind(busy, speed / n), frame_s
    )
    return {
        "frame_s": frame_s,
        "still_s_per_group": {k: round(v, 3) for k, v in est.items()},
        "not_motion_s_per_group": round(sum(est.values()), 3),
        "not_motion_s_per_group_without_compute": round(sum(v for k, v in est.items() if k != "compute"), 3),
        "twin_rendering_s_per_group": round(sum(tot_still.values()) - sum(est.values()), 3),
    }


def _budget(out: Path, since: float | None, speed: float, n: int) -> dict[str, Any] | None:
    """`motion_budget` of a sim's daemon log with the robot model of its config (None: no move events)."""
    import tomllib

    from cellctl.csm.kinematics import dh_for

    moves = move_events(out / "daemon.log", since)
    if not moves:
        return None
    model = tomllib.loads((out / "config.toml").read_text())["robot"]["model"]
    dh = dh_for(model)
    budget = motion_budget(moves, dh, speed, n)
    return {
        "planned_s_per_group": round(sum(v["planned_s_per_group"] for v in budget.values()), 3),
        "call_s_per_group": round(sum(v["call_s_per_group"] for v in budget.values()), 3),
        "per_state": budget,
        "per_group": group_moves(moves, dh),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a `cellctl sim --out` directory")
    ap.add_argument(
        "--frame-s",
        type=float,
        default=0.033,
        help="a real camera round (exposure, read-out, transfer: the next frame of a 30 fps camera), cell s, "
        "for the `real_cell_estimate` (the twin's rounds take as long as its rendering)",
    )
    ap.add_argument(
        "--after-first",
        action="store_true",
        help="only the groups after the first (from the end of the first `place` to the end of the last: the "
        "cycle of the pallet's later groups, without the survey, the first sampling and the final parking)",
    )
    args = ap.parse_args()
    report = json.loads((args.out / "report.json").read_text())
    endpoints = json.loads((args.out / "endpoints.json").read_text())
    speed = float(endpoints.get("twin", endpoints).get("speed", 1.0))  # the twin's section says it
    picked = [lay for lay in report["layers"] if lay["outcome"] == "picked"]
    events = transition_events(args.out / "daemon.log")
    since = None
    if args.after_first:
        ends = [i for i, e in enumerate(events) if e[3].get("source") == "place"]  # each group ends delivered
        events = events[ends[0] : ends[-1] + 1] if ends else []
        since = events[0][0] if events else float("inf")
        picked = [lay for lay in picked if lay["index"] > 0]
    n = max(1, len(picked))
    trs = [(t, dest, m) for t, dest, m, _ in events]
    states = per_state_seconds(trs)
    motion = per_state_motion(trs)
    still = per_state_activity(events, "still_s")
    started = per_state_activity(events, "started")
    busy = per_state_activity(events, "busy_s")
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
        # What the not-motion time went to (`cellctl.activity`: the daemon's tick charges each still interval to
        # the highest-ranked thing in progress), cell s per group, by state and in all.
        "still_s_per_group": (
            {st: {k: round(v * speed / n, 3) for k, v in kinds.items() if v > 0} for st, kinds in still.items()}
            if still
            else None
        ),
        "still_s_per_group_total": _by_kind(still, speed / n) if still else None,
        # Camera (ToF) rounds started per group and the twin's mean round, cell s (render + transfer + exposure).
        "rounds_per_group": {k: round(v / n, 1) for k, v in _by_kind(started, 1.0).items()} if started else None,
        "round_s_mean": (
            {
                k: round(_by_kind(busy, speed)[k] / c, 4)
                for k, c in _by_kind(started, 1.0).items()
                if k in ("camera", "tof", "ptu", "io") and c > 0
            }
            if busy
            else None
        ),
        "real_cell_estimate": (
            _real_estimate(still, started, busy, speed, n, args.frame_s) if still and started and busy else None
        ),
        "steps_s_per_group": {
            what: {k: (int(v) if k == "count" else round(v * speed / n, 3)) for k, v in steps.items()}
            for what, steps in timing_steps(args.out / "daemon.log", since).items()
        },
        "motion_budget": _budget(args.out, since, speed, n),
        # The next layer's passes started in the background by `place` (`states.place`), and how much of each ran
        # while the arm still moved (the rest is `laser_scan`'s wait, `steps_s_per_group.laser_scan`).
        "background_passes": background_passes(args.out / "daemon.log", since, speed),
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
