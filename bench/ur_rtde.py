"""Benchmark: the UR emulator as the real ur_rtde client sees it, and the RtdeRobotArm driver on top.

Prints JSON: the stream rate a RTDEReceiveInterface sees over 10 s (median and min Hz of 1 s windows, counted as
distinct controller timestamps), the exact packet rate of a raw RTDE socket client, and the round-trip time of a
tiny synchronous moveJ (median, p95, ms). The emulator runs in its own process (speed 1) on a free loopback
address. Run: `.venv/bin/python bench/ur_rtde.py [--seconds 10] [--moves 50]`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import statistics
import struct
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cellctl.csm.kinematics import dh_for
from cellctl.twin.ur_emulator import HOME_Q
from cellctl.twin.ur_emulator_motion import joint_move_duration_s
from cellctl.twin.ur_emulator_process import UrEmulatorProcess, free_loopback_host


def _recv(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return buf


def raw_packet_rate(host: str, seconds: float, out: dict[str, float]) -> None:
    """Count every data package of a minimal RTDE client (timestamp only, 500 Hz)."""
    s = socket.create_connection((host, 30004), timeout=5.0)
    try:
        for ptype, payload in ((b"V", struct.pack(">H", 2)), (b"O", struct.pack(">d", 500.0) + b"timestamp,")):
            s.sendall(struct.pack(">HB", 3 + len(payload), ptype[0]) + payload)
            size, _ = struct.unpack(">HB", _recv(s, 3))
            _recv(s, size - 3)
        s.sendall(struct.pack(">HB", 3, ord("S")))
        _recv(s, 4)
        n, gaps, last = 0, [], None
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            size, t = struct.unpack(">HB", _recv(s, 3))
            _recv(s, size - 3)
            if t == ord("U"):
                now = time.monotonic()
                if last is not None:
                    gaps.append(now - last)
                last = now
                n += 1
        out["raw_client_hz"] = n / seconds
        out["raw_client_max_gap_ms"] = 1000 * max(gaps)
    finally:
        s.close()


async def driver_loop_stalls(host: str) -> dict[str, float]:
    """Worst event-loop stall while RtdeRobotArm connects, moves, stops and closes (ur_rtde keeps the GIL in
    its constructors and disconnects), and the wall time stop() takes to bring a moving arm to rest."""
    import asyncio

    import numpy as np

    from drivers.robot.rtde import RtdeRobotArm

    worst = {"v": 0.0}
    running = True

    async def ticker() -> None:
        last = time.perf_counter()
        while running:
            await asyncio.sleep(0.001)
            now = time.perf_counter()
            worst["v"] = max(worst["v"], now - last)
            last = now

    async def phase(coro) -> float:  # type: ignore[no-untyped-def]
        worst["v"] = 0.0
        await coro
        return 1000 * worst["v"]

    task = asyncio.create_task(ticker())
    arm = RtdeRobotArm(host)
    out = {"connect_stall_ms": await phase(arm.connect())}
    q1 = np.asarray(HOME_Q) + 0.5
    out["move_stall_ms"] = await phase(arm.move_joints(q1, speed_rps=1.0, accel_rps2=2.0))
    move = asyncio.create_task(arm.move_joints(np.asarray(HOME_Q), speed_rps=1.0, accel_rps2=2.0))
    await asyncio.sleep(0.3)
    t0 = time.perf_counter()
    out["stop_stall_ms"] = await phase(arm.stop(decel_rps2=10.0))
    out["stop_to_rest_ms"] = 1000 * (time.perf_counter() - t0)
    with contextlib.suppress(Exception):
        await move
    out["close_stall_ms"] = await phase(arm.close())
    running = False
    await task
    return {k: round(v, 1) for k, v in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--moves", type=int, default=50)
    args = ap.parse_args()

    import rtde_control
    import rtde_receive

    emu = UrEmulatorProcess(host=free_loopback_host(), speed=1.0)
    emu.start()
    try:
        r = rtde_receive.RTDEReceiveInterface(emu.host)
        raw: dict[str, float] = {}
        t_raw = threading.Thread(target=raw_packet_rate, args=(emu.host, args.seconds, raw))
        t_raw.start()
        windows: list[float] = []
        last_ts = r.getTimestamp()
        for _ in range(int(args.seconds)):
            distinct = 0
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                ts = r.getTimestamp()
                if ts != last_ts:
                    distinct += 1
                    last_ts = ts
                time.sleep(0.0002)
            windows.append(distinct)
        t_raw.join()

        c = rtde_control.RTDEControlInterface(emu.host)
        q = list(HOME_Q)
        rtts: list[float] = []
        for k in range(args.moves):
            q[5] = HOME_Q[5] + (1e-3 if k % 2 == 0 else 0.0)
            t0 = time.perf_counter()
            ok = c.moveJ(q, 1.05, 1.4)
            rtts.append(time.perf_counter() - t0)
            if not ok:
                raise RuntimeError("moveJ refused")
        c.disconnect()
        r.disconnect()
        stalls = asyncio.run(driver_loop_stalls(emu.host))
    finally:
        emu.stop()
    rtts_ms = sorted(1000 * x for x in rtts)
    q1 = list(HOME_Q)
    q1[5] += 1e-3
    motion_ms = 1000 * joint_move_duration_s(HOME_Q, q1, 1.05, 1.4, dh_for("ur10e"))
    print(
        json.dumps(
            {
                "bench": "ur_rtde",
                "seconds": args.seconds,
                "receive_interface_median_hz": statistics.median(windows),
                "receive_interface_min_hz": min(windows),
                **{k: round(v, 2) for k, v in raw.items()},
                "tiny_movej_rtt_ms": {
                    "median": round(statistics.median(rtts_ms), 2),
                    "p95": round(rtts_ms[int(0.95 * (len(rtts_ms) - 1))], 2),
                    "n": len(rtts_ms),
                    "motion_ms": round(motion_ms, 2),
                    "median_overhead_ms": round(statistics.median(rtts_ms) - motion_ms, 2),
                },
                "driver": stalls,
                "load_avg_1min": os.getloadavg()[0],
                "cpus": os.cpu_count(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
