"""What the cell sees of the line PLC: an input sample, the outputs it writes, and the `CellPlc` protocol."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from cellctl.faults import CellFault

from .registers import CellStatus, OutputImage, PlcCommand, PlcStatus


@dataclass(frozen=True)
class PlcInputs:
    """One sample of the PLC -> cell registers, decoded.

    `reset_edge` and `new_pallet_edge` are rising edges latched by the driver since the last
    `consume_reset_edge()` / `consume_new_pallet_edge()`, so a pulse shorter than the daemon's reading interval
    is not lost. `t_s` is the `time.monotonic()` at which the read completed.
    """

    start: bool = False
    cycle_stop: bool = False
    reset: bool = False
    halt: bool = False
    safety_ok: bool = False
    pallet_present: bool = False
    outfeed_ready: bool = False
    new_pallet: bool = False
    heartbeat: int = 0
    recipe: int = 0
    reset_edge: bool = False
    new_pallet_edge: bool = False
    t_s: float = 0.0

    @property
    def commands(self) -> PlcCommand:
        """The command bits as a flag."""
        flags = PlcCommand(0)
        for bit, on in (
            (PlcCommand.START, self.start),
            (PlcCommand.CYCLE_STOP, self.cycle_stop),
            (PlcCommand.RESET, self.reset),
            (PlcCommand.HALT, self.halt),
        ):
            if on:
                flags |= bit
        return flags

    @property
    def status(self) -> PlcStatus:
        """The PLC status bits as a flag."""
        flags = PlcStatus(0)
        for bit, on in (
            (PlcStatus.SAFETY_OK, self.safety_ok),
            (PlcStatus.PALLET_PRESENT, self.pallet_present),
            (PlcStatus.OUTFEED_READY, self.outfeed_ready),
            (PlcStatus.NEW_PALLET, self.new_pallet),
        ):
            if on:
                flags |= bit
        return flags


@dataclass(frozen=True)
class PlcOutputs:
    """What the cell reports to the PLC (the heartbeat is the driver's, not part of this value)."""

    state_code: int = 0
    fault_code: int = 0
    ready: bool = False
    busy: bool = False
    holding_load: bool = False
    pallet_empty: bool = False
    reset_required: bool = False
    at_home: bool = False
    groups_delivered: int = 0
    last_cycle_ms: int = 0

    @property
    def status(self) -> CellStatus:
        """The cell status bits as a flag."""
        flags = CellStatus(0)
        for bit, on in (
            (CellStatus.READY, self.ready),
            (CellStatus.BUSY, self.busy),
            (CellStatus.HOLDING_LOAD, self.holding_load),
            (CellStatus.PALLET_EMPTY, self.pallet_empty),
            (CellStatus.RESET_REQUIRED, self.reset_required),
            (CellStatus.AT_HOME, self.at_home),
        ):
            if on:
                flags |= bit
        return flags

    def image(self, heartbeat: int) -> OutputImage:
        """The register image to write, with the driver's heartbeat."""
        return OutputImage(
            state_code=self.state_code,
            fault_code=self.fault_code,
            status=self.status,
            heartbeat=heartbeat,
            groups_delivered=self.groups_delivered,
            last_cycle_ms=self.last_cycle_ms,
        )

    @classmethod
    def from_image(cls, image: OutputImage) -> PlcOutputs:
        """The outputs a register image carries (the PLC's view)."""
        s = image.status
        return cls(
            state_code=image.state_code,
            fault_code=image.fault_code,
            ready=CellStatus.READY in s,
            busy=CellStatus.BUSY in s,
            holding_load=CellStatus.HOLDING_LOAD in s,
            pallet_empty=CellStatus.PALLET_EMPTY in s,
            reset_required=CellStatus.RESET_REQUIRED in s,
            at_home=CellStatus.AT_HOME in s,
            groups_delivered=image.groups_delivered,
            last_cycle_ms=image.last_cycle_ms,
        )


InputsCallback = Callable[[PlcInputs], None]
#: Called with the fault when the link goes bad (PlcLinkLost, PlcHeartbeatStale, PlcRegisterInvalid) and with
#: None when it is good again.
LinkCallback = Callable[[CellFault | None], None]


@runtime_checkable
class CellPlc(Protocol):
    """The line PLC as the daemon sees it: a polled input image, an output image, link supervision."""

    async def start(self) -> None:
        """Start polling. Never raises because the PLC is absent: `link_ok()` tells."""
        ...

    async def stop(self) -> None:
        """Stop polling and close the link."""
        ...

    def inputs(self) -> PlcInputs:
        """The latest sample.

        Raises:
            PlcLinkLost: no link, or no fresh sample.
            PlcHeartbeatStale: the PLC heartbeat did not change within the limit.
            PlcRegisterInvalid: the latest sample holds a value outside its meaning.
        """
        ...

    def link_ok(self) -> bool:
        """True when connected, the heartbeat is fresh and the last sample was valid."""
        ...

    def set_outputs(self, **fields: int | bool) -> None:
        """Change the outputs (`PlcOutputs` field names); written at the next poll cycle.

        Raises:
            TypeError: an unknown field.
            PlcRegisterInvalid: a value that does not fit its register.
        """
        ...

    def outputs(self) -> PlcOutputs:
        """The outputs as last set."""
        ...

    def subscribe(self, callback: InputsCallback) -> Callable[[], None]:
        """Call `callback(sample)` from the poll task after every successful read; returns an unsubscribe."""
        ...

    def subscribe_link(self, callback: LinkCallback) -> Callable[[], None]:
        """Call `callback(fault | None)` from the poll task when the link state changes; returns an unsubscribe."""
        ...

    async def wait_for(self, predicate: Callable[[PlcInputs], bool], timeout_s: float) -> PlcInputs:
        """The first sample (the latest included) for which `predicate` holds.

        Raises:
            TimeoutError: not within `timeout_s`.
            PlcLinkLost, PlcHeartbeatStale, PlcRegisterInvalid: the link went bad while waiting.
        """
        ...

    def consume_reset_edge(self) -> bool:
        """True once per RESET rising edge seen since the last call."""
        ...

    def consume_new_pallet_edge(self) -> bool:
        """True once per NEW_PALLET rising edge seen since the last call."""
        ...
