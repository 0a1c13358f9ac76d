"""The twin's PlcSimulator seen by foreign Modbus masters (Debian's mbpoll, pyModbusTCP's client).

Addresses: the wire is 0-based; mbpoll shows references 1-based unless given -0. Both must land on the
DESIGN.md section 5 map, with no off-by-one, and bits must decode the same.
"""

from __future__ import annotations

import gc
import os
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest

from cellctl.faults import PlcRegisterInvalid
from cellctl.twin.plc_sim import FAULT_KINDS, PlcSimulator, PlcSimulatorProcess
from drivers.plc.registers import CellStatus, PlcCommand, PlcStatus

MBPOLL = shutil.which("mbpoll")


def _socket_fds() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            t = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if t.startswith("socket:"):
            out.add(t)
    return out


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    threads, sockets = set(threading.enumerate()), _socket_fds()
    yield
    deadline = time.monotonic() + 3.0
    while True:
        gc.collect()
        new_t = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        new_s = _socket_fds() - sockets
        if not (new_t or new_s) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not new_t, f"leaked threads {new_t}"
    assert not new_s, f"leaked sockets {new_s}"


@pytest.fixture
def sim() -> Iterator[PlcSimulator]:
    s = PlcSimulator(pallet_present=True, recipe=5, pulse_s=0.3, outfeed_busy_s=0.5, start_hold_s=1.0)
    s.start()
    yield s
    s.stop()


def mbpoll(port: int, *args: str) -> subprocess.CompletedProcess[str]:
    assert MBPOLL is not None
    return subprocess.run(
        [MBPOLL, "-m", "tcp", "-a", "1", "-t", "4", "-p", str(port), *args],
        capture_output=True,
        text=True,
        timeout=15,
    )


def mbpoll_read(port: int, ref: int, count: int, zero_based: bool = False) -> dict[int, int]:
    args = (["-0"] if zero_based else []) + ["-r", str(ref), "-c", str(count), "127.0.0.1", "-1"]
    res = mbpoll(port, *args)
    assert res.returncode == 0, res.stdout + res.stderr
    return {int(a): int(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", res.stdout, re.M)}


def foreign_client(port: int):
    from pyModbusTCP.client import ModbusClient

    c = ModbusClient(host="127.0.0.1", port=port, unit_id=1, auto_open=True, auto_close=False, timeout=2.0)
    return c


@pytest.mark.skipif(MBPOLL is None, reason="Debian mbpoll not installed")
def test_mbpoll_reads_the_plc_block_one_and_zero_based(sim: PlcSimulator) -> None:
    sim.press_halt()
    sim.freeze_heartbeat(30.0)  # a still heartbeat so both reads see the same word
    hb = sim.heartbeat()
    one = mbpoll_read(sim.port, 1, 4)
    zero = mbpoll_read(sim.port, 0, 4, zero_based=True)
    expected_status = int(PlcStatus.SAFETY_OK | PlcStatus.PALLET_PRESENT | PlcStatus.OUTFEED_READY)
    assert one == {1: int(PlcCommand.HALT), 2: expected_status, 3: hb, 4: 5}
    assert zero == {0: int(PlcCommand.HALT), 1: expected_status, 2: hb, 3: 5}
    assert sim.input_words() == [8, 7, hb, 5]


@pytest.mark.skipif(MBPOLL is None, reason="Debian mbpoll not installed")
def test_mbpoll_writes_the_cell_block_and_cannot_write_the_plc_block(sim: PlcSimulator) -> None:
    # References 101..106 (1-based) are protocol addresses 100..105.
    status = int(CellStatus.READY | CellStatus.AT_HOME)
    res = mbpoll(sim.port, "-r", "101", "127.0.0.1", "7", "0", str(status), "9", "2", "31000")
    assert res.returncode == 0, res.stdout + res.stderr
    assert sim.output_words() == [7, 0, status, 9, 2, 31000]
    out = sim.outputs()
    assert (out.state_code, out.status, out.groups_delivered, out.last_cycle_ms) == (7, CellStatus(status), 2, 31000)
    assert mbpoll_read(sim.port, 100, 6, zero_based=True) == dict(zip(range(100, 106), sim.output_words(), strict=True))
    # The PLC -> cell block belongs to the PLC program: a master's write is refused (exception 2).
    res = mbpoll(sim.port, "-r", "1", "127.0.0.1", "15")
    assert res.returncode != 0 and "Illegal data address" in res.stderr
    assert sim.commands() == PlcCommand(0)
    # Outside the map: refused too, both sides of each block.
    for ref in ("5", "100", "107"):
        res = mbpoll(sim.port, "-r", ref, "-c", "1", "127.0.0.1", "-1")
        assert "Illegal data address" in res.stdout + res.stderr, ref


def test_start_is_held_until_the_cell_reports_busy(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        assert sim.press_start()
        assert c.read_holding_registers(0, 1) == [int(PlcCommand.START)]
        assert c.read_holding_registers(0, 1) == [int(PlcCommand.START)]  # still held: a level, not a pulse
        assert c.write_multiple_registers(102, [int(CellStatus.BUSY)])
        assert c.read_holding_registers(0, 1) == [0]
        # Refused while HALT or safety open; withdrawn by HALT.
        sim.press_halt()
        assert not sim.press_start()
        sim.release_halt()
        sim.open_safety()
        assert not sim.press_start()
        assert c.read_holding_registers(1, 1) == [int(PlcStatus.PALLET_PRESENT | PlcStatus.OUTFEED_READY)]
        sim.close_safety()
        c.write_multiple_registers(102, [0])
        assert sim.press_start()
        sim.press_halt()
        assert c.read_holding_registers(0, 1) == [int(PlcCommand.HALT)]
    finally:
        c.close()


def test_start_request_lapses_without_busy(sim: PlcSimulator) -> None:
    sim.press_start()
    assert PlcCommand.START in sim.commands()
    deadline = time.monotonic() + 5.0
    while PlcCommand.START in sim.commands():
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert sim.commands() == PlcCommand(0)


def test_cycle_stop_is_held_while_the_cell_is_busy(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        c.write_multiple_registers(102, [int(CellStatus.BUSY)])
        sim.press_cycle_stop()
        t0 = time.monotonic()
        while time.monotonic() - t0 < sim.pulse_s + 0.1:  # past the minimum length, still held while BUSY
            time.sleep(0.05)
        assert c.read_holding_registers(0, 1) == [int(PlcCommand.CYCLE_STOP)]
        c.write_multiple_registers(102, [int(CellStatus.AT_HOME | CellStatus.READY)])
        assert c.read_holding_registers(0, 1) == [0]
    finally:
        c.close()


def test_reset_and_new_pallet_are_pulses(sim: PlcSimulator) -> None:
    sim.remove_pallet()
    assert PlcStatus.PALLET_PRESENT not in sim.status()
    sim.press_reset()
    sim.load_pallet()
    assert PlcCommand.RESET in sim.commands()
    assert PlcStatus.NEW_PALLET | PlcStatus.PALLET_PRESENT in sim.status()
    deadline = time.monotonic() + 5.0
    while PlcCommand.RESET in sim.commands() or PlcStatus.NEW_PALLET in sim.status():
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert PlcStatus.PALLET_PRESENT in sim.status()


def test_outfeed_handshake(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        assert PlcStatus.OUTFEED_READY in sim.status()
        c.write_multiple_registers(104, [1])
        assert PlcStatus.OUTFEED_READY not in sim.status()  # the conveyor takes the group away ...
        deadline = time.monotonic() + 5.0
        while PlcStatus.OUTFEED_READY not in sim.status():  # ... and is ready again
            assert time.monotonic() < deadline
            time.sleep(0.02)
        c.write_multiple_registers(104, [1])  # no increment, no handshake
        assert PlcStatus.OUTFEED_READY in sim.status()
        sim.block_outfeed()
        assert PlcStatus.OUTFEED_READY not in sim.status()
        sim.block_outfeed(False)
        assert PlcStatus.OUTFEED_READY in sim.status()
    finally:
        c.close()


def test_heartbeat_counts_and_freezes(sim: PlcSimulator) -> None:
    h0 = sim.heartbeat()
    deadline = time.monotonic() + 5.0
    while sim.heartbeat() == h0:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    sim.freeze_heartbeat(0.6)
    frozen = sim.heartbeat()
    assert sim.heartbeat() == frozen
    while (value := sim.heartbeat()) == frozen:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    # Counts on from where it stopped (+1 at the first look, a little more if this thread was descheduled),
    # rather than jumping to the wall-clock count (+12 after 0.6 s at 50 ms).
    assert 1 <= (value - frozen) % 65536 <= 4


def test_drop_link_refuses_then_serves_again(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        assert c.read_holding_registers(3, 1) == [5]
        sim.inject("plc_drop", 0.8)
        assert not sim.link_up()
        assert c.read_holding_registers(3, 1) is None  # the connection was closed
        c.close()
        assert not c.open()  # and new ones are refused
        deadline = time.monotonic() + 5.0
        while not c.open():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert c.read_holding_registers(3, 1) == [5]
        assert sim.link_up()
    finally:
        c.close()
    with pytest.raises(ValueError, match="does not serve"):
        sim.inject("rtde_drop", 1.0)
    assert FAULT_KINDS == ("plc_drop",)


def test_invalid_values_from_the_cell_are_named(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        c.write_multiple_registers(102, [0x0040])
        with pytest.raises(PlcRegisterInvalid, match=r"register 102 \(cell_status\) = 0x0040"):
            sim.outputs()
        assert sim.output_words()[2] == 0x0040  # the raw word is still readable
    finally:
        c.close()
    s2 = PlcSimulator(fault_codes={1, 2})
    s2.start()
    try:
        c = foreign_client(s2.port)
        c.write_multiple_registers(101, [77])
        c.close()
        with pytest.raises(PlcRegisterInvalid, match=r"register 101 \(fault_code\) = 77"):
            s2.outputs()
    finally:
        s2.stop()


def test_poke_forces_raw_words(sim: PlcSimulator) -> None:
    sim.poke(0, 0xFFFF)
    assert sim.input_words()[0] == 0xFFFF
    sim.poke(0, None)
    assert sim.input_words()[0] == 0
    with pytest.raises(ValueError, match="not in the PLC -> cell block"):
        sim.poke(100, 1)


def test_wait_until_wakes_on_writes(sim: PlcSimulator) -> None:
    c = foreign_client(sim.port)
    try:
        done = threading.Event()

        def writer() -> None:
            c.write_multiple_registers(100, [42])
            done.set()

        t = threading.Thread(target=writer)
        t.start()
        sim.wait_until(lambda s: s.state_code() == 42, 5.0)
        t.join()
        with pytest.raises(TimeoutError):
            sim.wait_until(lambda s: s.state_code() == 43, 0.05)
    finally:
        c.close()


def test_start_stop_twice_and_busy_port() -> None:
    s = PlcSimulator()
    s.start()
    try:
        with pytest.raises(RuntimeError, match="already running"):
            s.start()
        other = PlcSimulator(port=s.port)
        with pytest.raises(RuntimeError, match="did not start"):
            other.start()
    finally:
        s.stop()
        s.stop()


def test_simulator_in_its_own_process_serves_modbus_and_the_panel() -> None:
    # The twin's way of running it: the panel and the getters over a pipe, the registers over Modbus TCP.
    proc = PlcSimulatorProcess(pallet_present=True, recipe=5)
    proc.start()
    c = foreign_client(proc.port)
    try:
        assert proc.pid() not in (None, os.getpid())
        assert proc.link_up()
        _, pressed_ns, pressed_wall_ns = proc.press("press_halt")
        seen_ns = time.monotonic_ns()
        words = c.read_holding_registers(0, 4)
        assert words is not None and words[0] == int(PlcCommand.HALT) and words[3] == 5
        # the press is stamped in the child on the system-wide monotonic clock, before the register changed
        assert 0 < pressed_ns <= seen_ns and pressed_wall_ns > 0
        assert proc.commands() == PlcCommand.HALT
        assert proc.press_start() is False  # refused under HALT, as the in-process simulator does
        proc.release_halt()
        assert c.write_multiple_registers(100, [7, 0, int(CellStatus.BUSY), 1, 2, 300])
        assert proc.state_code() == 7 and proc.groups_delivered() == 2 and proc.cell_status() == CellStatus.BUSY
        assert proc.cell_outputs().last_cycle_ms == 300
        with pytest.raises(ValueError, match="not in the PLC -> cell block"):  # the child's error, re-raised here
            proc.poke(100, 1)
        with pytest.raises(ValueError, match="not a panel action"):
            proc.press("drop_link")
        proc.inject("plc_drop", 0.3)
        assert not proc.link_up()
    finally:
        c.close()
        proc.stop()
        proc.stop()  # idempotent
    assert proc.pid() is None
