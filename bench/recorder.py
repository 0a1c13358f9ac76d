"""Recorder throughput and the control loop's tick lateness, with and without the recorder, side by side.

3 cameras at 1280x1024 mono8 and 10 Hz, ToF 640x480 (depth + IR, uint16) at 10 Hz, joints and PLC I/O every
10 ms tick, a state and a decision per second. Blocks alternate without / with the recorder (a fresh recorder
per block) so machine-load drift hits both sides alike; the order of the arms rotates from block to block. A
second arm without the recorder ("without_b", an A/A control) shows how far two identical arms differ on this
machine: an added lateness smaller than that is not resolved by the run. Prints one JSON object.

    .venv/bin/python bench/recorder.py [--seconds 60] [--block-s 10] [--compression zstd|lz4|none]
        [--backend process|thread|both|all] [--loop-priority normal|fifo]

`--loop-priority fifo` runs the tick loop (in every arm alike) at SCHED_FIFO 10, as a control loop on a cell PC
that is not shared with other people's test suites: it takes the other sessions' load on the shared VM out of
the comparison. The writer process does not inherit it (SCHED_RESET_ON_FORK). Needs root or CAP_SYS_NICE.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.recording.recorder import Recorder

TICK_S = 0.010


def make_frames(rng: np.random.Generator, n: int, shape: tuple[int, int]) -> list[np.ndarray]:
    """Scene-like frames: smooth structure + gradient + sigma=2 noise (ecosystem notes 1.3 'scene')."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for i in range(n):
        base = 80 + 60 * np.sin(xx / (37.0 + i)) * np.cos(yy / (53.0 + i)) + 40 * xx / w
        out.append(np.clip(base + rng.normal(0, 2.0, shape), 0, 255).astype(np.uint8))
    return out


async def tick_loop(
    seconds: float,
    rec: Recorder | None,
    cams: list[list[np.ndarray]],
    tof: list[np.ndarray],
    call_ms: list[float] | None = None,
) -> list[float]:
    lateness_ms: list[float] = []
    loop = asyncio.get_running_loop()
    start = loop.time()
    target = start
    n = 0
    while target - start < seconds:
        target += TICK_S
        await asyncio.sleep(max(0.0, target - loop.time()))
        lateness_ms.append((loop.time() - target) * 1e3)
        n += 1
        if rec is None:
            continue
        t = time.time_ns()
        c0 = time.perf_counter()
        rec.joints([0.1 * n % 6.28, -1.2, 1.3, -1.6, -1.57, 0.0], t, tcp_pose=[0.5, -0.2, 0.3, 0, 3.14, 0])
        rec.plc_io([1, 3, n & 0xFFFF, 1], [7, 0, 3, n & 0xFFFF, 2, 9000], t)
        if n % 10 == 0:
            k = n // 10
            for i, frames in enumerate(cams):
                rec.image(f"cam{i}", frames[k % len(frames)], t)
            rec.tof(tof[k % len(tof)], tof[(k + 1) % len(tof)], t)
        if n % 100 == 0:
            rec.state("laser_scan" if n % 200 else "fit_corner", t)
            rec.decision("bench", {"n": n}, {"ok": True}, "bench tick")
        if call_ms is not None and n % 10 == 0:  # the frame ticks: 3 images + ToF + small topics
            call_ms.append((time.perf_counter() - c0) * 1e3)
    return lateness_ms


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def parts(n: int = 100) -> dict[str, Any]:
    """Where the time goes, per call: the control side's hand-over (median us) and the writer's steps (CPU ms)."""
    import pickle
    import zlib

    from mcap.writer import CompressionType
    from mcap_protobuf.writer import Writer as ProtobufWriter

    from cellctl.recording import topics as tp

    img = np.clip(np.random.default_rng(1).normal(100, 20, (1024, 1280)), 0, 255).astype(np.uint8)
    ring = np.zeros(64 * 1024 * 1024, np.uint8)  # touched: no page faults in the copy

    def med_us(fn: Any, k: int = n) -> float:
        ts = []
        for _ in range(k):
            t = time.perf_counter_ns()
            fn()
            ts.append(time.perf_counter_ns() - t)
        return round(float(np.median(ts)) / 1e3, 1)

    def cpu_ms(fn: Any, k: int = n) -> float:
        t = time.process_time()
        for _ in range(k):
            fn()
        return round((time.process_time() - t) / k * 1e3, 3)

    off = [0]

    def copy() -> None:
        o = off[0] % (60 * 1024 * 1024)
        ring[o : o + img.size] = img.ravel()
        off[0] += img.size

    item = ("/camera/cam0/image", "image", 1, 1, 0, ("cam0", img))
    side: dict[str, float] = {
        "memcpy_image_1280x1024": med_us(copy),
        "pickle5_header": med_us(lambda: pickle.dumps(item, protocol=5, buffer_callback=lambda b: None)),
    }
    d = Path(tempfile.mkdtemp(prefix="bench-recorder-parts-"))
    try:
        rec = Recorder(d / "r", backend="process")
        time.sleep(0.5)
        side["Recorder.image"] = med_us(lambda: rec.image("cam0", img))
        side["Recorder.joints"] = med_us(lambda: rec.joints([0.0] * 6, tcp_pose=[0.0] * 6), 5 * n)
        side["Recorder.plc_io"] = med_us(lambda: rec.plc_io([1, 2, 3, 4], [1, 2, 3, 4, 5, 6]), 5 * n)
        rec.close(120.0)
        data = img.tobytes()

        def build() -> bytes:
            m = tp.RawImage(frame_id="cam0", width=1280, height=1024, encoding="mono8", step=1280, data=img.tobytes())
            return m.SerializeToString()

        msg = tp.RawImage(frame_id="cam0", width=1280, height=1024, encoding="mono8", step=1280, data=data)
        with open(d / "w.mcap", "wb") as fh:
            w = ProtobufWriter(fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.NONE)
            t = time.process_time()
            for i in range(n):
                w.write_message("/c", msg, i, i, i)
            total_ms = (time.process_time() - t) / n * 1e3
            w.finish()
        writer = {
            "protobuf_build_and_serialise": cpu_ms(build),
            "crc32": cpu_ms(lambda: zlib.crc32(data)),
            "write_message (serialise + mcap chunk + file write)": round(total_ms, 3),
        }
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return {"control_side_us": side, "writer_cpu_ms_per_image": writer}


def pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if v else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="recording time per backend (and as much baseline)")
    ap.add_argument("--block-s", type=float, default=10.0, help="length of each alternating block")
    ap.add_argument("--compression", default="none", choices=["zstd", "lz4", "none"])
    ap.add_argument(
        "--backend",
        default="both",
        choices=["thread", "process", "both", "all", "nice"],
        help="both: thread and process; all: also the process writer with its scheduling group at nice +10; "
        "nice: process and process_nice10",
    )
    ap.add_argument("--queue-size", type=int, default=256)
    ap.add_argument("--loop-priority", default="normal", choices=["normal", "fifo"])
    ap.add_argument("--no-aa", action="store_true", help="leave out the second arm without the recorder")
    ap.add_argument("--out", default=None, help="directory for the files (default: a temp dir, removed)")
    ap.add_argument("--parts", action="store_true", help="only time the hand-over and the writer's steps")
    args = ap.parse_args()
    if args.parts:
        print(json.dumps({"bench": "recorder parts", **parts(), "loadavg": os.getloadavg()}, indent=2))
        return 0

    rng = np.random.default_rng(0)
    cams = [make_frames(rng, 6, (1024, 1280)) for _ in range(3)]
    tof = [np.clip(rng.normal(1500, 8, (480, 640)), 0, 65535).astype(np.uint16) for _ in range(4)]
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    out.mkdir(parents=True, exist_ok=True)
    variants = {"thread": ("thread", 0), "process": ("process", 0), "process_nice10": ("process", 10)}
    chosen = {
        "both": ["thread", "process"],
        "all": ["thread", "process", "process_nice10"],
        "nice": ["process", "process_nice10"],
    }
    backends = chosen.get(args.backend, [args.backend])

    if args.loop_priority == "fifo":
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(10))
    load_start = os.getloadavg()
    without: list[float] = []
    without_b: list[float] = []
    fresh = {"written": 0, "dropped": 0, "enqueued": 0, "rec_s": 0.0, "peak": 0, "cpu_s": 0.0}
    res_b: dict[str, dict[str, Any]] = {b: {**fresh, "lat": [], "lag": [], "call": []} for b in backends}
    blocks = max(1, round(args.seconds / args.block_s))
    block_s = args.seconds / blocks
    arms = ["without", *([] if args.no_aa else ["without_b"]), *backends]
    try:
        for k in range(blocks):
            for b in arms[k % len(arms) :] + arms[: k % len(arms)]:
                if b == "without":
                    without += asyncio.run(tick_loop(block_s, None, cams, tof))
                    continue
                if b == "without_b":
                    without_b += asyncio.run(tick_loop(block_s, None, cams, tof))
                    continue
                r = res_b[b]
                rec = Recorder(
                    out / b,
                    max_file_bytes=1024**3,
                    max_file_s=3600,
                    disk_budget_bytes=50 * 1024**3,
                    queue_size=args.queue_size,
                    frames_compression=args.compression,
                    metadata={"bench": "recorder"},
                    backend=variants[b][0],
                    writer_nice=variants[b][1],
                )
                proc = getattr(rec._backend, "proc", None)
                c0 = cpu_s(proc.pid) if proc is not None else time.process_time()
                t0 = time.monotonic()
                r["lat"] += asyncio.run(tick_loop(block_s, rec, cams, tof, r["call"]))
                # writer CPU while recording (the thread backend's is this whole process's: loop included)
                r["cpu_s"] += (cpu_s(proc.pid) if proc is not None else time.process_time()) - c0
                mid = rec.stats()
                if mid["durable_log_time_ns"]:
                    r["lag"].append(round((time.time_ns() - mid["durable_log_time_ns"]) / 1e6, 1))
                st = rec.close()
                r["rec_s"] += time.monotonic() - t0  # includes draining the queue at close
                r["written"] += st["written_bytes"]
                r["dropped"] += st["dropped"]
                r["enqueued"] += st["enqueued"]
                r["peak"] = max(r["peak"], st["queue_peak"])
                shutil.rmtree(out / b, ignore_errors=True)  # keep the disk use of a long run bounded
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)

    def summary(v: list[float]) -> dict[str, float]:
        return {"p50": round(pct(v, 50), 3), "p99": round(pct(v, 99), 3), "max": round(max(v), 3), "ticks": len(v)}

    lat = {"without": summary(without)}
    if without_b:
        lat["without_b"] = summary(without_b)
    per: dict[str, dict[str, object]] = {}
    for b, r in res_b.items():
        lat[b] = summary(r["lat"])
        per[b] = {
            "written_MB": round(r["written"] / 1e6, 1),
            "written_MB_per_s": round(r["written"] / 1e6 / r["rec_s"], 2),
            "enqueued": r["enqueued"],
            "dropped": r["dropped"],
            "queue_peak_items": r["peak"],
            "durable_lag_ms_at_block_end": r["lag"],
            "added_p99_ms": round(pct(r["lat"], 99) - pct(without, 99), 3),
            "added_p50_ms": round(pct(r["lat"], 50) - pct(without, 50), 3),
            "caller_ms_per_frame_tick": {"p50": round(pct(r["call"], 50), 3), "p99": round(pct(r["call"], 99), 3)},
            "writer_cpu_cores": round(r["cpu_s"] / (len(r["lat"]) * TICK_S), 3),
        }
    res = {
        "bench": "recorder",
        "seconds_per_backend": args.seconds,
        "blocks": blocks,
        "compression": args.compression,
        "load": "3 x 1280x1024 mono8 @ 10 Hz, ToF 640x480 depth+IR @ 10 Hz, joints+plc @ 100 Hz",
        "raw_input_MB_per_s": round((3 * 1280 * 1024 + 2 * 640 * 480 * 2) * 10 / 1e6, 2),
        "loop_priority": args.loop_priority,
        "tick_lateness_ms": lat,
        "aa_p99_difference_ms": round(pct(without_b, 99) - pct(without, 99), 3) if without_b else None,
        "backends": per,
        "target": {"added_p99_ms": 5.0, "dropped": 0},
        "loadavg_at_start": load_start,
        "loadavg_at_end": os.getloadavg(),
        "note": "shared 2-core VM loaded by other sessions; compare columns within this run only",
    }
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
