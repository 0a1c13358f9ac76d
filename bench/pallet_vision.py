"""The pallet bench's scenarios through the vision alone: which layers' gaps are found, with the CSM and with the
twin's true cameras, by true slot height. Prints one JSON object.

`bench/pallet.py` runs the whole daemon; this draws the same scenarios (same `--seed`, `--scenarios`, `--groups`)
and runs each pallet top-down through `bench/vision_accuracy.py` (a process per scenario and mode, `--rows`):
`--locate csm` as the daemon sees the cell, `--locate true` with the twin's true cameras (per-frame jitter
included) in place of the CSM models. What the true cameras still refuse is what the bags' surface (bumps, frayed
edges) and the cell's sight of the slot leave open, whatever the camera models; their difference is the CSM's
share. The finger moves as the daemon's (`--finger-move daemon`), `--rescans` gap rescans a group.

    .venv/bin/python bench/pallet_vision.py --scenarios 30 --groups 2 --seed 2026 --rescans 3 --out /tmp/pv
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from pallet import random_scenario  # noqa: E402

MODES = ("csm", "true")
# Slot height bands (mm) the figures are split by, as bench/gap_decisions.py's.
BANDS = ((0.0, 24.0, "<24"), (24.0, 30.0, "24-30"), (30.0, 38.0, "30-38"), (38.0, 1e9, ">=38"))


def band(height_mm: float) -> str:
    """The band name of a true slot height (mm)."""
    for lo, hi, name in BANDS:
        if lo <= height_mm < hi:
            return name
    raise ValueError(f"slot height {height_mm} mm is in no band")


def run_vision(scenario_file: Path, mode: str, rescans: int, finger_move: str) -> list[dict[str, Any]]:
    """vision_accuracy's per-group rows for one scenario file and locate mode (raises on a failed run)."""
    cmd = [
        sys.executable,
        str(HERE / "vision_accuracy.py"),
        "--scenario-file",
        str(scenario_file),
        "--seeds",
        "1",
        "--rescans",
        str(rescans),
        "--locate",
        mode,
        "--finger-move",
        finger_move,
        "--rows",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr[-2000:]}")
    result = json.loads(done.stdout)
    (rows,) = (s["rows"] for s in result["scenarios"].values())
    return list(rows)


def summarise(layers: list[dict[str, Any]]) -> dict[str, Any]:
    """Found fraction per mode, per slot band, and the worst claimed minus true clearance of the found layers."""
    out: dict[str, Any] = {"layers": len(layers)}
    for mode in MODES:
        found = [lay for lay in layers if lay[mode]["found"]]
        over = [lay[mode]["claimed_clearance_mm"] - lay[mode]["true_clearance_mm"] for lay in found]
        per_band: dict[str, dict[str, int]] = {}
        for lay in layers:
            b = per_band.setdefault(band(lay["true_gap_height_mm"]), {"layers": 0, "found": 0})
            b["layers"] += 1
            b["found"] += int(bool(lay[mode]["found"]))
        out[mode] = {
            "found": len(found),
            "found_fraction": round(len(found) / len(layers), 4) if layers else 0.0,
            "worst_claimed_minus_true_mm": round(max(over), 2) if over else None,
            "by_true_slot_mm": dict(sorted(per_band.items())),
            "not_found": [f"{lay['scenario']}/g{lay['group']}" for lay in layers if not lay[mode]["found"]],
        }
    # The layers only the true cameras find: the CSM's share of the misses.
    out["found_true_only"] = [
        f"{lay['scenario']}/g{lay['group']}" for lay in layers if lay["true"]["found"] and not lay["csm"]["found"]
    ]
    out["found_csm_only"] = [
        f"{lay['scenario']}/g{lay['group']}" for lay in layers if lay["csm"]["found"] and not lay["true"]["found"]
    ]
    return out


KEEP = ("found", "fault", "rescans", "claimed_clearance_mm", "true_clearance_mm", "target_err_mm", "height_err_mm")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=30)
    ap.add_argument("--groups", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--rescans", type=int, default=3, help="gap rescans a group (the daemon's vision.max_rescans)")
    ap.add_argument("--finger-move", default="daemon", choices=("daemon", "every", "never"))
    ap.add_argument("--out", type=Path, required=True, help="where the scenario files and rows are written")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    scenarios = [random_scenario(i, rng, args.groups) for i in range(args.scenarios)]
    layers: list[dict[str, Any]] = []
    for i, sc in enumerate(scenarios):
        path = args.out / f"scenario-{i}.toml"
        path.write_bytes(tomli_w.dumps(sc).encode())
        by_mode = {mode: run_vision(path, mode, args.rescans, args.finger_move) for mode in MODES}
        for csm_row, true_row in zip(by_mode["csm"], by_mode["true"], strict=True):
            if csm_row["group"] != true_row["group"]:
                raise RuntimeError(f"scenario {i}: the modes measured different groups")
            layers.append(
                {
                    "scenario": i,
                    "group": csm_row["group"],
                    "true_gap_height_mm": round(true_row["true_gap_height_mm"], 2),
                    **{m: {k: r.get(k) for k in KEEP} for m, r in (("csm", csm_row), ("true", true_row))},
                }
            )
        print(json.dumps(layers[-len(by_mode["csm"]) :]), file=sys.stderr, flush=True)
    (args.out / "layers.json").write_text(json.dumps(layers, indent=1))
    out = {"bench": "pallet_vision", "args": {k: str(v) for k, v in vars(args).items()}, **summarise(layers)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
