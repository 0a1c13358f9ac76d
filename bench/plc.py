"""Benchmark: PLC poll round-trip time, poll-period jitter and HALT-to-callback latency on loopback.

Runs the twin's PlcSimulator in its own thread (like a PLC on the other end of a cable) and `ModbusCellPlc` in
this process's event loop. Prints one JSON object. Usage: `.venv/bin/python -m bench.plc [--seconds S]`.

- read_rtt_ms / write_rtt_ms: one Modbus request (read of the 4-word input block, write of the 6-word output
  block), from the driver's own timing.
- period_ms: interval between consecutive samples (target `poll_period_s`); jitter_ms = |period - target|.
- halt_latency_ms: from `press_halt()` on the simulator to the driver's subscriber seeing HALT (the daemon's
  robot stop comes after that); target p99 <= 25 ms including the robot stop.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import platform
import statistics
import time

from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.interface import PlcInputs
from drivers.plc.modbus import ModbusCellPlc


def _summary(values_s: list[float]) -> dict[str, float]:
    v = sorted(x * 1e3 for x in values_s)
    if not v:
        return {"n": 0}

    def p(q: float) -> float:
        return v[min(len(v) - 1, round(q * (len(v) - 1)))]

    return {
        "n": len(v),
        "median": round(statistics.median(v), 4),
        "p90": round(p(0.90), 4),
        "p99": round(p(0.99), 4),
        "max": round(v[-1], 4),
    }


async def run(seconds: float, period_s: float, halts: int) -> dict[str, object]:
    sim = PlcSimulator(pallet_present=True)
    sim.start()
    plc = ModbusCellPlc("127.0.0.1", sim.port, poll_period_s=period_s)
    stamps: list[float] = []
    read_rtt: list[float] = []
    write_rtt: list[float] = []
    halt_seen = asyncio.Event()

    def on_sample(s: PlcInputs) -> None:
        stamps.append(s.t_s)
        st = plc.stats()
        read_rtt.append(st.last_read_rtt_s)
        if st.cycles:
            write_rtt.append(st.last_write_rtt_s)
        if s.halt:
            halt_seen.set()

    plc.subscribe(on_sample)
    await plc.start()
    try:
        await asyncio.sleep(seconds)
        periods = [b - a for a, b in itertools.pairwise(stamps)]
        stats = plc.stats()

        latencies: list[float] = []
        for i in range(halts):
            await plc.wait_for(lambda s: not s.halt, 2.0)
            # Press at a random phase of the poll cycle, as an operator would.
            await asyncio.sleep(period_s * ((i * 0.37) % 1.0))
            halt_seen.clear()
            t0 = time.monotonic()
            sim.press_halt()
            async with asyncio.timeout(2.0):
                await halt_seen.wait()
            latencies.append(time.monotonic() - t0)
            sim.release_halt()
    finally:
        await plc.stop()
        sim.stop()
    return {
        "bench": "plc",
        "transport": "modbus-tcp loopback, pymodbus 3.16 async client vs PlcSimulator (pymodbus server, own thread)",
        "poll_period_ms": period_s * 1e3,
        "seconds": seconds,
        "cycles": stats.cycles,
        "overruns": stats.overruns,
        "read_rtt_ms": _summary(read_rtt),
        "write_rtt_ms": _summary(write_rtt),
        "period_ms": _summary(periods),
        "jitter_ms": _summary([abs(p - period_s) for p in periods]),
        "halt_latency_ms": _summary(latencies),
        "host": {"cpus": os.cpu_count(), "load1": round(os.getloadavg()[0], 2), "python": platform.python_version()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--period-ms", type=float, default=10.0)
    ap.add_argument("--halts", type=int, default=100)
    a = ap.parse_args(argv)
    print(json.dumps(asyncio.run(run(a.seconds, a.period_ms / 1e3, a.halts))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
