"""Where each picked layer's vertical insertion error comes from, in recorded `cellctl sim` runs. Prints JSON.

For every layer with an insertion plan (from the run's MCAP events and the twin's truth, `truth.json`):
- `tip_vertical_mm`: the judge's vertical tip error (the finger against the true slot centre);
- `commanded_vertical_mm`: where the commanded insertion joints truly put the juncture (the twin's true DH and
  tool), minus the true mouth centre: equal to the judge's when the arm goes where it is commanded;
- `located_vs_nominal_mouth_mm`: the located gap centre (the daemon's `locate_gap`, nominal frame) minus the
  nominal-frame point that commands the juncture onto the true mouth centre: the vision's (CSM-located) share;
- in the fitted corner's frame, the slot's `top_mm` / `floor_mm` minus their truth (the recipe's group height and
  the true gap height below the corner), and the corner's own height error `corner_z_mm` (nominal frame);
- whether the layer sampled cues afresh (`sampled`) and how many spots the gap was located from.

    .venv/bin/python bench/insert_error_split.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.csm.kinematics import DhParams, dh_for, forward
from cellctl.csm.positioning import joints_for_juncture
from cellctl.simreport import acted_on, read_cell_record


def split(run: Path) -> list[dict[str, Any]]:
    truth = json.loads((run / "truth.json").read_text())
    rb = truth["robot"]
    dh_true = DhParams(model=rb["model"], **{k: tuple(v) for k, v in rb["true_dh"].items()})
    dh_nom = dh_for(rb["model"])
    T0 = np.array(rb["T_base_flange_true"])
    juncture = T0[:3, :3].T @ (np.array(rb["juncture_true_m"]) - T0[:3, 3])  # in the flange frame
    gt = {g["index"]: g for g in truth["group_truth"]}
    judge = {g["index"]: g for g in truth["judge"]["groups"]}
    rows = []
    for k, dec in sorted(acted_on(read_cell_record(run / "mcap")[0]).items()):
        g, j = gt.get(truth["groups"] - k), judge.get(truth["groups"] - k)
        if g is None or j is None or "insert_plan" not in dec or "locate_gap" not in dec or not j.get("tip_error_m"):
            continue
        q_in = np.array(dec["insert_plan"].outcome["q_insert"])
        T = forward(dh_true, q_in)
        mouth = np.array(g["gap_centre_m"])
        ins = np.array(g["insertion_dir"], dtype=float)
        ins[2] = 0.0
        ins /= np.linalg.norm(ins)

        def nominal_of(p: Any, q_seed: np.ndarray = q_in, d: np.ndarray = ins) -> np.ndarray:
            """The nominal-frame point that commands the juncture onto the true point p (insertion posture)."""
            q = joints_for_juncture(dh_true, np.asarray(p, dtype=float), d, q_seed, juncture_flange_m=juncture)
            Tn = forward(dh_nom, q)
            return np.asarray(Tn[:3, :3] @ juncture + Tn[:3, 3])

        inp, lg = dec["locate_gap"].inputs, dec["locate_gap"].outcome
        G = float(inp["recipe"]["group_size_m"][2])
        row: dict[str, Any] = {
            "run": run.name,
            "layer": k,
            "true_gap_mm": round(g["gap_height_m"] * 1e3, 2),
            "tip_vertical_mm": round(j["tip_error_m"][2] * 1e3, 2),
            "commanded_vertical_mm": round(float((T[:3, :3] @ juncture + T[:3, 3])[2] - mouth[2]) * 1e3, 2),
            "located_vs_nominal_mouth_mm": round(float(lg["centre"][2] - nominal_of(mouth)[2]) * 1e3, 2),
            "top_mm": round((lg["top_h_m"] - (-G + g["gap_height_m"])) * 1e3, 2),
            "floor_mm": round((lg["bottom_h_m"] + G) * 1e3, 2),
            "sampled": "sampled" in dec,
            "spots": len(inp["points"]),
        }
        if "fit_corner" in dec:
            row["corner_z_mm"] = round(
                float(dec["fit_corner"].outcome["point"][2] - nominal_of(g["corner_m"])[2]) * 1e3, 2
            )
        rows.append(row)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args()
    rows = [r for run in args.runs for r in split(run)]
    print(json.dumps({"bench": "insert_error_split", "layers": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
