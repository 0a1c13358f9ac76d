"""report.json of a simulated pallet: the daemon's own record (MCAP decisions and faults) against the twin's truth.

Layers are in picking order (layer 0 is the top group). The twin numbers groups from the bottom (1..N), so the
k-th layer picked is twin group N - k. Errors are against the twin's ground truth: `gap_error_mm` is the
distance from the gap centre the cell inserted into to the true mouth centre, `insert_error_mm` the judge's
lateral distance of the true blade tip from the gap's centre line at the deepest insertion, `clearance_mm`
the smallest clearance between blade and bags the judge saw, `corner_error_mm` the fitted corner against the
true one. `carry_clearance_mm` is the smallest clearance of the lifted group (carried on the tool until the press
opens) to the remaining stack, the pallet and the floor, `carry_contact` whether it went negative; `contact` is
a blade or a carry contact, and `summary.contacts` counts the groups with either (`summary.carry_contacts` those
with a carry contact). Cycle times are in cell time (wall time x speed).
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

import cellctl


def _stats(values: list[float]) -> dict[str, float | None]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": None, "p95": None, "max": None, "median": None}
    a = np.asarray(v, dtype=float)
    return {
        "mean": round(float(a.mean()), 3),
        "median": round(float(np.median(a)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "max": round(float(a.max()), 3),
    }


def read_cell_record(mcap_dir: Path) -> tuple[list[Any], list[dict[str, Any]]]:
    """(decisions, faults) from every events file of a run, in time order."""
    from cellctl.recording import topics as tp
    from cellctl.recording.reader import RecordingError, iter_messages
    from cellctl.recording.replay import read_timeline

    decisions: list[Any] = []
    faults: list[dict[str, Any]] = []
    for path in sorted(mcap_dir.glob("*.mcap")):
        try:
            tl = read_timeline(path, progress=False)
        except RecordingError:
            continue  # a frames file, or a file the recorder did not finish: the events file has what we need
        decisions.extend(tl.decisions)
        for m in iter_messages(path, topics=[tp.FAULT]):
            msg = m.decoded()
            try:
                context = json.loads(msg.context_json) if msg.context_json else {}
            except json.JSONDecodeError:
                context = {}
            faults.append(
                {
                    "t_ns": m.log_time_ns,
                    "code": msg.code,
                    "name": msg.name,
                    "severity": msg.severity,
                    "state": msg.state,
                    "group": int(getattr(msg, "group_index", -1)),
                    "retried": bool(context.get("retried", False)) if isinstance(context, dict) else False,
                    "message": msg.message,
                }
            )
    decisions.sort(key=lambda d: d.log_time_ns)
    faults.sort(key=lambda f: f["t_ns"])
    return decisions, faults


def acted_on(decisions: list[Any]) -> dict[int, dict[str, Any]]:
    """Per group index, the decision of each name the cycle acted on: the last one, refused ones left out (their
    outcome is the fault, `checks.error_outcome`)."""
    by_group: dict[int, dict[str, Any]] = defaultdict(dict)
    for d in decisions:
        refused = isinstance(d.outcome, dict) and "error" in d.outcome
        if d.group_index >= 0 and not refused:
            by_group[d.group_index][d.name] = d
    return by_group


def build_report(
    scenario: Any,
    truth: dict[str, Any],
    out: Path,
    *,
    events: list[dict[str, Any]] | None = None,
    requested_layers: int | None = None,
    speed: float = 1.0,
) -> dict[str, Any]:
    """The report of DESIGN.md section 5 (plus `operator` events and `truth` file paths)."""
    decisions, faults = read_cell_record(out / "mcap")
    n = int(truth["groups"])
    judge = {int(g["index"]): g for g in truth.get("judge", {}).get("groups", [])}
    gtruth = {int(g["index"]): g for g in truth.get("group_truth", [])}
    by_group = acted_on(decisions)
    faults_by_group: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for f in faults:
        faults_by_group[f["group"]].append(f)
    wanted = n if requested_layers is None else min(requested_layers, n)
    layers: list[dict[str, Any]] = []
    for k in range(wanted):
        idx = n - k
        jt, gt, dec = judge.get(idx, {}), gtruth.get(idx, {}), by_group.get(k, {})
        picked = bool(jt.get("picked")) and "placed" in dec
        gap_err = corner_err = None
        gap_height_mm = None
        if "locate_gap" in dec and gt:
            # The gap the finger went into: re-located after the model refresh at the approach pose, if any.
            refresh = dec.get("csm_refresh")
            if refresh is not None and refresh.outcome.get("refreshed"):
                c, gap_height_mm = refresh.outcome["gap"]["centre_m"], refresh.outcome["gap"]["height_mm"]
            else:
                c, gap_height_mm = dec["locate_gap"].outcome["centre"], dec["locate_gap"].outcome["height_m"] * 1e3
            gap_err = float(np.linalg.norm(np.subtract(c, gt["gap_centre_m"]))) * 1e3
        if "fit_corner" in dec and gt:
            corner_err = float(np.linalg.norm(np.subtract(dec["fit_corner"].outcome["point"], gt["corner_m"]))) * 1e3
        placed = dec.get("placed")
        cycle_s = placed.inputs.get("cycle_ms", 0) / 1000.0 * speed if placed is not None else None
        vision_ms = placed.outcome.get("vision_s", 0.0) * 1000.0 if placed is not None else None
        motion_s = placed.outcome.get("motion_s", 0.0) * speed if placed is not None else None
        fl = faults_by_group.get(k, [])
        outcome = "picked" if picked else ("fault" if fl else "skipped")
        ie = jt.get("insert_error_m")
        cl = jt.get("min_clearance_m")
        ccl = jt.get("carry_min_clearance_m")
        layers.append(
            {
                "index": k,
                "twin_group": idx,
                "outcome": outcome,
                "gap_error_mm": None if gap_err is None else round(gap_err, 3),
                "insert_error_mm": None if ie is None else round(ie * 1e3, 3),
                "clearance_mm": None if cl is None else round(cl * 1e3, 3),
                # The judge's tip error split: along the face (the slot is wide) and vertical (what eats clearance).
                "insert_error_along_mm": None if not jt.get("tip_error_m") else round(jt["tip_error_m"][1] * 1e3, 3),
                "insert_error_vertical_mm": None if not jt.get("tip_error_m") else round(jt["tip_error_m"][2] * 1e3, 3),
                "corner_error_mm": None if corner_err is None else round(corner_err, 3),
                "gap_height_error_mm": (
                    round(abs(gap_height_mm - gt["gap_height_m"] * 1e3), 3) if gap_height_mm is not None else None
                ),
                "contact": bool(jt.get("contact", False)) or bool(jt.get("carry_contact", False)),
                "carry_clearance_mm": None if ccl is None else round(ccl * 1e3, 3),
                "carry_clearance_to": jt.get("carry_min_against"),
                "carry_contact": bool(jt.get("carry_contact", False)),
                "carry_end": jt.get("carry_end"),
                "retries": sum(1 for f in fl if f["retried"]),
                "cycle_s": None if cycle_s is None else round(cycle_s, 3),
                "motion_s": None if motion_s is None else round(motion_s, 3),
                "vision_ms": None if vision_ms is None else round(vision_ms, 3),
                "faults": [f["code"] for f in fl],
            }
        )
    picked_n = sum(1 for lay in layers if lay["outcome"] == "picked")
    cycles = [lay["cycle_s"] for lay in layers if lay["cycle_s"] is not None]
    non_motion = [
        lay["cycle_s"] - lay["motion_s"] for lay in layers if lay["cycle_s"] is not None and lay["motion_s"] is not None
    ]
    summary = {
        "groups": len(layers),
        "picked": picked_n,
        "success_rate": round(picked_n / len(layers), 4) if layers else 0.0,
        "contacts": sum(1 for g in judge.values() if g.get("contact") or g.get("carry_contact")),
        "carry_contacts": sum(1 for g in judge.values() if g.get("carry_contact")),
        "carry_clearance_min_mm": min(
            (lay["carry_clearance_mm"] for lay in layers if lay["carry_clearance_mm"] is not None), default=None
        ),
        "gap_error_mm": _stats([lay["gap_error_mm"] for lay in layers]),
        "insert_error_mm": _stats([lay["insert_error_mm"] for lay in layers]),
        "corner_error_mm": _stats([lay["corner_error_mm"] for lay in layers]),
        "gap_height_error_mm": _stats([lay["gap_height_error_mm"] for lay in layers]),
        "cycle_s": {
            "mean": round(float(np.mean(cycles)), 3) if cycles else None,
            "non_motion_mean": round(float(np.mean(non_motion)), 3) if non_motion else None,
        },
        "faults": dict(Counter(str(f["code"]) for f in faults)),
        # Nothing lost, nothing counted twice: the cell's count of delivered groups against the twin's.
        "cell_delivered": max(
            (d.outcome.get("groups_delivered", 0) for d in decisions if d.name == "placed"), default=0
        ),
        "twin_picked": int(truth.get("picked", 0)),
    }
    return {
        "scenario": scenario.scenario.name,
        "seed": scenario.scenario.seed,
        "version": cellctl.__version__,
        "layers": layers,
        "summary": summary,
        "mcap": sorted(str(p) for p in (out / "mcap").glob("*.mcap")),
        "operator": events or [],
    }


def summary_text(report: dict[str, Any]) -> str:
    """A few lines for people."""
    s = report["summary"]
    lines = [
        f"scenario {report['scenario']} (seed {report['seed']}): picked {s['picked']}/{s['groups']} "
        f"({s['success_rate'] * 100:.1f} %), contacts {s['contacts']}",
        f"gap error mm: {s['gap_error_mm']}",
        f"insert error mm: {s['insert_error_mm']}",
        f"cycle s (cell time): {s['cycle_s']}",
        f"faults: {s['faults'] or 'none'}",
    ]
    for lay in report["layers"]:
        lines.append(
            f"  layer {lay['index']}: {lay['outcome']:7s} gap {lay['gap_error_mm']} mm, insert "
            f"{lay['insert_error_mm']} mm, clearance {lay['clearance_mm']} mm, carry {lay['carry_clearance_mm']} mm, "
            f"cycle {lay['cycle_s']} s" + (f", faults {lay['faults']}" if lay["faults"] else "")
        )
    return "\n".join(lines)
