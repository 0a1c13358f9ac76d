"""The arm's kinematic error field between the stack's corner and its gap, in the nominal frame. Prints JSON.

CSM locates points in the robot's nominal frame: the point that, commanded with the nominal kinematics, puts
the juncture on the true point (`vision_accuracy.nominal_of`). That map is not a rigid shift: between the corner
(where the side face puts the stack along the front face) and the slot's mouth 0.25 m away, the nominal-frame
vector differs from the true one by the field's gradient. `locate_gap` takes the slot's lateral centre from the
corner plus the recipe's offset (a true length) whenever the slot's ends are not resolved, so this difference
lands in the insertion target as it is. Per twin seed and group of the default scenario: the field at the mouth
and at the corner, and their difference (s along the face, h up, d into the stack; mm).

    .venv/bin/python bench/kinematic_field.py [--seeds 2] [--groups 8]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from vision_accuracy import nominal_of, true_gap_frame

from cellctl.csm.positioning import joints_for_juncture
from cellctl.settings import RobotSettings
from cellctl.twin.scenario import parse_scenario
from cellctl.twin.world import World
from states.sample import work_seed


def field_rows(seed: int, groups: int) -> list[dict]:
    world = World(parse_scenario({"scenario": {"name": "default", "seed": seed, "groups": groups}}, "<default>"))
    rows = []
    while world.top_group is not None:
        gt = world.group_truth(world.top_group)
        approach = np.array(gt.insertion_dir)
        mouth, corner = np.array(gt.gap_centre_m), np.array(gt.corner_m)
        q_seed = joints_for_juncture(world.nominal_dh, mouth, approach, work_seed(RobotSettings().home_q_rad))
        m_nom = nominal_of(world, mouth, approach, q_seed)
        c_nom = nominal_of(world, corner, approach, q_seed)
        R = true_gap_frame(gt)
        rows.append(
            {
                "seed": seed,
                "group": world.top_group,
                "mouth_field_shd_mm": (R @ (m_nom - mouth) * 1e3).round(2).tolist(),
                "corner_field_shd_mm": (R @ (c_nom - corner) * 1e3).round(2).tolist(),
                "corner_to_mouth_shd_mm": (R @ ((m_nom - c_nom) - (mouth - corner)) * 1e3).round(2).tolist(),
            }
        )
        world.remove_top_group()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--groups", type=int, default=8)
    args = ap.parse_args()
    rows = [r for seed in range(args.seeds) for r in field_rows(seed, args.groups)]
    lateral = np.abs([r["corner_to_mouth_shd_mm"][0] for r in rows])
    out = {
        "bench": "kinematic_field",
        "rows": rows,
        "corner_to_mouth_lateral_abs_mm": {
            "median": round(float(np.median(lateral)), 2),
            "max": round(float(lateral.max()), 2),
        },
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
