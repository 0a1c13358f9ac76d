"""The frame term against what the daemon's located scene was off by, per picked layer of recorded sims. Prints JSON.

`locate_gap`'s frame term (`cellctl.vision.stack.frame_uncertainty`: FRAME_SIGMA_FACTOR CSM location sigmas) is how
far the located spots near the gap may be off vertically all together. Per picked layer this pairs the frame term
of the gap the finger went to (`bench/gap_decisions.py`: the last found or re-located gap) with the located
corner's height error in the robot's frame and the finger's vertical tip error (`bench/insert_error_split.py`), and
gives each error in location sigmas (the frame term over FRAME_SIGMA_FACTOR). The factor must cover the corner's
error in sigmas:

    .venv/bin/python bench/frame_calibration.py runs/bench-pallet/run-0 runs/bench-pallet/run-1 ...
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.vision.stack import FRAME_SIGMA_FACTOR

BENCH = Path(__file__).resolve().parent


def _bench(script: str, *args: str) -> Any:
    out = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+")
    args = ap.parse_args()
    runs = [str(r) for r in args.runs]
    split = {(lay["run"], lay["layer"]): lay for lay in _bench("insert_error_split.py", *runs)["layers"]}
    rows = []
    for run in _bench("gap_decisions.py", "--rows", *runs)["per_run"]:
        name = Path(run["run"]).name
        for g, lay in run["layers"].items():
            used = [r for r in run["decisions"] if r["group"] == int(g) and r["kind"] in ("found", "refresh")]
            sp = split.get((name, int(g)))
            if lay["outcome"] != "picked" or not used or sp is None:
                continue
            frame_mm = float(used[-1]["u_mm"]["frame"])
            sigma_mm = frame_mm / FRAME_SIGMA_FACTOR
            rows.append(
                {
                    "run": name,
                    "layer": int(g),
                    "sampled": sp["sampled"],
                    "frame_term_mm": frame_mm,
                    "corner_z_mm": sp["corner_z_mm"],
                    "tip_vertical_mm": sp["tip_vertical_mm"],
                    "corner_z_sigmas": round(abs(sp["corner_z_mm"]) / sigma_mm, 2),
                    "claimed_minus_true_mm": lay.get("claimed_minus_true_mm"),
                }
            )
    zs = np.array([r["corner_z_sigmas"] for r in rows])
    out = {
        "bench": "frame_calibration",
        "frame_sigma_factor": FRAME_SIGMA_FACTOR,
        "layers": len(rows),
        "corner_z_sigmas": {
            "median": float(np.median(zs)) if zs.size else None,
            "p95": float(np.percentile(zs, 95)) if zs.size else None,
            "max": float(zs.max()) if zs.size else None,
        },
        "rows": rows,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
