"""Where a group's cycle goes, state by state, from a `cellctl sim` output directory. Prints JSON.

Reads the daemon's JSON log (`daemon.log`: one transition per line) and the report (`report.json`) and gives,
per state, the mean time spent in it per picked group (wall seconds times the sim's speed = cell seconds, as
in the report), beside the report's motion and cycle figures. Run a sim at `--speed 1` for cell-time figures
the compute can be compared with:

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


def transitions(log_path: Path) -> list[tuple[float, str]]:
    """(epoch s, destination state) of every transition in a daemon log."""
    out: list[tuple[float, str]] = []
    for line in log_path.read_text(encoding="utf-8", errors="replace").splitlines():
        body = line[line.index(">") + 1 :] if line.startswith("<") else line
        try:
            ev = json.loads(body)
        except json.JSONDecodeError:
            continue
        if ev.get("event") == "transition":
            t = datetime.fromisoformat(ev["timestamp"].replace("Z", "+00:00")).timestamp()
            out.append((t, str(ev["dest"])))
    return out


def per_state_seconds(trs: list[tuple[float, str]]) -> dict[str, float]:
    """Total wall seconds spent in each state (the last state, still current, is not counted)."""
    total: dict[str, float] = defaultdict(float)
    for (t0, state), (t1, _) in pairwise(trs):
        total[state] += t1 - t0
    return dict(total)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a `cellctl sim --out` directory")
    args = ap.parse_args()
    report = json.loads((args.out / "report.json").read_text())
    speed = float(json.loads((args.out / "endpoints.json").read_text()).get("speed", 1.0))
    picked = [lay for lay in report["layers"] if lay["outcome"] == "picked"]
    n = max(1, len(picked))
    states = per_state_seconds(transitions(args.out / "daemon.log"))
    result: dict[str, Any] = {
        "dir": str(args.out),
        "speed": speed,
        "picked": len(picked),
        "state_s_per_group": {k: round(v * speed / n, 3) for k, v in sorted(states.items(), key=lambda kv: -kv[1])},
        "cycle_s_mean": round(sum(lay["cycle_s"] for lay in picked) / n, 3),
        "motion_s_mean": round(sum(lay.get("motion_s") or 0.0 for lay in picked) / n, 3),
        "vision_ms_mean": round(sum(lay.get("vision_ms") or 0.0 for lay in picked) / n, 1),
    }
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
