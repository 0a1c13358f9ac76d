"""Whole pallets on random twin scenarios: success rate, contacts, gap and insertion error, cycle time.

Each scenario draws every twin parameter uniformly within the ranges below (inside the scenario schema's
documented ranges) and runs `cellctl sim` on it (twin and daemon as separate processes). Prints one JSON
object. Cycle times are in cell time (wall x speed): run with `--speed 1` for the figures the issue asks for;
the daemon's compute runs in wall time, so at a higher speed it counts `speed` times over.

    .venv/bin/python bench/pallet.py --scenarios 30 --groups 4 --speed 1 --out runs/bench-pallet
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.sim import run_pallet

RANGES = {
    ("stack", "crunch"): (0.0, 0.5),
    ("stack", "yaw_deg"): (-8.0, 8.0),
    ("stack", "lean_m"): (0.0, 0.005),
    ("stack", "roughness_m"): (0.0, 0.003),
    ("stack", "edge_round_m"): (0.004, 0.015),
    ("stack", "gap_height_m"): (0.035, 0.050),
    ("cameras", "jitter_deg"): (0.0, 0.03),
    ("cameras", "noise_sigma"): (1.0, 3.0),
    ("cameras", "distortion_k1"): (-0.10, 0.0),
    ("lighting", "ambient"): (0.3, 0.9),
    ("lighting", "flicker"): (0.0, 0.2),
    ("robot", "length_error_m"): (0.0, 0.002),
    ("robot", "angle_error_deg"): (0.0, 0.1),
}


def random_scenario(i: int, rng: np.random.Generator, groups: int) -> dict[str, Any]:
    """A scenario table with every ranged key drawn uniformly."""
    sc: dict[str, Any] = {"scenario": {"name": f"bench-{i}", "seed": int(rng.integers(0, 2**31)), "groups": groups}}
    for (table, key), (lo, hi) in RANGES.items():
        sc.setdefault(table, {})[key] = round(float(rng.uniform(lo, hi)), 6)
    sc["stack"]["offset_m"] = [round(float(v), 4) for v in rng.uniform(-0.03, 0.03, 2)]
    sc["lighting"]["texture"] = str(rng.choice(["plain", "kraft", "printed"]))
    return sc


def pct(values: list[float], q: float) -> float | None:
    v = [x for x in values if x is not None]
    return round(float(np.percentile(v, q)), 3) if v else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=30)
    ap.add_argument("--groups", type=int, default=4)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--out", type=Path, default=Path("runs/bench-pallet"))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    layers: list[dict[str, Any]] = []
    runs = []
    t0 = time.monotonic()
    for i in range(args.scenarios):
        sc = random_scenario(i, rng, args.groups)
        path = args.out / f"scenario-{i}.toml"
        path.write_text(tomli_w.dumps(sc))
        try:
            rep = run_pallet(path, args.out / f"run-{i}", speed=args.speed)
        except Exception as exc:
            runs.append({"scenario": i, "error": repr(exc)})
            continue
        layers.extend(rep["layers"])
        runs.append(
            {
                "scenario": i,
                "picked": rep["summary"]["picked"],
                "groups": rep["summary"]["groups"],
                "contacts": rep["summary"]["contacts"],
                "faults": rep["summary"]["faults"],
            }
        )
        print(json.dumps(runs[-1]), file=sys.stderr)
    picked = [lay for lay in layers if lay["outcome"] == "picked"]
    out = {
        "scenarios": args.scenarios,
        "groups_per_scenario": args.groups,
        "speed": args.speed,
        "layers": len(layers),
        "success_rate": round(len(picked) / len(layers), 4) if layers else 0.0,
        "contacts": sum(1 for lay in layers if lay["contact"]),
        "gap_error_mm": {
            "median": pct([lay["gap_error_mm"] for lay in picked], 50),
            "p95": pct([lay["gap_error_mm"] for lay in picked], 95),
        },
        "insert_error_mm": {
            "median": pct([lay["insert_error_mm"] for lay in picked], 50),
            "p95": pct([lay["insert_error_mm"] for lay in picked], 95),
        },
        "cycle_s_cell": {"mean": round(float(np.mean([lay["cycle_s"] for lay in picked])), 3) if picked else None},
        "non_motion_s_cell": {
            "mean": round(float(np.mean([lay["cycle_s"] - lay["motion_s"] for lay in picked])), 3) if picked else None
        },
        "wall_s": round(time.monotonic() - t0, 1),
        "runs": runs,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
