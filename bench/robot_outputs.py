"""A cue pose's LED switching through the daemon's robot driver: one output after the other against a pattern's
switches together (`states.common.set_outputs`). Prints JSON.

Starts a UR emulator on a free loopback address and drives it through the child-process ur_rtde driver
(`drivers/robot/rtde_process.py`, the daemon's default), then times, interleaved in one process, the switches of
one cue sampling pose: the three binary-coded patterns of six LEDs and all off (`cellctl.vision.cues`), each
switch confirmed by the controller's state stream before the next pattern. Wall ms per pose:

    .venv/bin/python bench/robot_outputs.py --poses 20
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any

LEDS = (3, 4, 5, 6, 7, 8)  # config/sim.toml's robot.io.cue_led_do


def patterns() -> list[set[int]]:
    """The LEDs lit in each coded frame of a pose, then none."""
    from cellctl.vision.cues import frames_needed, lit_in_frame

    n = len(LEDS)
    return [{LEDS[k] for k in lit_in_frame(n, b)} for b in range(frames_needed(n))] + [set()]


async def one_by_one(robot: Any) -> None:
    """As `capture_cues` did: each switch awaited before the next."""
    lit: set[int] = set()
    for want in patterns():
        for do in sorted(lit - want):
            await robot.set_digital_out(do, False)
        for do in sorted(want - lit):
            await robot.set_digital_out(do, True)
        lit = want


async def together(robot: Any) -> None:
    """As `capture_cues` does now (`states.common.set_outputs`): a pattern's switches at once."""
    from types import SimpleNamespace

    from states.common import set_outputs

    ctx = SimpleNamespace(devices=SimpleNamespace(robot=robot))
    lit: set[int] = set()
    for want in patterns():
        await set_outputs(ctx, {**dict.fromkeys(lit - want, False), **dict.fromkeys(want - lit, True)})  # type: ignore[arg-type]
        lit = want


async def run(poses: int) -> dict[str, Any]:
    from cellctl.twin.ur_emulator_process import UrEmulatorProcess, free_loopback_host
    from drivers.robot.rtde_process import RtdeArmProcess

    emu = UrEmulatorProcess(host=free_loopback_host(), speed=1.0)
    emu.start()
    robot = RtdeArmProcess(emu.host)
    ways: dict[str, Callable[[Any], Awaitable[None]]] = {"one_by_one": one_by_one, "together": together}
    ms: dict[str, list[float]] = {k: [] for k in ways}
    try:
        await robot.connect()
        for i in range(poses):
            for name in sorted(ways, reverse=bool(i % 2)):  # interleaved, alternating which goes first
                t0 = time.monotonic()
                await ways[name](robot)
                ms[name].append((time.monotonic() - t0) * 1e3)
    finally:
        await robot.close()
        emu.stop()
    pats = patterns()
    return {
        "poses": poses,
        "switches_per_pose": sum(len(a ^ b) for a, b in zip([set(), *pats], pats, strict=False)),
        **{k: {"median_ms": round(statistics.median(v), 1), "max_ms": round(max(v), 1)} for k, v in ms.items() if v},
        "load": [round(x, 2) for x in os.getloadavg()],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=20, help="poses per way")
    args = ap.parse_args()
    json.dump(asyncio.run(run(args.poses)), sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
