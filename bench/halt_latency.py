"""Halt latency: PLC HALT set to robot stop command received by the controller, over many trials (issue 9).

The twin (its own process: the UR emulator, the renderers, ...; the PLC simulator in a child process of its own)
and the production daemon (`cellctl run`, its own process: ur_rtde cannot share a process with the emulator) run
on a free loopback address. Each trial waits until the cell runs and the arm moves, presses HALT on the simulated
PLC panel, and reads back from the twin when the first stop command after it reached the controller.

What exactly is timed, on which clock (CLOCK_MONOTONIC, system-wide, so stamps from different processes compare):
- start: HALT set. Stamped in the PLC simulator's process immediately before it sets the bit; its register image
  is evaluated on every read, so any read from then on sees HALT (errs long by the stamp-to-set microseconds).
- end: the stop command sent, as the controller receives it: the kernel's receive timestamp (SO_TIMESTAMPNS) of
  the RTDE packet that writes the stop id (stopJ/stopL/...) into the command register, or for the dashboard
  `stop` the time its line was read. On loopback, "received by the kernel" is "sent" plus microseconds. The
  emulator's own thread may decode the packet later (its process renders); that delay is the twin's, reported
  apart (`emulator_decode_delay_ms`) together with the latency by the decode stamp (`latency_by_decode_ms`, an
  upper bound).
Then HALT is released, RESET pressed, and the next trial waits for motion again. Prints one JSON object: median,
p95, p99, max (ms), trials without a stop, fault codes.

    .venv/bin/python bench/halt_latency.py --trials 100 --speed 1 --out runs/bench-halt

Target (issue 9): p99 at most 25 ms. The figure includes the PLC poll period (the daemon reads the PLC every
`plc.poll_period_s`, 10 ms in config/sim.toml), the daemon's reaction and the ur_rtde stop call to the wire.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.daemon import MOTION_STATES
from cellctl.fsm import State
from cellctl.sim import REPO_CONFIG, SimError, TwinControl, _read_endpoints, _stop, derive_config
from cellctl.twin.ur_emulator_process import free_loopback_host

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = REPO / "config" / "scenarios" / "default.toml"
TARGET_P99_MS = 25.0
RESET_GAP_S = 0.35  # the PLC simulator's RESET pulse (0.2 s) plus a few daemon polls
MOVING_QD_RPS = 0.02  # the arm counts as moving above this joint speed

# `cellctl twin` with every port free and no shared PTU symlink, so that it runs beside other engineers' twins.
_TWIN_MAIN = (
    "import sys; from cellctl.twin.process import twin_command; "
    "sys.exit(twin_command(sys.argv[1], float(sys.argv[2]), host=sys.argv[3], plc_port=0, frames_port=0, "
    "ptu_link=None))"
)


class HaltRig:
    """Twin and daemon as two processes on one loopback address, and the operator's control channel.

    Args:
        out: directory for logs, the derived config, state and recordings.
        scenario: twin scenario TOML.
        speed: twin time scale.
        startup_timeout_s: bound on the twin's start-up (renderer warm-up under load).

    Raises:
        SimError: the twin or the daemon did not start.
    """

    def __init__(
        self,
        out: Path,
        scenario: Path = DEFAULT_SCENARIO,
        speed: float = 1.0,
        startup_timeout_s: float = 120.0,
        watch_nice: int | None = None,
        robot_in_process: bool = False,
    ) -> None:
        self.out = out
        self.watch_nice = watch_nice
        self.robot_in_process = robot_in_process
        self.scenario = scenario
        self.speed = speed
        self.startup_timeout_s = startup_timeout_s
        self.host = ""
        self.twin: subprocess.Popen[str] | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self.control: TwinControl | None = None
        self._logs: list[Any] = []
        self._last_reset_t = -1e9

    def __enter__(self) -> HaltRig:
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.host = free_loopback_host()
        twin_log = (self.out / "twin.log").open("w")
        daemon_log = (self.out / "daemon.log").open("w")
        self._logs += [twin_log, daemon_log]
        self.twin = subprocess.Popen(
            [sys.executable, "-c", _TWIN_MAIN, str(self.scenario), str(self.speed), self.host],
            stdout=subprocess.PIPE,
            stderr=twin_log,
            text=True,
            env=env,
            cwd=REPO,
        )
        endpoints = _read_endpoints(self.twin, self.startup_timeout_s)
        (self.out / "endpoints.json").write_text(json.dumps(endpoints, indent=1))
        cfg = derive_config(REPO_CONFIG, endpoints, self.out)
        if self.watch_nice is not None or self.robot_in_process:
            import tomllib

            import tomli_w

            data = tomllib.loads(cfg.read_text())
            if self.watch_nice is not None:
                data.setdefault("plc", {})["halt_watch_nice"] = self.watch_nice
            if self.robot_in_process:
                data.setdefault("robot", {})["client_process"] = False
            cfg.write_text(tomli_w.dumps(data))
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "cellctl", "run", "--config", str(cfg)],
            stdout=daemon_log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=REPO,
        )
        self.control = TwinControl(endpoints["frames"]["host"], int(endpoints["frames"]["port"]))

    def close(self) -> None:
        """Stop the daemon, then the twin (SIGTERM, bounded)."""
        _stop(self.daemon)
        if self.control is not None:
            self.control.close()
            self.control = None
        _stop(self.twin)
        for f in self._logs:
            f.close()
        self._logs.clear()

    # --- operator -------------------------------------------------------------------------------------------

    def _ctl(self) -> TwinControl:
        if self.control is None:
            raise SimError("the rig is not running")
        if self.daemon is not None and self.daemon.poll() is not None:
            raise SimError(f"the daemon exited with code {self.daemon.returncode} (see {self.out}/daemon.log)")
        return self.control

    def status(self) -> dict[str, Any]:
        """What the simulated PLC sees of the cell."""
        return self._ctl().status()

    def ur(self) -> dict[str, Any]:
        """The UR emulator's stop commands and motion (the twin's `ur_events` control action)."""
        return dict(self._ctl().request({"op": "control", "action": "ur_events"})["ur_events"])

    def press(self, action: str) -> dict[str, Any]:
        """Press a panel button; the reply carries the press time (`pressed_mono_ns`, `pressed_wall_ns`).

        RESET is a pulse on the PLC: a press while the previous pulse is still high would only lengthen it (no
        new rising edge for the daemon), so a RESET waits until the previous one has ended and been polled.
        """
        if action == "reset":
            time.sleep(max(0.0, self._last_reset_t + RESET_GAP_S - time.monotonic()))
            self._last_reset_t = time.monotonic()
        return self._ctl().panel(action)

    def wait_state(self, states: set[int], timeout_s: float, poll_s: float = 0.05) -> dict[str, Any]:
        """Poll until the PLC's state code is one of `states`; the last status.

        Raises:
            TimeoutError: not within `timeout_s`.
        """
        deadline = time.monotonic() + timeout_s
        st = self.status()
        while int(st["state_code"]) not in states:
            if time.monotonic() > deadline:
                raise TimeoutError(f"cell state {st['state_code']} not in {sorted(states)} within {timeout_s} s")
            time.sleep(poll_s)
            st = self.status()
        return st

    def wait_moving(self, timeout_s: float, poll_s: float = 0.02) -> tuple[dict[str, Any], dict[str, Any]]:
        """Poll until the cell is in a motion state and the arm moves; (status, ur_events).

        Raises:
            TimeoutError: not within `timeout_s`.
        """
        motion = {int(s) for s in MOTION_STATES}
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if int(st["state_code"]) in motion:
                ur = self.ur()
                if ur["moving"] and ur["qd_max_rps"] > MOVING_QD_RPS:
                    return st, ur
            if time.monotonic() > deadline:
                raise TimeoutError(f"the arm did not move within {timeout_s} s (state {st['state_code']})")
            time.sleep(poll_s)

    def wait_still(self, timeout_s: float, poll_s: float = 0.02) -> dict[str, Any]:
        """Poll until the emulator reports no motion and zero joint speed; the last ur_events.

        Raises:
            TimeoutError: not within `timeout_s`.
        """
        deadline = time.monotonic() + timeout_s
        ur = self.ur()
        while ur["moving"] or ur["qd_max_rps"] > 1e-4:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the arm still moves after {timeout_s} s: {ur['qd_max_rps']:.4f} rad/s")
            time.sleep(poll_s)
            ur = self.ur()
        return ur

    def first_stop_after(self, t_mono_ns: int, timeout_s: float, poll_s: float = 0.005) -> dict[str, Any] | None:
        """The first stop command the emulator received at or after `t_mono_ns`, or None within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            ur = self.ur()
            stops = [s for s in ur["stops"] if int(s["mono_ns"]) >= t_mono_ns]
            if stops:
                return {**min(stops, key=lambda s: int(s["mono_ns"])), "handled": ur.get("stops_handled", [])}
            if time.monotonic() > deadline:
                return None
            time.sleep(poll_s)


def _reset(rig: HaltRig, errors: list[str], trial: int, attempts: int = 3) -> None:
    """Press RESET until the cell leaves fault (a reset may be refused while a stop is still settling)."""
    for k in range(attempts):
        rig.press("reset")
        with contextlib.suppress(TimeoutError):
            rig.wait_state({int(s) for s in State if s is not State.FAULT}, 5.0)
            if k:
                errors.append(f"trial {trial}: the cell left fault only after {k + 1} resets")
            return
        # Still (or again) in fault: say which fault the cell reports before pressing again.
        errors.append(f"trial {trial}: in fault {rig.status()['fault_code']} 5 s after reset {k + 1}")
    errors.append(f"trial {trial}: the cell stayed in fault after {attempts} resets")


def _wait_motion(rig: HaltRig, errors: list[str], trial: int, timeout_s: float) -> dict[str, Any]:
    """Wait until the arm moves in a motion state; a fault of the cell's own on the way (not our HALT) is
    recorded and reset, as the operator would, instead of ending the bench."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            st, _ = rig.wait_moving(min(5.0, max(0.1, deadline - time.monotonic())))
            return st
        except TimeoutError:
            st = rig.status()
            if time.monotonic() > deadline:
                raise
            if int(st["state_code"]) == State.FAULT:
                errors.append(f"trial {trial}: fault {st['fault_code']} before the halt (reset)")
                _reset(rig, errors, trial)
            elif int(st["state_code"]) == State.IDLE:
                errors.append(f"trial {trial}: cell idle before the halt (start)")
                rig.press("start")


def run_trials(
    rig: HaltRig, trials: int, seed: int = 0, move_timeout_s: float = 60.0, dwell_s: float = 6.0
) -> dict[str, Any]:
    """Start the cell, then `trials` halts during motion; the JSON figure."""
    rng = random.Random(seed)
    rig.wait_state({int(State.IDLE)}, rig.startup_timeout_s)
    rig.press("start")
    latencies_ms: list[float] = []
    decode_ms: list[float] = []  # press -> the emulator's thread decoded the stop (upper bound)
    decode_delay_ms: list[float] = []  # kernel receive -> decoded: the twin's own delay
    pairs: list[tuple[int, int]] = []  # (pressed, stop arrived) monotonic ns, for the split below
    no_stop = 0
    fault_codes: Counter[int] = Counter()
    states: Counter[str] = Counter()
    kinds: Counter[str] = Counter()
    errors: list[str] = []
    for i in range(trials):
        _wait_motion(rig, errors, i, move_timeout_s)
        # Let the cell run on for a while (later states: sampling with the vision at work), then press during a
        # motion at a random phase of the daemon's PLC poll.
        time.sleep(rng.uniform(0.0, dwell_s))
        st = _wait_motion(rig, errors, i, move_timeout_s)
        time.sleep(rng.uniform(0.0, 0.03))
        pressed = rig.press("halt")
        states[State(int(st["state_code"])).label] += 1
        stop = rig.first_stop_after(int(pressed["pressed_mono_ns"]), timeout_s=2.0)
        if stop is None:
            no_stop += 1
        else:
            latencies_ms.append((int(stop["mono_ns"]) - int(pressed["pressed_mono_ns"])) / 1e6)
            pairs.append((int(pressed["pressed_mono_ns"]), int(stop["mono_ns"])))
            kinds[str(stop["what"])] += 1
            handled = [h for h in stop.get("handled", []) if int(h["arrived_mono_ns"]) == int(stop["mono_ns"])]
            if handled:
                decode_ms.append((int(handled[0]["handled_mono_ns"]) - int(pressed["pressed_mono_ns"])) / 1e6)
                decode_delay_ms.append((int(handled[0]["handled_mono_ns"]) - int(stop["mono_ns"])) / 1e6)
        try:
            st = rig.wait_state({int(State.FAULT)}, 10.0)
            fault_codes[int(st["fault_code"])] += 1
        except TimeoutError as exc:
            errors.append(f"trial {i}: {exc}")
        rig.press("release_halt")
        time.sleep(0.05)
        _reset(rig, errors, i)
    lat = np.asarray(latencies_ms, dtype=float)

    def q(p: float) -> float | None:
        return round(float(np.percentile(lat, p)), 3) if lat.size else None

    return {
        "trials": trials,
        "stopped": int(lat.size),
        "no_stop": no_stop,
        "latency_ms": {
            "median": q(50),
            "p95": q(95),
            "p99": q(99),
            "max": round(float(lat.max()), 3) if lat.size else None,
            "min": round(float(lat.min()), 3) if lat.size else None,
            "mean": round(float(lat.mean()), 3) if lat.size else None,
        },
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": bool(lat.size == trials and q(99) is not None and q(99) <= TARGET_P99_MS),  # type: ignore[operator]
        "latency_by_decode_ms": _stats_ms(decode_ms),
        "emulator_decode_delay_ms": _stats_ms(decode_delay_ms),
        "fault_codes": {str(k): v for k, v in sorted(fault_codes.items())},
        "state_at_halt": dict(states),
        "stop_command": dict(kinds),
        "dwell_s": dwell_s,
        "errors": errors,
        "split": _split(rig.out / "daemon.log", pairs),
        "latencies_ms": [round(x, 3) for x in latencies_ms],
    }


def _split(daemon_log: Path, pairs: list[tuple[int, int]]) -> dict[str, Any]:
    """Where the time goes, from the daemon's HALT-watch log lines (CLOCK_MONOTONIC is system-wide, so the twin's
    and the daemon's stamps compare): press -> the watch thread has the sample (PLC side, poll phase, thread
    wake-up), and watch -> stop arrived at the controller (GIL, ur_rtde, the emulator's receive thread)."""
    seen: list[dict[str, Any]] = []
    with contextlib.suppress(OSError):
        for line in daemon_log.read_text().splitlines():
            if "stop sent from the HALT watch" in line:
                with contextlib.suppress(ValueError, KeyError):
                    seen.append(json.loads(line[line.index("{") :]))
    detect: list[float] = []
    send: list[float] = []
    to_request: list[float] = []  # press -> the watch sent the read that saw it: poll phase + thread stalls
    rtt: list[float] = []  # that read's round trip: the twin's PLC server, then the thread getting the GIL back
    gap: list[float] = []  # that read's distance from the previous one (2 ms unless the thread was held up)
    waited: list[float] = []  # the reply in the kernel's buffer before the thread ran: the cell's own stall
    for pressed, arrived in pairs:
        mine = [e for e in seen if pressed <= int(e["seen_mono_ns"]) <= pressed + 2_000_000_000]
        if not mine:
            continue
        e = mine[0]
        detect.append((int(e["seen_mono_ns"]) - pressed) / 1e6)
        send.append((arrived - int(e["seen_mono_ns"])) / 1e6)
        poll = e.get("poll_mono_ns") or {}
        if poll:
            to_request.append((int(poll["request"]) - pressed) / 1e6)
            rtt.append((int(poll["reply"]) - int(poll["request"])) / 1e6)
            if int(poll["previous_request"]):
                gap.append((int(poll["request"]) - int(poll["previous_request"])) / 1e6)
            if int(poll.get("kernel_wait", -1)) >= 0:
                waited.append(int(poll["kernel_wait"]) / 1e6)
    last = (seen[-1].get("poll_mono_ns") or {}) if seen else {}
    return {
        # the watch's own counters over the whole run (compiled engine): how often its 2 ms poll was held up (the
        # OS did not run the thread, or the twin's PLC answered late: `max_rtt`, `rtts_over_10ms`)
        "watch_counters": {
            k: (round(int(last[k]) / 1e6, 2) if k.startswith("max") else int(last[k]))
            for k in ("polls", "gaps_over_10ms", "gaps_over_25ms", "max_gap", "rtts_over_10ms", "max_rtt")
            if k in last
        },
        "stops_from_watch": len(detect),
        "press_to_watch_ms": _stats_ms(detect),
        "watch_to_arrival_ms": _stats_ms(send),
        "press_to_request_ms": _stats_ms(to_request),
        "request_rtt_ms": _stats_ms(rtt),
        "poll_gap_ms": _stats_ms(gap),
        "reply_waited_in_kernel_ms": _stats_ms(waited),
    }


def _stats_ms(values: list[float]) -> dict[str, float | int | None]:
    v = np.asarray(values, dtype=float)
    if not v.size:
        return {"n": 0, "median": None, "p95": None, "p99": None, "max": None}
    return {
        "n": int(v.size),
        "median": round(float(np.median(v)), 3),
        "p95": round(float(np.percentile(v, 95)), 3),
        "p99": round(float(np.percentile(v, 99)), 3),
        "max": round(float(v.max()), 3),
    }


async def plc_detect_ms(trials: int, poll_period_s: float, seed: int = 0) -> list[float]:
    """PLC HALT set to the driver's poll task handing a HALT sample to its subscribers (the daemon's entry point).

    The real `ModbusCellPlc` against a `PlcSimulator` in this process, with the daemon's poll period.
    """
    from cellctl.twin.plc_sim import PlcSimulator
    from drivers.plc.modbus import ModbusCellPlc

    rng = random.Random(seed)
    sim = PlcSimulator(host="127.0.0.1", port=0, pallet_present=True)
    sim.start()
    plc = ModbusCellPlc(
        "127.0.0.1", sim.port, poll_period_s=poll_period_s, heartbeat_timeout_s=2.0, request_timeout_s=1.0
    )
    seen: dict[str, Any] = {"want": None, "t_ns": 0}
    event = asyncio.Event()

    def on_sample(sample: Any) -> None:
        if seen["want"] is not None and bool(sample.halt) == seen["want"]:
            seen["t_ns"] = time.monotonic_ns()
            seen["want"] = None
            event.set()

    out: list[float] = []
    try:
        await plc.start()
        plc.subscribe(on_sample)
        await asyncio.sleep(0.5)
        for _ in range(trials):
            await asyncio.sleep(rng.uniform(0.02, 0.05))
            event.clear()
            seen["want"] = True
            t0 = time.monotonic_ns()
            sim.press_halt()
            async with asyncio.timeout(2.0):
                await event.wait()
            out.append((seen["t_ns"] - t0) / 1e6)
            event.clear()
            seen["want"] = False
            sim.release_halt()
            async with asyncio.timeout(2.0):
                await event.wait()
    finally:
        await plc.stop()
        sim.stop()
    return out


async def stop_call_ms(trials: int, seed: int = 0) -> list[float]:
    """`RtdeRobotArm.stop()` called from the event loop to the emulator receiving the stop command (ur_rtde's
    stopJ through the driver's executor), against an emulator in its own process, the arm moving."""
    from cellctl.twin.ur_emulator import HOME_Q
    from cellctl.twin.ur_emulator_process import UrEmulatorProcess
    from drivers.robot.rtde import RtdeRobotArm

    rng = random.Random(seed)
    emu = UrEmulatorProcess(host=free_loopback_host(), speed=1.0)
    emu.start()
    arm = RtdeRobotArm(emu.host)
    out: list[float] = []
    try:
        await arm.connect()
        home = np.asarray(HOME_Q, dtype=float)
        for i in range(trials):
            target = home + (0.4 if i % 2 == 0 else -0.4) * np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            move = asyncio.create_task(arm.move_joints(target, speed_rps=0.5, accel_rps2=2.0))
            await asyncio.sleep(0.25 + rng.uniform(0.0, 0.05))
            t0 = time.monotonic_ns()
            await arm.stop(decel_rps2=10.0)
            stops = [s for s in emu.get("stop_commands") if int(s[1]) >= t0]
            if stops:
                out.append((int(stops[0][1]) - t0) / 1e6)
            with contextlib.suppress(Exception):
                await move
    finally:
        with contextlib.suppress(Exception):
            await arm.close()
        emu.stop()
    return out


def os_wakeup_ms(samples: int = 2000, sleep_s: float = 0.001) -> list[float]:
    """How late a thread wakes from a 1 ms sleep on this machine (scheduling delay under the current load)."""
    out = []
    for _ in range(samples):
        t0 = time.monotonic_ns()
        time.sleep(sleep_s)
        out.append((time.monotonic_ns() - t0) / 1e6 - sleep_s * 1e3)
    return out


def parts(trials: int, seed: int) -> dict[str, Any]:
    """The two ends of the path measured apart: PLC poll detection and the stop call to the wire; and how late
    the OS wakes a sleeping thread here (every hop of the path is such a wake-up)."""
    period = _plc_poll_period_s() or 0.010
    detect = asyncio.run(plc_detect_ms(trials, period, seed))
    stop = asyncio.run(stop_call_ms(trials, seed))
    wake = os_wakeup_ms()
    return {
        "plc_poll_period_s": period,
        "plc_detect_ms": _stats_ms(detect),
        "stop_call_ms": _stats_ms(stop),
        "os_wakeup_late_ms": _stats_ms(wake),
        "plc_detect_raw_ms": [round(x, 2) for x in detect],
        "stop_call_raw_ms": [round(x, 2) for x in stop],
        "note": "full latency minus these two is the daemon's own reaction (task scheduling, event-loop load)",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--speed", type=float, default=1.0, help="twin time scale (the latency is wall time)")
    ap.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench-halt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dwell-s", type=float, default=6.0, help="the cell runs up to this long before each halt")
    ap.add_argument("--parts", action="store_true", help="measure the PLC detection and the stop call apart")
    ap.add_argument(
        "--watch-nice",
        type=int,
        default=None,
        help="override plc.halt_watch_nice of the config (0: the HALT watch thread at normal priority)",
    )
    ap.add_argument(
        "--robot-in-process",
        action="store_true",
        help="ur_rtde in the daemon's own process (robot.client_process = false) instead of its child process",
    )
    args = ap.parse_args()
    t0 = time.monotonic()
    load_before = os.getloadavg()
    if args.parts:
        result = parts(args.trials, args.seed)
        result.update(
            command=" ".join([".venv/bin/python", "bench/halt_latency.py", *sys.argv[1:]]),
            wall_s=round(time.monotonic() - t0, 1),
            loadavg_before=[round(x, 2) for x in load_before],
            loadavg_after=[round(x, 2) for x in os.getloadavg()],
        )
        print(json.dumps(result))
        return 0
    with HaltRig(
        args.out, args.scenario, args.speed, watch_nice=args.watch_nice, robot_in_process=args.robot_in_process
    ) as rig:
        result = run_trials(rig, args.trials, args.seed, dwell_s=args.dwell_s)
        result["host"] = rig.host
    result.update(
        command=" ".join([".venv/bin/python", "bench/halt_latency.py", *sys.argv[1:]]),
        speed=args.speed,
        scenario=str(args.scenario),
        plc_poll_period_s=_plc_poll_period_s(),
        halt_watch_nice=args.watch_nice if args.watch_nice is not None else _config_value("halt_watch_nice"),
        robot_client_process=not args.robot_in_process,
        bench_nice=os.nice(0),
        wall_s=round(time.monotonic() - t0, 1),
        loadavg_before=[round(x, 2) for x in load_before],
        loadavg_after=[round(x, 2) for x in os.getloadavg()],
        cpus=os.cpu_count(),
    )
    print(json.dumps(result))
    return 0


def _plc_poll_period_s() -> float | None:
    value = _config_value("poll_period_s")
    return None if value is None else float(value)


def _config_value(key: str) -> Any:
    """A `[plc]` value of the repository's sim config (None when absent)."""
    import tomllib

    with contextlib.suppress(Exception):
        return tomllib.loads(REPO_CONFIG.read_text())["plc"][key]
    return None


if __name__ == "__main__":
    sys.exit(main())
