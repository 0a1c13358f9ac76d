"""Every recorded `locate_gap` decision of `cellctl sim` runs re-run with changed keywords. Prints JSON.

`cellctl replay --check` re-runs a decision as it was made; this asks what the same spots, corner and recipe would
have given under another policy: the finger moved toward the better-bounded edge on every attempt
(`--offset-finger yes`) or never, another minimum clearance, or without the pallet's edge-radius fits. Per run and
group: how many attempts each way found a gap, and the best clearance either way claimed (refused attempts carry
their gap in the fault's context). A group the re-run would have picked needs a found attempt; whether its
insertion would have gone well the recording cannot say (the arm never went there).

    .venv/bin/python bench/gap_rerun.py runs/bench-pallet/run-12 runs/bench-pallet/run-18 --offset-finger yes
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.faults import CellFault
from cellctl.recording import checks
from cellctl.recording.reader import iter_messages
from cellctl.vision.stack import frame_uncertainty


def _outcome(inputs: dict[str, Any]) -> dict[str, Any]:
    """One decision's inputs through `locate_gap` (the replay checker's re-run): found, or the fault and its gap."""
    try:
        gap = checks.REGISTRY["locate_gap"].fn(inputs)
    except CellFault as exc:
        g = exc.context.get("gap", {})
        chk = g.get("checks", {})
        return {
            "found": False,
            "fault": type(exc).__name__,
            "clearance_mm": g.get("clearance_mm"),
            "u_top_mm": round(chk["u_top_m"] * 1e3, 2) if "u_top_m" in chk else None,
        }
    return {
        "found": True,
        "clearance_mm": round(gap["clearance_m"] * 1e3, 2),
        "u_top_mm": round(gap["checks"]["u_top_m"] * 1e3, 2),
    }


def rerun(run: Path, overrides: dict[str, Any], min_frame_sigma_m: float | None = None) -> list[dict[str, Any]]:
    """Each `locate_gap` decision of the run's event files, as run and with `overrides` in its keywords;
    `min_frame_sigma_m`: the frame term recomputed from the decision's location sigma with this floor
    (`cellctl.vision.stack.MIN_FRAME_SIGMA_M`'s role)."""
    rows = []
    for path in sorted((run / "mcap").glob("*.events.mcap")):
        for m in iter_messages(path, topics=["/cell/decision"]):
            d = m.decoded()
            if d.name != "locate_gap":
                continue
            inputs = checks.resolve(json.loads(d.inputs_json), {})
            params = {**(inputs.get("params") or {}), **overrides}
            if min_frame_sigma_m is not None:
                params["frame_uncertainty_m"] = frame_uncertainty(
                    float(params.get("location_sigma_m", 0.0)), min_frame_sigma_m
                )
            changed = {**inputs, "params": params}
            try:
                rows.append({"group": int(d.group_index), "as_run": _outcome(inputs), "changed": _outcome(changed)})
            except TypeError as exc:  # recorded by a revision whose locate_gap took other keywords
                raise SystemExit(f"{path}: a locate_gap decision this code cannot re-run: {exc}") from None
    return rows


def _best(rows: list[dict[str, Any]], key: str) -> float | None:
    v = [r[key]["clearance_mm"] for r in rows if r[key]["clearance_mm"] is not None]
    return max(v) if v else None


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    groups: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["group"], []).append(r)
    return {
        str(g): {
            "attempts": len(rs),
            "found_as_run": sum(r["as_run"]["found"] for r in rs),
            "found_changed": sum(r["changed"]["found"] for r in rs),
            "best_clearance_as_run_mm": _best(rs, "as_run"),
            "best_clearance_changed_mm": _best(rs, "changed"),
        }
        for g, rs in sorted(groups.items())
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="cellctl sim output directories")
    ap.add_argument("--offset-finger", choices=("yes", "no"), help="move the finger (yes) or keep it in the middle")
    ap.add_argument("--min-clearance", type=float, help="mm the finger must be sure of")
    ap.add_argument("--no-edge-fits", action="store_true", help="without the pallet's edge-radius fits")
    ap.add_argument(
        "--min-frame-sigma",
        type=float,
        help="mm: the frame term from each decision's location sigma taken at least this (the daemon's floor: "
        "cellctl.vision.stack.MIN_FRAME_SIGMA_M)",
    )
    ap.add_argument("--rows", action="store_true", help="print every decision")
    args = ap.parse_args()
    overrides: dict[str, Any] = {}
    if args.offset_finger is not None:
        overrides["offset_finger"] = args.offset_finger == "yes"
    if args.min_clearance is not None:
        overrides["min_clearance_m"] = args.min_clearance * 1e-3
    if args.no_edge_fits:
        overrides["edge_radius_fits_m"] = []
    floor = None if args.min_frame_sigma is None else args.min_frame_sigma * 1e-3
    out: dict[str, Any] = {"overrides": overrides, "min_frame_sigma_m": floor, "runs": {}}
    for run in args.runs:
        if not (run / "mcap").is_dir():
            raise SystemExit(f"{run}: no mcap/ directory (not a cellctl sim output)")
        rows = rerun(run, overrides, floor)
        out["runs"][str(run)] = {"groups": summary(rows), **({"rows": rows} if args.rows else {})}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
