"""`PlcSimulator`: the line PLC of the twin, a pymodbus TCP server with the logic a real line PLC has.

It holds the register map of `drivers.plc.registers` (holding registers, device id 1 by default): the PLC -> cell
block is read-only for masters (a write gets Modbus exception 2, as on a PLC whose output area the program
owns); the cell -> PLC block is written by the cell and read back by anyone.

PLC logic (times in wall-clock seconds, evaluated when a register is read, so there is no ticking task):

- START: `press_start()` requests a start; START is held until the cell reports BUSY, for at most
  `start_hold_s`, and only while SAFETY_OK and no HALT (the interlock of a real panel). CYCLE_STOP, HALT or an
  open safety chain withdraw the request.
- CYCLE_STOP: `press_cycle_stop()` holds CYCLE_STOP for at least `pulse_s` and until the cell reports not BUSY.
  It withdraws a pending start.
- RESET: `press_reset()` is a pulse of `pulse_s`.
- HALT: `press_halt()` holds HALT until `release_halt()`.
- SAFETY_OK: `open_safety()` / `close_safety()`.
- PALLET_PRESENT: `load_pallet()` sets it and pulses NEW_PALLET for `pulse_s`; `remove_pallet()` clears it.
- OUTFEED_READY: high, goes low for `outfeed_busy_s` each time the cell increments groups delivered (the outfeed
  conveyor takes the group away), then high again. `block_outfeed()` holds it low.
- Heartbeat: counts up every `heartbeat_period_s`.

Fault injection: `drop_link(duration_s)` closes every connection and refuses new ones for a while (the listener
is closed, so connects are refused); `freeze_heartbeat(duration_s)`; `poke(address, word)` forces a raw input
register (also values outside their meaning). `inject("plc_drop", duration_s)` serves a scenario's fault list.

Three ways to run it: `start()` / `stop()` run the server in its own thread with its own event loop (the panel and
getters are thread-safe); `await astart()` / `await astop()` run it in the caller's event loop; `PlcSimulatorProcess`
runs it in a child process of its own, with the panel and getters forwarded over a pipe (what the twin does: a
PLC in the renderer's process answered the cell's reads late whenever the renderer held the GIL, issue 9).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import threading
import time
from collections.abc import Callable, Collection
from multiprocessing.connection import Connection
from typing import Any

from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.plc.interface import PlcOutputs
from drivers.plc.registers import (
    INPUT_FIELDS,
    CellStatus,
    OutputImage,
    PlcCommand,
    PlcStatus,
    RegisterMap,
    decode_output_block,
)

#: Scenario fault kinds this simulator serves (`inject`).
FAULT_KINDS = ("plc_drop",)


class PlcSimulator:
    """The twin's line PLC on a pymodbus async TCP server.

    Args:
        host: address to bind (loopback in tests).
        port: port to bind; 0 picks a free one (see `port` after start).
        registers: register map.
        heartbeat_period_s: the PLC heartbeat increments this often.
        unit_id: Modbus device id served.
        pulse_s: length of the RESET and NEW_PALLET pulses, and the minimum CYCLE_STOP length.
        start_hold_s: START is withdrawn if the cell does not report BUSY within this time.
        outfeed_busy_s: OUTFEED_READY is low this long after each increment of groups delivered.
        safety_ok: initial SAFETY_OK.
        pallet_present: initial PALLET_PRESENT (no NEW_PALLET pulse for an initial pallet).
        recipe: initial recipe number (0: the cell's default recipe).
        fault_codes: fault codes `outputs()` accepts (None accepts any).

    Raises:
        ValueError: a non-positive period or duration.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        registers: RegisterMap = RegisterMap(),
        heartbeat_period_s: float = 0.05,
        *,
        unit_id: int = 1,
        pulse_s: float = 0.2,
        start_hold_s: float = 5.0,
        outfeed_busy_s: float = 0.5,
        safety_ok: bool = True,
        pallet_present: bool = False,
        recipe: int = 0,
        fault_codes: Collection[int] | None = None,
    ) -> None:
        for name, value in (
            ("heartbeat_period_s", heartbeat_period_s),
            ("pulse_s", pulse_s),
            ("start_hold_s", start_hold_s),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if outfeed_busy_s < 0:
            raise ValueError(f"outfeed_busy_s must be >= 0, got {outfeed_busy_s!r}")
        self.host = host
        self.port = port
        self.registers = registers
        self.heartbeat_period_s = heartbeat_period_s
        self.unit_id = unit_id
        self.pulse_s = pulse_s
        self.start_hold_s = start_hold_s
        self.outfeed_busy_s = outfeed_busy_s
        self.fault_codes = fault_codes

        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        now = time.monotonic()
        self._start_req_t: float | None = None
        self._cycle_stop_t: float | None = None
        self._reset_until = 0.0
        self._halt = False
        self._safety_ok = safety_ok
        self._pallet_present = pallet_present
        self._new_pallet_until = 0.0
        self._outfeed_busy_until = 0.0
        self._outfeed_blocked = False
        self._recipe = recipe
        self._hb_t0 = now
        self._hb_offset = 0
        self._hb_frozen_until: float | None = None
        self._hb_frozen_value = 0
        self._pokes: dict[int, int] = {}
        self._out = [0] * registers.output_count
        self._writes = 0
        self._reads = 0
        self._last_groups = 0
        self._async_waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = []

        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | None = None
        self._stopping: asyncio.Event | None = None
        self._relisten_handle: asyncio.TimerHandle | None = None
        self._relisten_task: asyncio.Task[None] | None = None
        self._link_up = False

    # --- running --------------------------------------------------------------------------------------------

    def start(self, timeout_s: float = 5.0) -> None:
        """Serve from a thread of its own; returns when listening (`port` is then the bound port).

        Raises:
            RuntimeError: already running, or the server did not come up within `timeout_s`.
        """
        if self._thread is not None or self._loop is not None:
            raise RuntimeError("PlcSimulator already running")
        ready = threading.Event()
        errors: list[BaseException] = []

        def main() -> None:
            loop = asyncio.new_event_loop()
            try:
                loop.run_until_complete(self._main(ready))
            except BaseException as exc:
                errors.append(exc)
                ready.set()
            finally:
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.close()

        self._thread = threading.Thread(target=main, name=f"plc-sim {self.host}", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s) or errors:
            self.stop()
            raise RuntimeError(f"PLC simulator did not start on {self.host}:{self.port}") from (
                errors[0] if errors else None
            )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread started by `start()`. Idempotent."""
        thread, loop, stopping = self._thread, self._loop, self._stopping
        if thread is None:
            return
        if loop is not None and stopping is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop may have just closed
                loop.call_soon_threadsafe(stopping.set)
        thread.join(timeout_s)
        self._thread = None

    async def astart(self) -> None:
        """Serve in the running event loop; returns when listening.

        Raises:
            RuntimeError: already running, or the address cannot be bound.
        """
        if self._thread is not None or self._loop is not None:
            raise RuntimeError("PlcSimulator already running")
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.current_thread()
        self._stopping = asyncio.Event()
        try:
            await self._listen()
        except BaseException:
            self._loop = None
            raise

    async def astop(self) -> None:
        """Stop a simulator started with `astart()`. Idempotent."""
        if self._loop is None or self._thread is not None:
            return
        await self._teardown()
        self._loop = None

    async def _main(self, ready: threading.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.current_thread()
        self._stopping = asyncio.Event()
        try:
            await self._listen()
            ready.set()
            await self._stopping.wait()
        finally:
            await self._teardown()
            self._loop = None

    async def _teardown(self) -> None:
        if self._relisten_handle is not None:
            self._relisten_handle.cancel()
            self._relisten_handle = None
        if self._relisten_task is not None:
            self._relisten_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._relisten_task
            self._relisten_task = None
        await self._close_server()

    def __enter__(self) -> PlcSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    async def __aenter__(self) -> PlcSimulator:
        await self.astart()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.astop()

    def _device(self) -> SimDevice:
        r = self.registers
        return SimDevice(
            id=self.unit_id,
            simdata=[
                SimData(r.input_start, count=r.input_count, values=0, datatype=DataType.REGISTERS, readonly=True),
                SimData(r.output_start, count=r.output_count, values=0, datatype=DataType.REGISTERS),
            ],
            action=self._action,
        )

    async def _listen(self) -> None:
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        await server.serve_forever(background=True)
        self._server = server
        sockets = getattr(server.transport, "sockets", None) or []
        if sockets:
            self.port = sockets[0].getsockname()[1]
        with self._lock:
            self._link_up = True

    async def _close_server(self) -> None:
        server, self._server = self._server, None
        with self._lock:
            self._link_up = False
        if server is not None:
            await server.shutdown()  # type: ignore[no-untyped-call]
            # Give the closed transports one loop turn to release their sockets.
            await asyncio.sleep(0)

    # --- fault injection ------------------------------------------------------------------------------------

    def drop_link(self, duration_s: float) -> None:
        """Close every connection and refuse connects for `duration_s`, then listen again on the same port.

        Returns when the connections are closed.
        """
        if duration_s < 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        self._in_loop(lambda: self._drop(duration_s))

    def _drop(self, duration_s: float) -> None:
        loop = self._loop
        assert loop is not None
        server, self._server = self._server, None
        with self._lock:
            self._link_up = False
        if server is not None:
            server.close()  # closes the listener and every active connection
            if not server.serving.done():
                server.serving.set_result(True)
        if self._relisten_handle is not None:
            self._relisten_handle.cancel()
        self._relisten_handle = loop.call_later(duration_s, self._relisten)

    def _relisten(self) -> None:
        assert self._loop is not None
        self._relisten_handle = None

        async def relisten() -> None:
            # The port may linger a moment after close; retry briefly instead of giving up the simulated PLC.
            for _ in range(50):
                try:
                    await self._listen()
                    return
                except RuntimeError:
                    await asyncio.sleep(0.02)
            raise RuntimeError(f"PLC simulator could not listen again on {self.host}:{self.port}")

        self._relisten_task = self._loop.create_task(relisten())

    def freeze_heartbeat(self, duration_s: float) -> None:
        """Hold the PLC heartbeat at its current value for `duration_s`, then let it count on."""
        with self._lock:
            now = time.monotonic()
            value = self._heartbeat(now)
            self._hb_frozen_value = value
            self._hb_frozen_until = now + duration_s

    def poke(self, address: int, word: int | None) -> None:
        """Force a raw word into a PLC -> cell register (None removes the override).

        Raises:
            ValueError: the address is not in the PLC -> cell block.
        """
        r = self.registers
        if not r.input_start <= address < r.input_start + r.input_count:
            raise ValueError(f"address {address} is not in the PLC -> cell block")
        with self._lock:
            if word is None:
                self._pokes.pop(address, None)
            else:
                self._pokes[address] = word & 0xFFFF

    def inject(self, kind: str, duration_s: float) -> None:
        """Apply a scenario fault (`FAULT_KINDS`).

        Raises:
            ValueError: a kind this simulator does not serve.
        """
        if kind == "plc_drop":
            self.drop_link(duration_s)
        else:
            raise ValueError(f"PLC simulator does not serve fault kind {kind!r} (serves {list(FAULT_KINDS)})")

    def link_up(self) -> bool:
        """True while the simulator accepts connections."""
        with self._lock:
            return self._link_up

    def _in_loop(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        loop = self._loop
        if loop is None:
            raise RuntimeError("PlcSimulator is not running")
        if threading.current_thread() is self._loop_thread:
            return fn()
        return asyncio.run_coroutine_threadsafe(_call(fn), loop).result(timeout_s)

    # --- operator panel and line --------------------------------------------------------------------------

    def press_start(self) -> bool:
        """Request a start (held until the cell reports BUSY). False when refused: safety open or HALT."""
        with self._lock:
            if not self._safety_ok or self._halt:
                return False
            self._start_req_t = time.monotonic()
            self._cycle_stop_t = None
            self._cond.notify_all()
            return True

    def press_cycle_stop(self) -> None:
        """Request a cycle stop (held at least `pulse_s` and until the cell is no longer BUSY)."""
        with self._lock:
            self._cycle_stop_t = time.monotonic()
            self._start_req_t = None

    def press_reset(self) -> None:
        """Pulse RESET for `pulse_s`."""
        with self._lock:
            self._reset_until = time.monotonic() + self.pulse_s

    def press_halt(self) -> None:
        """Set HALT (held until `release_halt()`); withdraws a pending start."""
        with self._lock:
            self._halt = True
            self._start_req_t = None

    def release_halt(self) -> None:
        """Clear HALT."""
        with self._lock:
            self._halt = False

    def open_safety(self) -> None:
        """Open the safety chain (SAFETY_OK low); withdraws a pending start."""
        with self._lock:
            self._safety_ok = False
            self._start_req_t = None

    def close_safety(self) -> None:
        """Close the safety chain (SAFETY_OK high)."""
        with self._lock:
            self._safety_ok = True

    def load_pallet(self) -> None:
        """A new pallet arrives: PALLET_PRESENT high and a NEW_PALLET pulse."""
        with self._lock:
            self._pallet_present = True
            self._new_pallet_until = time.monotonic() + self.pulse_s

    def remove_pallet(self) -> None:
        """The pallet leaves: PALLET_PRESENT low."""
        with self._lock:
            self._pallet_present = False

    def set_recipe(self, recipe: int) -> None:
        """Select the recipe (bag type) number."""
        with self._lock:
            self._recipe = recipe & 0xFFFF

    def block_outfeed(self, blocked: bool = True) -> None:
        """Hold OUTFEED_READY low (True) or let the handshake run again (False)."""
        with self._lock:
            self._outfeed_blocked = blocked

    # --- what the PLC presents ------------------------------------------------------------------------------

    def _heartbeat(self, now: float) -> int:
        if self._hb_frozen_until is not None:
            if now < self._hb_frozen_until:
                return self._hb_frozen_value
            # Count on from the frozen value, as a PLC whose task was stalled.
            self._hb_t0 = self._hb_frozen_until
            self._hb_offset = self._hb_frozen_value + 1
            self._hb_frozen_until = None
        return (self._hb_offset + int((now - self._hb_t0) / self.heartbeat_period_s)) & 0xFFFF

    def _cell_busy(self) -> bool:
        return bool(self._out[self.registers.cell_status - self.registers.output_start] & CellStatus.BUSY)

    def _commands(self, now: float) -> PlcCommand:
        c = PlcCommand(0)
        if self._start_req_t is not None:
            if now - self._start_req_t >= self.start_hold_s:
                self._start_req_t = None  # the cell never reported BUSY: the operator's request lapses
            elif self._safety_ok and not self._halt:
                c |= PlcCommand.START
        if self._cycle_stop_t is not None:
            if now - self._cycle_stop_t < self.pulse_s or self._cell_busy():
                c |= PlcCommand.CYCLE_STOP
            else:
                self._cycle_stop_t = None
        if now < self._reset_until:
            c |= PlcCommand.RESET
        if self._halt:
            c |= PlcCommand.HALT
        return c

    def _status(self, now: float) -> PlcStatus:
        s = PlcStatus(0)
        if self._safety_ok:
            s |= PlcStatus.SAFETY_OK
        if self._pallet_present:
            s |= PlcStatus.PALLET_PRESENT
        if not self._outfeed_blocked and now >= self._outfeed_busy_until:
            s |= PlcStatus.OUTFEED_READY
        if now < self._new_pallet_until:
            s |= PlcStatus.NEW_PALLET
        return s

    def _input_words(self, now: float) -> dict[int, int]:
        r = self.registers
        words = {
            r.command: int(self._commands(now)),
            r.plc_status: int(self._status(now)),
            r.plc_heartbeat: self._heartbeat(now),
            r.recipe: self._recipe,
        }
        words.update(self._pokes)
        return words

    def commands(self) -> PlcCommand:
        """The command bits presented now."""
        with self._lock:
            return self._commands(time.monotonic())

    def status(self) -> PlcStatus:
        """The PLC status bits presented now."""
        with self._lock:
            return self._status(time.monotonic())

    def heartbeat(self) -> int:
        """The PLC heartbeat presented now."""
        with self._lock:
            return self._heartbeat(time.monotonic())

    def input_words(self) -> list[int]:
        """The PLC -> cell block as a master reads it now (pokes included)."""
        r = self.registers
        with self._lock:
            words = self._input_words(time.monotonic())
        return [words[getattr(r, n)] for n in sorted(INPUT_FIELDS, key=lambda n: getattr(r, n))]

    # --- what the cell wrote --------------------------------------------------------------------------------

    def output_words(self) -> list[int]:
        """The cell -> PLC block as last written (raw words, from `registers.output_start`)."""
        with self._lock:
            return list(self._out)

    def outputs(self) -> OutputImage:
        """The cell -> PLC block, decoded.

        Raises:
            PlcRegisterInvalid: the cell wrote a value outside its meaning.
        """
        return decode_output_block(self.output_words(), self.registers, self.fault_codes)

    def cell_outputs(self) -> PlcOutputs:
        """The cell -> PLC block as the cell's `PlcOutputs` (the heartbeat is `cell_heartbeat()`)."""
        return PlcOutputs.from_image(self.outputs())

    def state_code(self) -> int:
        """State code the cell wrote."""
        return self._word(self.registers.state_code)

    def fault_code(self) -> int:
        """Fault code the cell wrote (0: none)."""
        return self._word(self.registers.fault_code)

    def cell_status(self) -> CellStatus:
        """Status bits the cell wrote.

        Raises:
            PlcRegisterInvalid: undefined bits set.
        """
        return self.outputs().status

    def cell_heartbeat(self) -> int:
        """Cell heartbeat as last written."""
        return self._word(self.registers.cell_heartbeat)

    def groups_delivered(self) -> int:
        """Groups delivered on this pallet, as the cell wrote."""
        return self._word(self.registers.groups_delivered)

    def last_cycle_ms(self) -> int:
        """Last cycle time in ms, as the cell wrote."""
        return self._word(self.registers.last_cycle_ms)

    def cell_writes(self) -> int:
        """Number of writes by masters to the cell -> PLC block."""
        with self._lock:
            return self._writes

    def _word(self, address: int) -> int:
        with self._lock:
            return self._out[address - self.registers.output_start]

    def wait_until(self, predicate: Callable[[PlcSimulator], bool], timeout_s: float) -> None:
        """Block until `predicate(self)` holds, re-checked after every write by a master (thread mode only).

        Raises:
            TimeoutError: not within `timeout_s`.
            RuntimeError: called from the simulator's own loop (it would deadlock).
        """
        if self._thread is None or threading.current_thread() is self._thread:
            raise RuntimeError("wait_until needs the threaded simulator and another thread; use wait_until_async")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"PLC simulator condition not met within {timeout_s} s")
                self._cond.wait(remaining)

    async def wait_until_async(self, predicate: Callable[[PlcSimulator], bool], timeout_s: float) -> None:
        """Await until `predicate(self)` holds, re-checked after every write by a master.

        Raises:
            TimeoutError: not within `timeout_s`.
        """
        loop = asyncio.get_running_loop()
        event = asyncio.Event()
        entry = (loop, event)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            self._async_waiters.append(entry)
        try:
            while not predicate(self):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"PLC simulator condition not met within {timeout_s} s")
                event.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(remaining):
                        await event.wait()
        finally:
            with self._lock:
                self._async_waiters.remove(entry)

    # --- the Modbus side ------------------------------------------------------------------------------------

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> None:
        """pymodbus calls this on every access, before it reads or writes `current_registers`."""
        r = self.registers
        now = time.monotonic()
        with self._lock:
            if set_values:
                # Writes: only the cell -> PLC block is writable (the read-only flag refused the rest).
                for i, value in enumerate(set_values):
                    addr = address + i
                    if r.output_start <= addr < r.output_start + r.output_count:
                        self._out[addr - r.output_start] = int(value)
                self._writes += 1
                self._on_cell_write(now)
                self._cond.notify_all()
                waiters = list(self._async_waiters)
            else:
                self._reads += 1
                inputs = self._input_words(now)
                for i in range(count):
                    addr = address + i
                    if addr in inputs:
                        current_registers[addr - start_address] = inputs[addr]
                    elif r.output_start <= addr < r.output_start + r.output_count:
                        current_registers[addr - start_address] = self._out[addr - r.output_start]
                waiters = []
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # a waiter's loop that already closed
                loop.call_soon_threadsafe(event.set)

    def _on_cell_write(self, now: float) -> None:
        if self._cell_busy():
            self._start_req_t = None  # the cell took the start
        groups = self._out[self.registers.groups_delivered - self.registers.output_start]
        if groups > self._last_groups:
            self._outfeed_busy_until = now + self.outfeed_busy_s
        self._last_groups = groups


async def _call(fn: Callable[[], Any]) -> Any:
    return fn()


# --- the simulator in a process of its own ---------------------------------------------------------------------

#: Operator panel and line actions; `PlcSimulatorProcess.press` stamps each in the child just before it acts.
PANEL_ACTIONS = (
    "press_start",
    "press_cycle_stop",
    "press_reset",
    "press_halt",
    "release_halt",
    "open_safety",
    "close_safety",
    "load_pallet",
    "remove_pallet",
    "set_recipe",
    "block_outfeed",
)
_QUERIES = frozenset(
    {
        "commands",
        "status",
        "heartbeat",
        "input_words",
        "output_words",
        "outputs",
        "cell_outputs",
        "state_code",
        "fault_code",
        "cell_status",
        "cell_heartbeat",
        "groups_delivered",
        "last_cycle_ms",
        "cell_writes",
        "link_up",
        "drop_link",
        "freeze_heartbeat",
        "poke",
        "inject",
    }
)


def _serve_process(conn: Connection, kwargs: dict[str, Any]) -> None:
    """Child process: run a threaded `PlcSimulator` and answer the parent's requests until told to stop."""
    try:
        sim = PlcSimulator(**kwargs)
        sim.start()
    except Exception as exc:
        conn.send(("error", exc))
        return
    conn.send(("ready", sim.port))
    try:
        while True:
            if not conn.poll(1.0):
                continue
            name, args = conn.recv()
            if name == "stop":
                sim.stop()
                conn.send(("ok", None))
                return
            try:
                if name in PANEL_ACTIONS:
                    # "Set" is this moment: the register image is evaluated on read, so every read from here on
                    # sees the change (a latency measured from this stamp errs long, never short).
                    t_mono_ns, t_wall_ns = time.monotonic_ns(), time.time_ns()
                    result = getattr(sim, name)(*args)
                    conn.send(("ok", (result, t_mono_ns, t_wall_ns)))
                elif name in _QUERIES:
                    conn.send(("ok", getattr(sim, name)(*args)))
                else:
                    raise ValueError(f"PlcSimulatorProcess: no such request {name!r}")
            except Exception as exc:
                conn.send(("error", exc))
    except (EOFError, OSError):  # the parent went away: shut down
        sim.stop()


class PlcSimulatorProcess:
    """A `PlcSimulator` in a child process of its own; same constructor arguments.

    Why a process: the simulator answers every Modbus read from its event loop, and in the twin's process that
    loop waited for the GIL whenever the renderer or the UR emulator held it (round trips of 40-135 ms p99 under
    load made the tail of the halt latency, issue 9). The cell still reads and writes the registers over Modbus
    TCP; the twin's other parts (operator panel, fault scheduler, sim status) reach the simulator through a pipe:
    one request, one reply, the same method names. The panel buttons are the PLC's own inputs (wires on a real
    PLC), not registers a Modbus master may write, so they cannot go over Modbus without a path a real PLC
    does not have.

    Thread-safe: requests from several threads are serialised on the pipe.
    """

    def __init__(self, **kwargs: Any) -> None:
        self.kwargs = kwargs
        self.host: str = kwargs.get("host", "127.0.0.1")
        self.port: int = int(kwargs.get("port", 0))
        self._proc: Any = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()

    # --- running ---

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the child; returns when it listens (`port` is then the bound port).

        Raises:
            RuntimeError: already running, or the child did not come up within `timeout_s`.
            OSError, ValueError: the child's own error (a port in use, a bad argument), re-raised.
        """
        if self._proc is not None:
            raise RuntimeError("PlcSimulatorProcess already running")
        ctx = mp.get_context("spawn")  # the twin has threads: never fork it
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve_process, args=(child, dict(self.kwargs)), daemon=True, name="plc-sim")
        self._proc.start()
        child.close()
        self._conn = parent
        if not parent.poll(timeout_s):
            self._kill()
            raise RuntimeError(f"PLC simulator process did not start within {timeout_s} s")
        kind, value = parent.recv()
        if kind == "error":
            self._kill()
            raise value
        self.port = int(value)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the simulator and join the child. Idempotent."""
        if self._proc is None:
            return
        try:
            if self._proc.is_alive():
                with contextlib.suppress(TimeoutError, EOFError, OSError, RuntimeError):
                    self._request("stop", (), timeout_s)
        finally:
            self._proc.join(timeout_s)
            self._kill()
            if self._conn is not None:
                self._conn.close()
            self._proc = None
            self._conn = None

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()  # our own child, by handle
            self._proc.join(5.0)

    def pid(self) -> int | None:
        """The child's process id (None when not running)."""
        return None if self._proc is None else int(self._proc.pid)

    def __enter__(self) -> PlcSimulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _request(self, name: str, args: tuple[Any, ...], timeout_s: float = 5.0) -> Any:
        with self._lock:
            conn = self._conn
            if conn is None:
                raise RuntimeError("PLC simulator process is not running")
            conn.send((name, args))
            if not conn.poll(timeout_s):
                raise TimeoutError(f"PLC simulator process did not answer {name!r} within {timeout_s} s")
            kind, value = conn.recv()
        if kind == "error":
            raise value
        return value

    def call(self, name: str, *args: Any) -> Any:
        """Any getter or fault injection of `PlcSimulator` by name (panel actions: use `press`)."""
        return self._request(name, args)

    def press(self, action: str, *args: Any) -> tuple[Any, int, int]:
        """A panel or line action (`PANEL_ACTIONS`); (its result, monotonic ns, wall epoch ns) stamped in the
        child just before the register image changed.

        Raises:
            ValueError: not a panel action.
        """
        if action not in PANEL_ACTIONS:
            raise ValueError(f"{action!r} is not a panel action (one of {list(PANEL_ACTIONS)})")
        result, t_mono_ns, t_wall_ns = self._request(action, args)
        return result, int(t_mono_ns), int(t_wall_ns)

    # --- the PlcSimulator methods the twin uses, forwarded ---

    def press_start(self) -> bool:
        """Forwarded `PlcSimulator.press_start`."""
        return bool(self.press("press_start")[0])

    def press_cycle_stop(self) -> None:
        """Forwarded."""
        self.press("press_cycle_stop")

    def press_reset(self) -> None:
        """Forwarded."""
        self.press("press_reset")

    def press_halt(self) -> None:
        """Forwarded."""
        self.press("press_halt")

    def release_halt(self) -> None:
        """Forwarded."""
        self.press("release_halt")

    def open_safety(self) -> None:
        """Forwarded."""
        self.press("open_safety")

    def close_safety(self) -> None:
        """Forwarded."""
        self.press("close_safety")

    def load_pallet(self) -> None:
        """Forwarded."""
        self.press("load_pallet")

    def remove_pallet(self) -> None:
        """Forwarded."""
        self.press("remove_pallet")

    def set_recipe(self, recipe: int) -> None:
        """Forwarded."""
        self.press("set_recipe", recipe)

    def block_outfeed(self, blocked: bool = True) -> None:
        """Forwarded."""
        self.press("block_outfeed", blocked)

    def drop_link(self, duration_s: float) -> None:
        """Forwarded."""
        self.call("drop_link", duration_s)

    def freeze_heartbeat(self, duration_s: float) -> None:
        """Forwarded."""
        self.call("freeze_heartbeat", duration_s)

    def poke(self, address: int, word: int | None) -> None:
        """Forwarded."""
        self.call("poke", address, word)

    def inject(self, kind: str, duration_s: float) -> None:
        """Forwarded."""
        self.call("inject", kind, duration_s)

    def link_up(self) -> bool:
        """Forwarded."""
        return bool(self.call("link_up"))

    def commands(self) -> PlcCommand:
        """Forwarded."""
        return PlcCommand(self.call("commands"))

    def status(self) -> PlcStatus:
        """Forwarded."""
        return PlcStatus(self.call("status"))

    def heartbeat(self) -> int:
        """Forwarded."""
        return int(self.call("heartbeat"))

    def input_words(self) -> list[int]:
        """Forwarded."""
        return list(self.call("input_words"))

    def output_words(self) -> list[int]:
        """Forwarded."""
        return list(self.call("output_words"))

    def outputs(self) -> OutputImage:
        """Forwarded (decoded in the parent from the raw words, so an invalid word raises here)."""
        return decode_output_block(self.output_words(), self.kwargs.get("registers", RegisterMap()), self.fault_codes)

    @property
    def fault_codes(self) -> Collection[int] | None:
        """Fault codes `outputs()` accepts (None: any)."""
        codes: Collection[int] | None = self.kwargs.get("fault_codes")
        return codes

    def cell_outputs(self) -> PlcOutputs:
        """Forwarded."""
        return PlcOutputs.from_image(self.outputs())

    def state_code(self) -> int:
        """Forwarded."""
        return int(self.call("state_code"))

    def fault_code(self) -> int:
        """Forwarded."""
        return int(self.call("fault_code"))

    def cell_status(self) -> CellStatus:
        """Forwarded."""
        return self.outputs().status

    def cell_heartbeat(self) -> int:
        """Forwarded."""
        return int(self.call("cell_heartbeat"))

    def groups_delivered(self) -> int:
        """Forwarded."""
        return int(self.call("groups_delivered"))

    def last_cycle_ms(self) -> int:
        """Forwarded."""
        return int(self.call("last_cycle_ms"))

    def cell_writes(self) -> int:
        """Forwarded."""
        return int(self.call("cell_writes"))
