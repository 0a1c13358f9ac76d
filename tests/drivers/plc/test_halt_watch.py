"""`HaltWatch` (HALT and SAFETY_OK on their own poll and thread) against the PLC simulator over Modbus TCP.

Waits are bounded; no latency is asserted (that is `bench/halt_latency.py`'s job). Every test runs on both
engines: the compiled GIL-free loop and the pure-Python loop it replaced (the reference).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

import pytest

from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.halt_watch import ENGINES, HaltWatch, warm_up
from drivers.plc.registers import PlcCommand, RegisterMap


@pytest.fixture(scope="module", autouse=True)
def compiled() -> None:
    warm_up()  # compile (or load from the cache) before any wait is bounded


@pytest.fixture(params=ENGINES)
def engine(request: pytest.FixtureRequest) -> str:
    return str(request.param)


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


def test_halt_and_safety_trip_once_per_edge_from_the_watch_thread(engine: str) -> None:
    trips = Trips()
    with PlcSimulator(pallet_present=True) as sim:
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, trips, period_s=0.002, engine=engine)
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


def test_watch_survives_a_dropped_link_and_a_raising_callback(engine: str) -> None:
    calls: list[str] = []

    def on_trip(reason: str, timing: dict[str, int]) -> None:
        calls.append(reason)
        raise RuntimeError("caller bug")

    with PlcSimulator(pallet_present=True) as sim:
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, on_trip, period_s=0.002, engine=engine)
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
    with pytest.raises(ValueError, match="engine"):
        HaltWatch("127.0.0.1", 502, 1, RegisterMap(), lambda r, t: None, engine="c")


def test_raw_words_other_bits_and_a_modbus_exception(engine: str) -> None:
    # Other bits around HALT / SAFETY_OK change nothing; a register map the PLC does not serve (exception 2)
    # is a link error, retried, never a trip.
    trips = Trips()
    with PlcSimulator(pallet_present=True) as sim:
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, trips, period_s=0.002, engine=engine)
        watch.start()
        try:
            sim.poke(sim.registers.command, int(PlcCommand.START | PlcCommand.RESET) | 0xFF00)
            sim.poke(sim.registers.plc_status, 0xFFFF)
            polls = watch.polls
            assert _wait(lambda: watch.polls > polls + 20)
            assert trips.reasons() == []
            sim.poke(sim.registers.command, 0xFFFF)  # HALT among every other bit
            sim.poke(sim.registers.plc_status, 0xFFFE)  # SAFETY_OK alone low
            assert _wait(lambda: sorted(trips.reasons()) == ["halt", "safety_lost"])
        finally:
            watch.stop()
        bad = RegisterMap(command=900, plc_status=901, plc_heartbeat=902, recipe=903)
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, bad, trips, period_s=0.002, engine=engine)
        watch.start()
        try:
            assert _wait(lambda: watch.link_errors >= 2)
            assert watch.polls == 0 and sorted(trips.reasons()) == ["halt", "safety_lost"]
        finally:
            watch.stop()


def test_thread_nice_is_applied_to_the_watch_thread_only(engine: str) -> None:
    with PlcSimulator(pallet_present=True) as sim:
        names: list[int] = []

        def on_trip(reason: str, timing: dict[str, int]) -> None:
            names.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))

        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, on_trip, nice=os.nice(0) + 5, engine=engine)
        watch.start()
        try:
            sim.press_halt()
            assert _wait(lambda: bool(names))
            assert watch.nice_applied and names == [os.nice(0) + 5]  # a lower priority is always allowed
            assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == os.nice(0)  # not this thread
        finally:
            watch.stop()


def test_python_loop_watches_until_the_compiled_loop_is_loaded(monkeypatch: pytest.MonkeyPatch) -> None:
    # The first watch of a process starts on the Python loop while the compiled one loads, then hands over
    # without reporting a held HALT twice.
    from drivers.plc import halt_watch

    monkeypatch.setattr(halt_watch, "_kernel", None)
    trips = Trips()
    with PlcSimulator(pallet_present=True) as sim:
        sim.press_halt()
        watch = HaltWatch(sim.host, sim.port, sim.unit_id, sim.registers, trips, period_s=0.002)
        watch.start()
        try:
            assert _wait(lambda: trips.reasons() == ["halt"])
            assert _wait(lambda: halt_watch._kernel is not None and watch.max_gap_ns > 0)  # the compiled loop polls
            polls = watch.polls
            assert _wait(lambda: watch.polls > polls + 20)
            assert trips.reasons() == ["halt"]  # the held HALT was not a new edge for the compiled loop
            sim.release_halt()
            time.sleep(0.05)
            sim.press_halt()
            assert _wait(lambda: trips.reasons() == ["halt", "halt"])
        finally:
            watch.stop()
