"""ModbusCellPlc against the twin's PlcSimulator over real Modbus TCP on loopback."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import AsyncIterator, Iterator

import pytest
from conftest import free_port

from cellctl.faults import CellFault, PlcHeartbeatStale, PlcLinkLost, PlcRegisterInvalid
from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.interface import CellPlc, PlcInputs
from drivers.plc.modbus import ModbusCellPlc
from drivers.plc.registers import CellStatus, PlcCommand, RegisterMap

FAST = dict(heartbeat_timeout_s=0.5, connect_timeout_s=0.5, reconnect_backoff_s=(0.05, 0.2))


class LinkLog:
    """Records link-state changes from the driver, with their monotonic time; awaitable."""

    def __init__(self) -> None:
        self.events: list[tuple[float, CellFault | None]] = []
        self._changed = asyncio.Event()

    def __call__(self, fault: CellFault | None) -> None:
        self.events.append((time.monotonic(), fault))
        self._changed.set()

    async def wait(self, pred, timeout_s: float = 5.0) -> tuple[float, CellFault | None]:
        async def loop() -> tuple[float, CellFault | None]:
            seen = 0
            while True:
                for ev in self.events[seen:]:
                    if pred(ev[1]):
                        return ev
                seen = len(self.events)
                self._changed.clear()
                await self._changed.wait()

        async with asyncio.timeout(timeout_s):
            return await loop()


@pytest.fixture
def sim() -> Iterator[PlcSimulator]:
    s = PlcSimulator(pallet_present=True, pulse_s=0.1)
    s.start()
    yield s
    s.stop()


@pytest.fixture
async def plc(sim: PlcSimulator) -> AsyncIterator[ModbusCellPlc]:
    p = ModbusCellPlc("127.0.0.1", sim.port, **FAST)
    await p.start()
    yield p
    await p.stop()


async def test_implements_the_protocol(plc: ModbusCellPlc) -> None:
    assert isinstance(plc, CellPlc)
    assert plc.link_ok()


async def test_inputs_decode_what_the_plc_presents(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    sim.set_recipe(4)
    sim.press_halt()
    s = await plc.wait_for(lambda s: s.halt and s.recipe == 4, 2.0)
    assert (s.start, s.cycle_stop, s.reset, s.halt) == (False, False, False, True)
    assert (s.safety_ok, s.pallet_present, s.outfeed_ready, s.new_pallet) == (True, True, True, False)
    assert s.commands == PlcCommand.HALT
    sim.release_halt()
    sim.open_safety()
    s = await plc.wait_for(lambda s: not s.safety_ok, 2.0)
    assert not s.halt
    sim.remove_pallet()
    s = await plc.wait_for(lambda s: not s.pallet_present, 2.0)
    assert s.t_s <= time.monotonic()


async def test_outputs_reach_the_plc_with_a_counting_heartbeat(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    plc.set_outputs(state_code=7, fault_code=11, busy=True, at_home=True, groups_delivered=3, last_cycle_ms=41250)
    await sim.wait_until_async(lambda s: s.state_code() == 7, 2.0)
    out = sim.outputs()
    assert (out.state_code, out.fault_code, out.groups_delivered, out.last_cycle_ms) == (7, 11, 3, 41250)
    assert out.status == CellStatus.BUSY | CellStatus.AT_HOME
    assert sim.cell_outputs() == plc.outputs()
    hb = sim.cell_heartbeat()
    await sim.wait_until_async(lambda s: s.cell_heartbeat() != hb, 2.0)
    assert (sim.cell_heartbeat() - hb) % 65536 >= 1


async def test_set_outputs_checks_at_once(plc: ModbusCellPlc) -> None:
    with pytest.raises(TypeError, match="bogus"):
        plc.set_outputs(bogus=1)
    with pytest.raises(PlcRegisterInvalid, match=r"register 104 \(groups_delivered\) = -1"):
        plc.set_outputs(groups_delivered=-1)
    assert plc.outputs().groups_delivered == 0  # nothing changed by the refused call


async def test_short_reset_pulse_is_latched_until_consumed(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    sim.press_reset()
    await plc.wait_for(lambda s: s.reset, 2.0)
    s = await plc.wait_for(lambda s: not s.reset, 2.0)  # the pulse is over ...
    assert s.reset_edge  # ... and the edge is still there for a daemon that reads now
    assert plc.inputs().reset_edge
    assert plc.consume_reset_edge() is True
    assert plc.consume_reset_edge() is False
    assert not plc.inputs().reset_edge


async def test_new_pallet_edge(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    assert not plc.inputs().new_pallet_edge  # an initial pallet is not an edge
    sim.load_pallet()
    await plc.wait_for(lambda s: s.new_pallet_edge, 2.0)
    assert plc.consume_new_pallet_edge() and not plc.consume_new_pallet_edge()


async def test_subscriber_sees_halt_in_the_poll_task(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    got: list[PlcInputs] = []
    halted = asyncio.Event()

    def on_sample(s: PlcInputs) -> None:
        got.append(s)
        if s.halt:
            halted.set()

    unsubscribe = plc.subscribe(on_sample)
    sim.press_halt()
    async with asyncio.timeout(2.0):
        await halted.wait()
    unsubscribe()
    n = len(got)
    await plc.wait_for(lambda s: s.t_s > got[-1].t_s, 2.0)
    assert len(got) == n
    assert all(b.t_s > a.t_s for a, b in itertools.pairwise(got))


async def test_wait_for_times_out_with_timeouterror(plc: ModbusCellPlc) -> None:
    with pytest.raises(TimeoutError):
        await plc.wait_for(lambda s: s.halt, 0.05)


async def test_invalid_registers_name_the_register(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    log = LinkLog()
    plc.subscribe_link(log)
    sim.poke(0, 0x0010)
    await log.wait(lambda f: isinstance(f, PlcRegisterInvalid))
    with pytest.raises(PlcRegisterInvalid, match=r"register 0 \(command\) = 0x0010: undefined bits"):
        plc.inputs()
    assert not plc.link_ok()
    sim.poke(0, None)
    await log.wait(lambda f: f is None)
    assert plc.link_ok()


async def test_unknown_recipe_with_a_recipe_table(sim: PlcSimulator) -> None:
    sim.set_recipe(9)
    p = ModbusCellPlc("127.0.0.1", sim.port, recipes={1, 2}, **FAST)
    log = LinkLog()
    p.subscribe_link(log)
    await p.start()
    try:
        with pytest.raises(PlcRegisterInvalid, match=r"register 3 \(recipe\) = 9: unknown recipe"):
            p.inputs()
        sim.set_recipe(2)
        await log.wait(lambda f: f is None)
        assert p.inputs().recipe == 2
    finally:
        await p.stop()


async def test_link_drop_mid_run_is_link_lost_and_recovers(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    log = LinkLog()
    plc.subscribe_link(log)
    plc.set_outputs(state_code=5)
    await sim.wait_until_async(lambda s: s.state_code() == 5, 2.0)
    t_drop = time.monotonic()
    sim.drop_link(0.4)
    t_fault, fault = await log.wait(lambda f: f is not None)
    assert isinstance(fault, PlcLinkLost)
    with pytest.raises(PlcLinkLost):
        plc.inputs()
    # The peer closed the connection: the driver sees it at the next request, not after a request timeout.
    # (A bound for a sanity check, not a performance claim: request timeout plus generous scheduling slack.)
    assert t_fault - t_drop < plc.request_timeout_s + 0.5
    t_ok, _ = await log.wait(lambda f: f is None, timeout_s=5.0)
    assert t_ok - t_drop >= 0.4  # not before the PLC was back
    assert plc.link_ok() and plc.stats().link_losses == 1
    plc.set_outputs(state_code=6)
    await sim.wait_until_async(lambda s: s.state_code() == 6, 2.0)


async def test_plc_absent_at_start_then_appears() -> None:
    port = free_port()
    p = ModbusCellPlc("127.0.0.1", port, **FAST)
    log = LinkLog()
    p.subscribe_link(log)
    await p.start()  # does not raise
    try:
        assert not p.link_ok()
        with pytest.raises(PlcLinkLost, match=f"cannot connect to the PLC at 127.0.0.1:{port}"):
            p.inputs()
        assert p.stats().connect_failures >= 1
        with PlcSimulator(port=port) as late:
            await log.wait(lambda f: f is None, timeout_s=5.0)
            assert p.inputs().safety_ok
            p.set_outputs(state_code=2)
            await late.wait_until_async(lambda s: s.state_code() == 2, 2.0)
        await log.wait(lambda f: isinstance(f, PlcLinkLost))
    finally:
        await p.stop()


async def test_frozen_heartbeat_is_stale_within_the_limit_then_recovers(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    log = LinkLog()
    plc.subscribe_link(log)
    sim.freeze_heartbeat(0.9)
    _, fault = await log.wait(lambda f: f is not None)
    assert isinstance(fault, PlcHeartbeatStale)
    age = fault.context["age_s"]
    assert age > plc.heartbeat_timeout_s  # never early
    assert age < plc.heartbeat_timeout_s + 0.5  # declared at the first sample past the limit (generous slack)
    with pytest.raises(PlcHeartbeatStale, match=r"register 2"):
        plc.inputs()
    await log.wait(lambda f: f is None, timeout_s=5.0)
    assert plc.link_ok() and plc.stats().link_losses == 0  # stale is not a reconnect


async def test_poll_stalled_sample_is_link_lost(sim: PlcSimulator, plc: ModbusCellPlc) -> None:
    # Block the event loop (a daemon bug): the latest sample ages past the limit and counts as no sample.
    time.sleep(plc.heartbeat_timeout_s + 0.05)
    with pytest.raises(PlcLinkLost, match="poll stalled"):
        plc.inputs()
    n = sim.cell_writes()
    await sim.wait_until_async(lambda s: s.cell_writes() > n, 2.0)  # the poll task ran again
    assert plc.link_ok()


async def test_simulator_in_the_same_event_loop() -> None:
    async with PlcSimulator(pallet_present=True) as s:
        p = ModbusCellPlc("127.0.0.1", s.port, **FAST)
        await p.start()
        try:
            s.press_halt()
            assert (await p.wait_for(lambda x: x.halt, 2.0)).pallet_present
            p.set_outputs(ready=True)
            await s.wait_until_async(lambda x: CellStatus.READY in x.cell_status(), 2.0)
        finally:
            await p.stop()


async def test_custom_map_and_unit_id() -> None:
    r = RegisterMap(command=200, plc_status=201, plc_heartbeat=202, recipe=203, state_code=10, fault_code=11,
                    cell_status=12, cell_heartbeat=13, groups_delivered=14, last_cycle_ms=15)  # fmt: skip
    async with PlcSimulator(registers=r, unit_id=7) as s:
        p = ModbusCellPlc("127.0.0.1", s.port, unit_id=7, registers=r, **FAST)
        await p.start()
        try:
            s.press_halt()
            await p.wait_for(lambda x: x.halt, 2.0)
            p.set_outputs(state_code=9)
            await s.wait_until_async(lambda x: x.output_words()[0] == 9, 2.0)
        finally:
            await p.stop()


async def test_stop_is_idempotent_and_start_twice_refused(sim: PlcSimulator) -> None:
    p = ModbusCellPlc("127.0.0.1", sim.port, **FAST)
    await p.start()
    with pytest.raises(RuntimeError):
        await p.start()
    await p.stop()
    await p.stop()
    assert not p.link_ok()


async def test_a_raising_subscriber_ends_polling_loudly(sim: PlcSimulator) -> None:
    p = ModbusCellPlc("127.0.0.1", sim.port, **FAST)

    def bad(_s: PlcInputs) -> None:
        raise ZeroDivisionError("bug in a subscriber")

    log = LinkLog()
    p.subscribe_link(log)
    p.subscribe(bad)
    await p.start()
    await log.wait(lambda f: isinstance(f, PlcLinkLost) and "poll task failed" in f.message)
    with pytest.raises(PlcLinkLost, match="poll task failed"):
        p.inputs()
    with pytest.raises(ZeroDivisionError):
        await p.stop()


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="poll_period_s"):
        ModbusCellPlc("127.0.0.1", poll_period_s=0)
    with pytest.raises(ValueError, match="reconnect_backoff_s"):
        ModbusCellPlc("127.0.0.1", reconnect_backoff_s=(1.0, 0.5))
    with pytest.raises(ValueError, match="heartbeat_timeout_s"):
        ModbusCellPlc("127.0.0.1", poll_period_s=0.5, heartbeat_timeout_s=0.2)


async def test_silent_peer_is_link_lost_after_the_request_timeout() -> None:
    # A TCP peer that accepts and reads but never answers (a PLC whose Modbus task hangs).
    conns: list[asyncio.StreamWriter] = []

    async def swallow(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conns.append(writer)
        while await reader.read(256):
            pass

    server = await asyncio.start_server(swallow, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    p = ModbusCellPlc("127.0.0.1", port, request_timeout_s=0.1, **FAST)
    log = LinkLog()
    p.subscribe_link(log)
    try:
        await p.start()
        _, fault = await log.wait(lambda f: isinstance(f, PlcLinkLost) and "no answer" in f.message)
        assert "no answer within 0.1 s" in fault.message and "read of registers 0..3" in fault.message
        assert p.stats().connects >= 1 and p.stats().cycles == 0
    finally:
        await p.stop()
        server.close()
        for w in conns:
            w.close()
        await server.wait_closed()


async def test_absent_plc_is_retried_with_backoff_not_a_busy_loop() -> None:
    p = ModbusCellPlc("127.0.0.1", free_port(), heartbeat_timeout_s=0.5, reconnect_backoff_s=(0.05, 0.1))
    t0 = time.monotonic()
    await p.start()
    try:
        await asyncio.sleep(0.5)
        elapsed = time.monotonic() - t0
        attempts = p.stats().connect_failures
        # Back-off 0.05 s doubling to 0.1 s: at most one attempt per 0.05 s (a busy loop would make thousands).
        assert 2 <= attempts <= 2 + elapsed / 0.05
    finally:
        await p.stop()
