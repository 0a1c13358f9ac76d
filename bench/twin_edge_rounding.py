"""Where the twin puts beams aimed just above a slot's ceiling, against an exact rounded edge. Prints JSON.

The twin rounds the stack's edges by pushing each face hit inward along its ray (`World._stack_surface`: a
circular recess within `edge_round_m` of an edge). Over the slot's mouth that edge is concave seen from the
beams: the upper group's face turns into its flat underside, which faces down, away from a head above the stack.
On an exact arc (radius r, beam slope k = drop per depth) a beam that crosses the mouth plane less than
r (1 + k - sqrt(1 + k^2)) above the underside passes under the arc and lands in the slot (on its floor or back
wall). Until session 7 the twin kept such a beam on the "front face", pushed inward and down along the ray: its
spot floated inside the slot, below the underside (default scenario: 3 of 12 beams, 2-9 mm below it; r = 25 mm:
up to 27 mm below), and the gap's top boundary landed on the true underside by construction, where real spots put
it up to that much higher. The twin now models that edge as an exact arc (`World._ceiling_arc`); this prints,
for beams from the laser head through the top group's mouth plane at heights above its slot's ceiling, the
twin's hit (depth behind the mouth, height against the ceiling, surface) beside the exact arc's verdict, and
how many rows disagree (0 expected).

    .venv/bin/python bench/twin_edge_rounding.py --scenario config/scenarios/default.toml
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.twin.scenario import load_scenario
from cellctl.twin.world import SURF_FRONT, SURF_SLOT, World
from cellctl.vision.stack import under_edge_rise

SURFACES = {SURF_FRONT: "front", SURF_SLOT: "slot"}


def passes_under(height_above_m: float, r: float, k: float) -> bool:
    """On an exact arc of radius r, a beam of slope k crossing the mouth plane this high above the underside
    passes under the rounded edge into the slot."""
    return height_above_m < under_edge_rise(r, k)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=Path("config/scenarios/default.toml"))
    ap.add_argument("--edge-round-m", type=float, default=None, help="override the scenario's stack.edge_round_m")
    ap.add_argument("--steps", type=int, default=12)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    if args.edge_round_m is not None:
        sc = sc.model_copy(update={"stack": sc.stack.model_copy(update={"edge_round_m": args.edge_round_m})})
    w = World(sc)
    g = w.group_truth(w.top_group)
    mouth = np.array(g.gap_centre_m)
    ceiling = mouth[2] + g.gap_height_m / 2
    inward = np.array(g.insertion_dir)
    r = float(sc.stack.edge_round_m)
    head = w.laser_head(0.0, 0.0)[:3, 3]
    rows = []
    for above in np.linspace(0.0005, 1.2 * r, args.steps):
        target = mouth.copy()
        target[2] = ceiling + above
        d = (target - head) / np.linalg.norm(target - head)
        k = -float(d[2]) / float(d @ inward)
        hit = w.raycast_detailed(head[None], d[None])
        p = hit.points[0]
        rows.append(
            {
                "aimed_above_ceiling_mm": round(float(above) * 1e3, 2),
                "beam_slope": round(k, 3),
                "twin_surface": SURFACES.get(int(hit.surface[0]), int(hit.surface[0])),
                "twin_depth_mm": round(float((p - mouth) @ inward) * 1e3, 2),
                "twin_height_vs_ceiling_mm": round(float(p[2] - ceiling) * 1e3, 2),
                "exact_arc": "into the slot" if passes_under(float(above), r, k) else "on the edge",
            }
        )
    k_mid = float(np.median([row["beam_slope"] for row in rows]))
    phantom = [  # spots the twin leaves floating inside the slot, below its ceiling
        row
        for row in rows
        if row["twin_surface"] == "front" and row["twin_height_vs_ceiling_mm"] < 0 and row["twin_depth_mm"] > 1
    ]
    out = {
        "bench": "twin_edge_rounding",
        "scenario": str(args.scenario),
        "edge_round_m": r,
        "head_m": [round(float(v), 3) for v in head],
        "exact_arc_enters_up_to_mm": round(under_edge_rise(r, k_mid) * 1e3, 2),
        "twin_front_spots_below_the_ceiling": len(phantom),
        "disagree_with_exact_arc": sum(
            (row["twin_surface"] == "front") != (row["exact_arc"] == "on the edge") for row in rows
        ),
        "rows": rows,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
