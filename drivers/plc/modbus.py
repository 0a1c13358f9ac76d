"""`ModbusCellPlc`: the line PLC over Modbus TCP on pymodbus 3.16's asyncio client.

One poll task owns the link. Each cycle it reads the PLC -> cell block with one request, decodes it, latches
edges, supervises the PLC heartbeat, hands the sample to subscribers, then writes the cell -> PLC block with
one request (the cell heartbeat is incremented every cycle). Cycles are scheduled on absolute deadlines, so the
period does not drift with the round-trip time; an overrun skips to the next deadline instead of bursting.

Reconnecting is ours: pymodbus' own reconnect is disabled (``reconnect_delay=0``, ``retries=0``) because it does
not retry a first connect and hides the link state. Any failed request, unanswered request or connection closed
by the PLC makes the link lost at once (PlcLinkLost); the client is discarded and a new one connects with
exponential back-off between `reconnect_backoff_s` bounds. No policy lives here: the daemon decides what a
fault means.

All methods must be called from the event loop that ran `start()`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import time
from collections.abc import Awaitable, Callable, Collection
from dataclasses import dataclass
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException
from pymodbus.pdu import ModbusPDU

from cellctl.faults import CellFault, PlcHeartbeatStale, PlcLinkLost, PlcRegisterInvalid

from .interface import InputsCallback, LinkCallback, PlcInputs, PlcOutputs
from .registers import PlcCommand, PlcStatus, RegisterMap, decode_input_block, encode_output_block
from .supervision import HeartbeatMonitor, RisingEdgeLatch


@dataclass(frozen=True)
class PollStats:
    """Counters and the latest timings of the poll task (for benchmarks and diagnostics)."""

    cycles: int = 0
    connects: int = 0
    connect_failures: int = 0
    link_losses: int = 0
    overruns: int = 0
    last_read_rtt_s: float = 0.0
    last_write_rtt_s: float = 0.0


class _LinkError(Exception):
    """Internal: the current connection is unusable."""


class ModbusCellPlc:
    """The line PLC over Modbus TCP (implements `CellPlc`).

    Args:
        host: PLC address.
        port: Modbus TCP port.
        unit_id: Modbus device id (unit identifier) of the PLC.
        registers: register map.
        poll_period_s: poll cycle period.
        heartbeat_timeout_s: the PLC heartbeat may stay unchanged this long before PlcHeartbeatStale; also the
            age beyond which the latest sample counts as no sample (PlcLinkLost).
        connect_timeout_s: limit of one connect attempt.
        reconnect_backoff_s: (first, max) delay between connect attempts; doubles after each failure.
        request_timeout_s: a read or write unanswered this long makes the link lost.
        recipes: known recipe numbers; a recipe register outside them is PlcRegisterInvalid. None accepts any.

    Raises:
        ValueError: a non-positive period or timeout, or inconsistent back-off bounds.
    """

    def __init__(
        self,
        host: str,
        port: int = 502,
        unit_id: int = 1,
        registers: RegisterMap = RegisterMap(),
        poll_period_s: float = 0.010,
        heartbeat_timeout_s: float = 0.5,
        connect_timeout_s: float = 1.0,
        reconnect_backoff_s: tuple[float, float] = (0.1, 2.0),
        *,
        request_timeout_s: float = 0.25,
        recipes: Collection[int] | None = None,
    ) -> None:
        for name, value in (
            ("poll_period_s", poll_period_s),
            ("heartbeat_timeout_s", heartbeat_timeout_s),
            ("connect_timeout_s", connect_timeout_s),
            ("request_timeout_s", request_timeout_s),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        lo, hi = reconnect_backoff_s
        if not 0 < lo <= hi:
            raise ValueError(f"reconnect_backoff_s must be 0 < first <= max, got {reconnect_backoff_s!r}")
        if not 0 <= unit_id <= 255:
            raise ValueError(f"unit_id must be in 0..255, got {unit_id!r}")
        if heartbeat_timeout_s <= poll_period_s:
            raise ValueError(f"heartbeat_timeout_s ({heartbeat_timeout_s}) must exceed poll_period_s ({poll_period_s})")
        self.host = host
        self.port = port
        self.unit_id = unit_id
        self.registers = registers
        self.poll_period_s = poll_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.reconnect_backoff_s = (lo, hi)
        self.request_timeout_s = request_timeout_s
        self.recipes = recipes

        self._client: AsyncModbusTcpClient | None = None
        self._task: asyncio.Task[None] | None = None
        self._task_error: BaseException | None = None
        self._first_attempt: asyncio.Event | None = None
        self._inflight: asyncio.Future[ModbusPDU] | None = None
        self._stopping = False
        self._conn_lost = False

        self._outputs = PlcOutputs()
        self._out_heartbeat = 0
        self._latest: PlcInputs | None = None
        self._fault: CellFault | None = PlcLinkLost("PLC link not started", host=host, port=port)
        self._heartbeat = HeartbeatMonitor(heartbeat_timeout_s)
        self._reset_edge = RisingEdgeLatch()
        self._new_pallet_edge = RisingEdgeLatch()
        self._subs: list[InputsCallback] = []
        self._link_subs: list[LinkCallback] = []
        self._waiters: set[asyncio.Future[None]] = set()
        self._stats = PollStats()
        self._watches: list[Any] = []

    # --- lifecycle ------------------------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the poll task and wait for the first connect attempt (at most `connect_timeout_s`).

        Never raises because the PLC is absent; `link_ok()` and `inputs()` tell, and the task keeps retrying.

        Raises:
            RuntimeError: already started.
        """
        if self._task is not None:
            raise RuntimeError("ModbusCellPlc already started")
        self._task_error = None
        self._stopping = False
        self._first_attempt = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"plc-poll {self.host}:{self.port}")
        self._task.add_done_callback(self._task_done)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self.connect_timeout_s + self.request_timeout_s):
                await self._first_attempt.wait()

    async def stop(self) -> None:
        """Stop polling and close the link. Idempotent.

        Raises:
            BaseException: whatever ended the poll task abnormally (an exception from a subscriber).
        """
        for watch in list(self._watches):
            watch.stop()
        self._watches.clear()
        task, self._task = self._task, None
        self._stopping = True
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._stopping = False
        self._close_client()
        # Let the transport's close callbacks run so the socket is really gone when stop() returns.
        await asyncio.sleep(0)
        self._set_fault(PlcLinkLost("PLC link stopped", host=self.host, port=self.port))
        self._wake()
        err, self._task_error = self._task_error, None
        if err is not None:
            raise err

    def _task_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            self._task_error = task.exception()
            self._close_client()
            self._set_fault(PlcLinkLost(f"PLC poll task failed: {self._task_error!r}", host=self.host, port=self.port))
            self._wake()

    # --- the CellPlc API ------------------------------------------------------------------------------------

    def inputs(self) -> PlcInputs:
        """The latest sample, with the edge latches as they are now.

        Raises:
            PlcLinkLost: not connected, no sample yet, the latest sample older than `heartbeat_timeout_s`, or the
                poll task failed.
            PlcHeartbeatStale: the PLC heartbeat did not change within `heartbeat_timeout_s`.
            PlcRegisterInvalid: the latest read held a value outside its meaning.
        """
        if self._fault is not None:
            f = self._fault
            raise type(f)(f.message, **f.context)
        if self._latest is None:
            raise PlcLinkLost("no sample from the PLC yet", host=self.host, port=self.port)
        age = time.monotonic() - self._latest.t_s
        if age > self.heartbeat_timeout_s:
            raise PlcLinkLost(
                f"latest PLC sample is {age:.3f} s old (limit {self.heartbeat_timeout_s} s): poll stalled",
                age_s=age,
                host=self.host,
                port=self.port,
            )
        return dataclasses.replace(
            self._latest, reset_edge=self._reset_edge.latched, new_pallet_edge=self._new_pallet_edge.latched
        )

    def link_ok(self) -> bool:
        """True when connected, the PLC heartbeat is fresh and the latest sample was valid and recent."""
        try:
            self.inputs()
        except CellFault:
            return False
        return True

    def link_fault(self) -> CellFault | None:
        """The fault that makes the link bad now, or None."""
        try:
            self.inputs()
        except CellFault as exc:
            return exc
        return None

    def set_outputs(self, **fields: int | bool) -> None:
        """Change some outputs (`PlcOutputs` field names); written at the next poll cycle.

        Raises:
            TypeError: an unknown field name.
            PlcRegisterInvalid: a value that does not fit its register (checked now, not at the write).
        """
        unknown = set(fields) - {f.name for f in dataclasses.fields(PlcOutputs)}
        if unknown:
            raise TypeError(f"unknown PLC output field(s): {sorted(unknown)}")
        new = dataclasses.replace(self._outputs, **fields)  # type: ignore[arg-type]
        encode_output_block(new.image(0), self.registers)  # raises before anything changes
        self._outputs = new

    def outputs(self) -> PlcOutputs:
        """The outputs as last set."""
        return self._outputs

    def subscribe(self, callback: InputsCallback) -> Callable[[], None]:
        """Call `callback(sample)` from the poll task after every valid read; returns the unsubscribe function.

        Callbacks run inside the poll cycle: keep them short and non-blocking. An exception from one ends the
        poll task (the link becomes lost, `stop()` re-raises it).
        """
        self._subs.append(callback)
        return lambda: self._subs.remove(callback) if callback in self._subs else None

    def subscribe_link(self, callback: LinkCallback) -> Callable[[], None]:
        """Call `callback(fault)` when the link goes bad and `callback(None)` when it is good again."""
        self._link_subs.append(callback)
        return lambda: self._link_subs.remove(callback) if callback in self._link_subs else None

    async def wait_for(self, predicate: Callable[[PlcInputs], bool], timeout_s: float) -> PlcInputs:
        """The first sample (the latest included) for which `predicate` holds.

        Raises:
            TimeoutError: no such sample within `timeout_s`.
            PlcLinkLost, PlcHeartbeatStale, PlcRegisterInvalid: the link is or goes bad while waiting.
        """
        deadline = time.monotonic() + timeout_s
        loop = asyncio.get_running_loop()
        while True:
            sample = self.inputs()
            if predicate(sample):
                return sample
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"PLC condition not met within {timeout_s} s")
            fut: asyncio.Future[None] = loop.create_future()
            self._waiters.add(fut)
            try:
                async with asyncio.timeout(remaining):
                    await fut
            except TimeoutError:
                raise TimeoutError(f"PLC condition not met within {timeout_s} s") from None
            finally:
                self._waiters.discard(fut)

    def watch_halt(
        self, on_trip: Callable[[str, dict[str, int]], None], period_s: float = 0.002, nice: int | None = None
    ) -> Callable[[], None]:
        """Watch HALT and SAFETY_OK on a short poll of their own (`HaltWatch`: a thread, a second connection).

        `on_trip("halt" | "safety_lost", timing)` is called from that thread when HALT rises or SAFETY_OK falls, without
        waiting for the event loop; the main poll still reports both as samples. Returns the function that
        stops the watch (also stopped by `stop()`).
        """
        from .halt_watch import HaltWatch

        watch = HaltWatch(self.host, self.port, self.unit_id, self.registers, on_trip, period_s=period_s, nice=nice)
        watch.start()
        self._watches.append(watch)

        def stop() -> None:
            watch.stop()
            if watch in self._watches:
                self._watches.remove(watch)

        return stop

    def consume_reset_edge(self) -> bool:
        """True once per RESET rising edge seen since the last call."""
        return self._reset_edge.consume()

    def consume_new_pallet_edge(self) -> bool:
        """True once per NEW_PALLET rising edge seen since the last call."""
        return self._new_pallet_edge.consume()

    def stats(self) -> PollStats:
        """Poll counters and the latest round-trip times."""
        return self._stats

    # --- the poll task --------------------------------------------------------------------------------------

    async def _run(self) -> None:
        lo, hi = self.reconnect_backoff_s
        backoff = lo
        try:
            while not self._stopping:
                if not await self._connect():
                    self._notify_first_attempt()
                    await asyncio.sleep(backoff)
                    backoff = min(2 * backoff, hi)
                    continue
                backoff = lo
                try:
                    await self._cycle_forever()
                except _LinkError as exc:
                    self._close_client()
                    self._stats = dataclasses.replace(self._stats, link_losses=self._stats.link_losses + 1)
                    self._set_fault(PlcLinkLost(f"PLC link lost: {exc}", host=self.host, port=self.port))
                    self._notify_first_attempt()
                    self._wake()
                    # The first reconnect comes after the shortest back-off: a PLC that just reset the
                    # connection is usually back at once, one that went away gets the doubling delays.
                    await asyncio.sleep(backoff)
        finally:
            self._close_client()

    def _notify_first_attempt(self) -> None:
        if self._first_attempt is not None:
            self._first_attempt.set()

    async def _connect(self) -> bool:
        self._conn_lost = False
        client = AsyncModbusTcpClient(
            self.host,
            port=self.port,
            timeout=self.connect_timeout_s,
            retries=0,
            reconnect_delay=0,  # 0 disables pymodbus' own reconnect: the back-off is ours
            name=f"plc {self.host}:{self.port}",
            trace_connect=self._on_trace_connect,
        )
        try:
            async with asyncio.timeout(self.connect_timeout_s):
                ok = await client.connect()
        except (TimeoutError, OSError, ModbusException):
            ok = False
        if not ok or not client.connected:
            client.close()
            self._stats = dataclasses.replace(self._stats, connect_failures=self._stats.connect_failures + 1)
            self._set_fault(
                PlcLinkLost(f"cannot connect to the PLC at {self.host}:{self.port}", host=self.host, port=self.port)
            )
            self._wake()
            return False
        self._client = client
        self._stats = dataclasses.replace(self._stats, connects=self._stats.connects + 1)
        # A new connection starts new baselines: a level seen first after a reconnect is not an edge, and the
        # heartbeat gets a full timeout to move.
        self._heartbeat.rebase()
        self._reset_edge.rebase()
        self._new_pallet_edge.rebase()
        return True

    def _on_trace_connect(self, connected: bool) -> None:
        # pymodbus reports a peer-closed connection here but leaves the pending request to its timeout; cancel it
        # so a dropped link is seen at once.
        if not connected:
            self._conn_lost = True
            if self._inflight is not None and not self._inflight.done():
                self._inflight.cancel()

    def _close_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    async def _request(self, what: str, call: Callable[[], Awaitable[ModbusPDU]]) -> ModbusPDU:
        try:
            # pymodbus raises ConnectionException synchronously when the transport is already gone.
            task: asyncio.Future[ModbusPDU] = asyncio.ensure_future(call())
        except (ModbusException, OSError) as exc:
            raise _LinkError(f"{what}: {exc}") from exc
        self._inflight = task
        try:
            async with asyncio.timeout(self.request_timeout_s):
                return await task
        except TimeoutError:
            raise _LinkError(f"{what}: no answer within {self.request_timeout_s} s") from None
        except asyncio.CancelledError:
            current = asyncio.current_task()
            if task.cancelled() and self._conn_lost and (current is None or not current.cancelling()):
                raise _LinkError(f"{what}: connection closed by the PLC") from None
            raise
        except (ModbusException, OSError) as exc:
            raise _LinkError(f"{what}: {exc}") from exc
        finally:
            self._inflight = None

    async def _cycle_forever(self) -> None:
        r = self.registers
        period = self.poll_period_s
        read_what = f"read of registers {r.input_start}..{r.input_start + r.input_count - 1}"
        write_what = f"write of registers {r.output_start}..{r.output_start + r.output_count - 1}"
        write_fault: CellFault | None = None
        next_t = time.monotonic()
        while not self._stopping:
            client = self._client
            if client is None or not client.connected or self._conn_lost:
                raise _LinkError("connection closed by the PLC")
            t0 = time.monotonic()
            rr = await self._request(
                read_what,
                functools.partial(
                    client.read_holding_registers, r.input_start, count=r.input_count, device_id=self.unit_id
                ),
            )
            t1 = time.monotonic()
            sample, read_fault = self._on_read(rr, t1, read_what)
            self._set_fault(read_fault or write_fault)
            if sample is not None:
                for callback in list(self._subs):
                    callback(sample)
            self._wake()
            self._notify_first_attempt()

            self._out_heartbeat = (self._out_heartbeat + 1) & 0xFFFF
            words = encode_output_block(self._outputs.image(self._out_heartbeat), r)
            wr = await self._request(
                write_what, functools.partial(client.write_registers, r.output_start, words, device_id=self.unit_id)
            )
            t2 = time.monotonic()
            if wr.isError():
                write_fault = PlcRegisterInvalid(
                    f"PLC refused the {write_what} (Modbus exception {getattr(wr, 'exception_code', '?')})",
                    address=r.output_start,
                )
            else:
                write_fault = None
            self._set_fault(read_fault or write_fault)
            self._stats = dataclasses.replace(
                self._stats, cycles=self._stats.cycles + 1, last_read_rtt_s=t1 - t0, last_write_rtt_s=t2 - t1
            )

            next_t += period
            now = time.monotonic()
            if next_t <= now:
                # Overrun: skip the missed deadlines rather than bursting to catch up.
                self._stats = dataclasses.replace(self._stats, overruns=self._stats.overruns + 1)
                next_t = now + period
            await asyncio.sleep(next_t - now)

    def _on_read(self, rr: ModbusPDU, t_s: float, what: str) -> tuple[PlcInputs | None, CellFault | None]:
        """Decode a read: the new sample (None if invalid) and the fault it shows (invalid, stale) or None."""
        r = self.registers
        if rr.isError():
            return None, PlcRegisterInvalid(
                f"PLC refused the {what} (Modbus exception {getattr(rr, 'exception_code', '?')})",
                address=r.input_start,
            )
        try:
            image = decode_input_block(list(rr.registers)[: r.input_count], r, self.recipes)
        except PlcRegisterInvalid as exc:
            return None, exc

        age = self._heartbeat.update(image.heartbeat, t_s)
        reset = PlcCommand.RESET in image.commands
        new_pallet = PlcStatus.NEW_PALLET in image.status
        reset_edge = self._reset_edge.update(reset)
        new_pallet_edge = self._new_pallet_edge.update(new_pallet)

        c, s = image.commands, image.status
        sample = PlcInputs(
            start=PlcCommand.START in c,
            cycle_stop=PlcCommand.CYCLE_STOP in c,
            reset=reset,
            halt=PlcCommand.HALT in c,
            safety_ok=PlcStatus.SAFETY_OK in s,
            pallet_present=PlcStatus.PALLET_PRESENT in s,
            outfeed_ready=PlcStatus.OUTFEED_READY in s,
            new_pallet=new_pallet,
            heartbeat=image.heartbeat,
            recipe=image.recipe,
            reset_edge=reset_edge,
            new_pallet_edge=new_pallet_edge,
            t_s=t_s,
        )
        self._latest = sample
        if self._heartbeat.stale(t_s):
            return sample, PlcHeartbeatStale(
                f"PLC heartbeat (register {r.plc_heartbeat}) stuck at {image.heartbeat} for {age:.3f} s"
                f" (limit {self.heartbeat_timeout_s} s)",
                register="plc_heartbeat",
                address=r.plc_heartbeat,
                age_s=age,
            )
        return sample, None

    def _set_fault(self, fault: CellFault | None) -> None:
        old = self._fault
        self._fault = fault
        changed = (old is None) != (fault is None) or (
            old is not None and fault is not None and (type(old) is not type(fault) or old.message != fault.message)
        )
        # Stale-heartbeat messages carry the growing age; report a change of kind, not every new age.
        if changed and isinstance(old, PlcHeartbeatStale) and isinstance(fault, PlcHeartbeatStale):
            changed = False
        if changed:
            for callback in list(self._link_subs):
                callback(fault)

    def _wake(self) -> None:
        for fut in self._waiters:
            if not fut.done():
                fut.set_result(None)
