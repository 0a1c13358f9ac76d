"""Joint ranges the arm went through in recorded runs: does the elbow pass folded (|q2| >= pi)?

Reads `/robot/joints` from every `*.events.mcap` under the given directories (a `cellctl sim --out DIR` or the
`run-*` directories of `bench/pallet.py`) and prints one JSON document: per joint the min and max angle (rad),
and for the elbow the fraction of samples beyond +-pi (the forearm folded back through the upper arm: a real UR
arm cannot get there from its home pose).

    .venv/bin/python bench/joint_ranges.py DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def joint_samples(path: Path) -> list[list[float]]:
    """The joint angles of every `/robot/joints` message in one MCAP file (a truncated tail is skipped)."""
    out: list[list[float]] = []
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        try:
            for _, _, _, msg in reader.iter_decoded_messages(topics=["/robot/joints"]):
                out.append(list(msg.q_rad))
        except Exception as exc:  # a run killed mid-write leaves a truncated file: keep what was read
            print(f"{path}: stopped reading at {type(exc).__name__}", file=sys.stderr)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("dirs", nargs="+", type=Path)
    args = ap.parse_args()
    files = sorted(f for d in args.dirs for f in d.rglob("*.events.mcap"))
    if not files:
        print(f"no *.events.mcap under {[str(d) for d in args.dirs]}", file=sys.stderr)
        return 2
    q = np.array([s for f in files for s in joint_samples(f)], dtype=float).reshape(-1, 6)
    elbow = np.abs(q[:, 2]) if len(q) else np.zeros(0)
    print(
        json.dumps(
            {
                "bench": "joint_ranges",
                "files": len(files),
                "samples": len(q),
                "min_rad": [round(float(v), 3) for v in q.min(axis=0)] if len(q) else [],
                "max_rad": [round(float(v), 3) for v in q.max(axis=0)] if len(q) else [],
                "elbow_beyond_pi_fraction": round(float((elbow > math.pi).mean()), 4) if len(q) else None,
                "elbow_max_abs_rad": round(float(elbow.max()), 3) if len(q) else None,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
