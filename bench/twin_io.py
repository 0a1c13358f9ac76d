"""Twin device I/O overheads: frame server round trip (1280x1024 mono8, 640x480 ToF) and PTU command latency.

Synthetic renderers (a fixed image), so this measures the protocol and transport only, not rendering.
Prints one JSON object. Usage: `.venv/bin/python bench/twin_io.py [--n 50]`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.twin.frames import DepthData, FrameData, FrameServer
from cellctl.twin.ptu_sim import PtuSimulator
from drivers.camera.frame_client import FrameServerCamera
from drivers.ptu.serial import FlirPanTilt
from drivers.tof.frame_client import FrameServerTof


def stats_ms(samples: list[float]) -> dict[str, float]:
    s = sorted(samples)
    return {
        "median_ms": round(statistics.median(s) * 1e3, 3),
        "p95_ms": round(s[min(len(s) - 1, int(0.95 * len(s)))] * 1e3, 3),
        "n": len(s),
    }


async def bench_frames(n: int) -> dict[str, object]:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1024, 1280), dtype=np.uint8)
    depth = rng.integers(0, 65535, (480, 640), dtype=np.uint16)
    renderers = {
        "cam0": lambda seq: FrameData(img),
        "tof": lambda seq: DepthData(depth, depth, (525, 525, 319.5, 239.5)),
    }
    with FrameServer(renderers, exposure_s=0.0) as srv:
        cam = FrameServerCamera(*srv.address, "cam0")
        tof = FrameServerTof(*srv.address)
        try:
            await cam.capture(5.0)
            cam_t, tof_t = [], []
            for _ in range(n):
                t = time.perf_counter()
                await cam.capture(5.0)
                cam_t.append(time.perf_counter() - t)
                t = time.perf_counter()
                await tof.capture(5.0)
                tof_t.append(time.perf_counter() - t)
        finally:
            await cam.close()
            await tof.close()
    cam_s = stats_ms(cam_t)
    cam_s["MB_per_s"] = round(img.nbytes / statistics.median(cam_t) / 1e6, 1)
    return {"camera_1280x1024_mono8": cam_s, "tof_640x480_depth_ir": stats_ms(tof_t)}


async def bench_ptu(n: int) -> dict[str, object]:
    with PtuSimulator(speed=1000.0) as sim:
        async with FlirPanTilt(sim.device_path) as ptu:
            q = []
            for _ in range(n):
                t = time.perf_counter()
                await ptu.position()  # two commands (PP, TP)
                q.append(time.perf_counter() - t)
            m = []
            for i in range(n):
                t = time.perf_counter()
                await ptu.move_to(0.01 * (i % 2), 0.0, timeout_s=5.0)  # PP, TP, A; motion ~0 s at speed 1000
                m.append(time.perf_counter() - t)
    return {"ptu_position_query": stats_ms(q), "ptu_move_to_fast": stats_ms(m)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=50)
    args = ap.parse_args()
    out = {"bench": "twin_io", **asyncio.run(bench_frames(args.n)), **asyncio.run(bench_ptu(args.n))}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
