"""The laser scan plan's settings against how many passes locate_gap needs: bench/vision_accuracy.py with
`plan_scan` given other shot counts. Prints vision_accuracy's JSON (found/verified, shots and rescans per group,
errors) with the plan settings added.

    .venv/bin/python bench/scan_plan.py --gap-substeps 6 -- --seeds 1 --max-groups 3 --scenarios default --rescans 3
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corner-substeps", type=int, default=2)
    ap.add_argument("--gap-substeps", type=int, default=6)
    ap.add_argument("--gap-columns", type=int, default=3)
    ap.add_argument("--side-shots", type=int, default=2)
    ap.add_argument("rest", nargs=argparse.REMAINDER, help="-- then bench/vision_accuracy.py's arguments")
    args = ap.parse_args()
    import vision_accuracy as va

    kw = {
        "corner_substeps": args.corner_substeps,
        "gap_substeps": args.gap_substeps,
        "gap_columns": args.gap_columns,
        "side_shots": args.side_shots,
    }
    va.plan_scan = functools.partial(va.plan_scan, **kw)  # type: ignore[assignment]
    print(f"plan_scan settings: {kw}", file=sys.stderr)
    rest = [a for a in args.rest if a != "--"]
    sys.argv = ["vision_accuracy.py", *rest]
    return int(va.main())


if __name__ == "__main__":
    raise SystemExit(main())
