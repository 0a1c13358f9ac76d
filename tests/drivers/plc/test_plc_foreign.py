"""ModbusCellPlc against Modbus servers from other implementations standing in as the PLC.

pymodbus only against pymodbus could agree on a wrong address offset or bit order; pyModbusTCP and modbus-tk
are independent pure-Python slaves. The test pokes the PLC's registers through the foreign server's own data
store and reads what the cell wrote the same way.
"""

from __future__ import annotations

import asyncio
import re
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
from conftest import free_port

from cellctl.faults import PlcLinkLost, PlcRegisterInvalid
from cellctl.twin.plc_sim import PlcSimulator
from drivers.plc.modbus import ModbusCellPlc
from drivers.plc.registers import PlcCommand, PlcStatus

# Foreign servers have no PLC logic: the heartbeat is moved by the test, so give supervision room.
OPTS = dict(heartbeat_timeout_s=10.0, connect_timeout_s=0.5, reconnect_backoff_s=(0.05, 0.2))


def wait_listening(port: int, timeout_s: float = 3.0) -> None:
    """Block until something accepts TCP connections on the port (foreign servers bind in their own thread)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


Setter = Callable[[int, list[int]], None]
Getter = Callable[[int, int], list[int]]


@contextmanager
def pymodbustcp_server(port: int = 0) -> Iterator[tuple[int, Setter, Getter]]:
    from pyModbusTCP.server import DataBank, ModbusServer

    port = port or free_port()
    bank = DataBank()
    server = ModbusServer(host="127.0.0.1", port=port, no_block=True, data_bank=bank)
    server.start()
    wait_listening(port)
    try:
        yield port, lambda a, w: bank.set_holding_registers(a, w), lambda a, n: list(bank.get_holding_registers(a, n))
    finally:
        server.stop()


@contextmanager
def modbustk_server() -> Iterator[tuple[int, Setter, Getter]]:
    import modbus_tk.defines as cst
    from modbus_tk import modbus_tcp

    port = free_port()
    server = modbus_tcp.TcpServer(port=port, address="127.0.0.1")
    slave = server.add_slave(1)
    slave.add_block("plc", cst.HOLDING_REGISTERS, 0, 4)
    slave.add_block("cell", cst.HOLDING_REGISTERS, 100, 6)
    server.start()
    wait_listening(port)
    try:
        yield port, lambda a, w: slave.set_values("plc", a, w), lambda a, n: list(slave.get_values("cell", a, n))
    finally:
        server.stop()


SERVERS = {"pyModbusTCP": pymodbustcp_server, "modbus-tk": modbustk_server}


@pytest.mark.parametrize("name", list(SERVERS))
async def test_addresses_and_bits_agree_with_a_foreign_plc(name: str) -> None:
    with SERVERS[name]() as (port, set_regs, get_regs):
        cmd = int(PlcCommand.START | PlcCommand.HALT)  # 0b1001: bit 0 and bit 3, catches bit-order mistakes
        status = int(PlcStatus.SAFETY_OK | PlcStatus.NEW_PALLET)
        set_regs(0, [cmd, status, 4242, 17])
        plc = ModbusCellPlc("127.0.0.1", port, **OPTS)
        await plc.start()
        try:
            s = await plc.wait_for(lambda s: s.heartbeat == 4242, 2.0)
            assert (s.start, s.cycle_stop, s.reset, s.halt) == (True, False, False, True)
            assert (s.safety_ok, s.pallet_present, s.outfeed_ready, s.new_pallet) == (True, False, False, True)
            assert s.recipe == 17

            plc.set_outputs(state_code=0x1234, fault_code=5, ready=True, reset_required=True, at_home=True,
                            groups_delivered=6, last_cycle_ms=65535)  # fmt: skip
            set_regs(2, [4243])
            await plc.wait_for(lambda s: s.heartbeat == 4243, 2.0)
            # A full cycle after the heartbeat change: the write of that cycle has completed.
            await plc.wait_for(lambda s: s.heartbeat == 4243 and plc.stats().cycles > 0, 2.0)
            n = plc.stats().cycles
            await plc.wait_for(lambda s: plc.stats().cycles > n, 2.0)
            words = get_regs(100, 6)
            assert words[0] == 0x1234 and words[1] == 5
            assert words[2] == 0b110001  # READY (bit 0), RESET_REQUIRED (bit 4), AT_HOME (bit 5)
            assert words[4] == 6 and words[5] == 65535
            hb = words[3]
            await plc.wait_for(lambda s: get_regs(103, 1)[0] != hb, 2.0)

            # A value outside its meaning, written by the foreign PLC, is refused with the register named.
            set_regs(1, [0x0100])
            with pytest.raises(PlcRegisterInvalid, match=r"register 1 \(plc_status\) = 0x0100"):
                await plc.wait_for(lambda s: False, 2.0)
        finally:
            await plc.stop()


async def test_foreign_plc_restart_is_link_lost_then_recovers() -> None:
    with pymodbustcp_server() as (port, set_regs, _get):
        set_regs(0, [0, 1, 1, 1])
        plc = ModbusCellPlc("127.0.0.1", port, **OPTS)
        await plc.start()
        assert plc.link_ok()
    try:
        # The foreign PLC is gone: the next request fails and the link is lost.
        with pytest.raises(PlcLinkLost):
            await plc.wait_for(lambda s: False, 3.0)
        with pymodbustcp_server(port) as (_port, set_regs, get_regs):
            set_regs(0, [int(PlcCommand.RESET), 1, 2, 1])
            deadline = time.monotonic() + 5.0
            while not plc.link_ok():  # the driver reconnects by itself, with its back-off
                assert time.monotonic() < deadline, "no reconnect to the restarted PLC"
                await asyncio.sleep(0.02)
            assert plc.inputs().reset and not plc.inputs().reset_edge  # a level after a reconnect is no edge
            plc.set_outputs(state_code=3)
            n = plc.stats().cycles
            await plc.wait_for(lambda s: plc.stats().cycles > n + 1, 2.0)
            assert get_regs(100, 1) == [3]
    finally:
        await plc.stop()


MBPOLL = shutil.which("mbpoll")


@pytest.mark.skipif(MBPOLL is None, reason="Debian mbpoll not installed")
async def test_mbpoll_reads_what_the_driver_wrote_at_the_documented_references() -> None:
    async with PlcSimulator(pallet_present=True) as sim:
        plc = ModbusCellPlc("127.0.0.1", sim.port, **OPTS)
        await plc.start()
        try:
            plc.set_outputs(state_code=21, fault_code=4, busy=True, holding_load=True, groups_delivered=3,
                            last_cycle_ms=12345)  # fmt: skip
            await sim.wait_until_async(lambda s: s.state_code() == 21, 2.0)
            proc = await asyncio.create_subprocess_exec(
                MBPOLL, "-m", "tcp", "-a", "1", "-t", "4", "-r", "101", "-c", "6", "-p", str(sim.port),
                "127.0.0.1", "-1", stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            out, err = await proc.communicate()
            assert proc.returncode == 0, err
            regs = {int(a): int(v) for a, v in re.findall(rb"^\[(\d+)\]:\s+(\d+)", out, re.M)}
            # 1-based references 101..106 are protocol addresses 100..105 (DESIGN.md section 5).
            assert regs[101] == 21 and regs[102] == 4 and regs[103] == 0b110 and regs[105] == 3 and regs[106] == 12345
        finally:
            await plc.stop()


async def test_a_plc_without_the_cell_block_is_named_in_the_fault() -> None:
    # A PLC programmed with a different map: the input block exists, 100..105 does not (exception 2 on write).
    import modbus_tk.defines as cst
    from modbus_tk import modbus_tcp

    port = free_port()
    server = modbus_tcp.TcpServer(port=port, address="127.0.0.1")
    slave = server.add_slave(1)
    slave.add_block("plc", cst.HOLDING_REGISTERS, 0, 4)
    slave.set_values("plc", 0, [0, 1, 1, 1])
    server.start()
    wait_listening(port)
    plc = ModbusCellPlc("127.0.0.1", port, **OPTS)
    try:
        await plc.start()
        deadline = time.monotonic() + 3.0
        while plc.stats().cycles == 0:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.01)
        refused = r"PLC refused the write of registers 100\.\.105 \(Modbus exception 2\)"
        with pytest.raises(PlcRegisterInvalid, match=refused):
            plc.inputs()
    finally:
        await plc.stop()
        server.stop()
