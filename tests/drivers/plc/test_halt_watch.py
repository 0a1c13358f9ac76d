"""`HaltWatch` (HALT and SAFETY_OK on their own poll and thread) against the PLC simulator over Modbus TCP.

Waits are bounded; no latency is asserted (that is `bench/halt_latency.py`'s job).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import pytest

from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.halt_watch import HaltWatch
from drivers.plc.registers import RegisterMap


def _wait(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


class Trips:
    def __init__(self) -> None:
        self.seen: list[tuple[str, str]] = []
        self.lock = threading.Lock()

    def __call__(self, reason: str, timing: dict[str, int]) -> None:
        assert timing["previous_request"] <= timing["request"] <= timing["reply"]
        with self.lock:
            self.seen.append((reason, threading.current_thread().name))

    def reasons(self) -> list[str]:
        with self.lock:
            return [r for r, _ in self.seen]


def test_halt_and_safety_trip_once_per_edge_from_the_watch_thread() -> None:
    trips = Trips()
    with PlcSimulator(pallet_present=True) as sim:
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, trips, period_s=0.002)
        watch.start()
        try:
            assert _wait(lambda: watch.polls > 20)
            assert trips.reasons() == []  # SAFETY_OK closed, no HALT: nothing to report
            sim.press_halt()
            assert _wait(lambda: trips.reasons() == ["halt"])
            polls = watch.polls
            assert _wait(lambda: watch.polls > polls + 20)
            assert trips.reasons() == ["halt"]  # a held HALT is one trip, not one per poll
            sim.release_halt()
            sim.open_safety()
            assert _wait(lambda: trips.reasons() == ["halt", "safety_lost"])
            sim.close_safety()
            sim.press_halt()
            assert _wait(lambda: trips.reasons() == ["halt", "safety_lost", "halt"])
            assert all(name.startswith("plc-halt-watch") for _, name in trips.seen)
        finally:
            watch.stop()


def test_watch_survives_a_dropped_link_and_a_raising_callback() -> None:
    calls: list[str] = []

    def on_trip(reason: str, timing: dict[str, int]) -> None:
        calls.append(reason)
        raise RuntimeError("caller bug")

    with PlcSimulator(pallet_present=True) as sim:
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, on_trip, period_s=0.002)
        watch.start()
        try:
            assert _wait(lambda: watch.polls > 5)
            sim.drop_link(0.3)
            assert _wait(lambda: watch.link_errors > 0)
            polls = watch.polls
            assert _wait(lambda: watch.polls > polls + 5)  # reconnected by itself
            sim.press_halt()
            assert _wait(lambda: calls == ["halt"] and watch.callback_errors == 1)
            assert _wait(lambda: watch.polls > polls + 20)  # still polling after the callback raised
        finally:
            watch.stop()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        HaltWatch("127.0.0.1", 502, 1, RegisterMap(), lambda r, t: None, period_s=0.0)


def test_thread_nice_is_applied_to_the_watch_thread_only() -> None:
    with PlcSimulator(pallet_present=True) as sim:
        names: list[int] = []

        def on_trip(reason: str, timing: dict[str, int]) -> None:
            names.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))

        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, on_trip, nice=os.nice(0) + 5)
        watch.start()
        try:
            sim.press_halt()
            assert _wait(lambda: bool(names))
            assert watch.nice_applied and names == [os.nice(0) + 5]  # a lower priority is always allowed
            assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == os.nice(0)  # not this thread
        finally:
            watch.stop()
