"""Child process for the kill -9 test: records until killed and reports what it handed to the recorder.

Each line on stdout is JSON: {"seq": image sequence, "handed_ns": wall time of the hand-over, "durable_ns": the
recorder's durable log-time watermark}. The parent kills this process with SIGKILL at some point.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from cellctl.recording.recorder import Recorder


def main() -> None:
    out_dir = sys.argv[1]
    backend = sys.argv[2] if len(sys.argv) > 2 else "thread"
    rec = Recorder(
        out_dir,
        flush_period_s=0.2,
        queue_size=512,
        chunk_size_bytes=4 * 1024 * 1024,
        metadata={"test": "kill9"},
        backend=backend,
        ring_bytes=16 * 1024 * 1024,
    )
    writer_pid = rec._backend.proc.pid if backend == "process" else 0  # type: ignore[union-attr]
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 255, (120, 160), dtype=np.uint8) for _ in range(4)]
    rec.state("boot")
    i = 0
    while True:  # bounded by the parent's kill; also stops by itself after 60 s
        seq = rec.image("cam0", frames[i % 4])
        rec.decision("tick", {"i": i}, {"ok": True})
        if i % 10 == 0:
            rec.state("laser_scan" if i % 20 else "fit_corner")
        s = rec.stats()
        sys.stdout.write(
            json.dumps(
                {"seq": seq, "handed_ns": time.time_ns(), "durable_ns": s["durable_log_time_ns"], "writer": writer_pid}
            )
            + "\n"
        )
        sys.stdout.flush()
        i += 1
        time.sleep(0.01)
        if i > 6000:
            rec.close()
            return


if __name__ == "__main__":
    main()
