"""What the daemon and the state handlers share: the devices, the context that outlives a state, the handler base.

Kept below `cellctl.daemon` so that `states` can use it without importing the loop that runs them.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from cellctl import logs
from cellctl.fsm import State
from cellctl.persist import CellMemory, StateStore
from cellctl.settings import Settings


@dataclass
class Devices:
    """The drivers the daemon owns (their Protocols live in `drivers/*/interface.py`)."""

    robot: Any
    plc: Any
    cameras: dict[str, Any]
    ptu: Any
    laser: Any
    tof: Any | None = None

    async def close(self) -> None:
        """Close every device; secondary failures are logged, not raised."""
        log = logs.get_logger("cellctl.daemon")
        for name, closer in (
            ("laser", getattr(self.laser, "off", None)),
            ("ptu", getattr(self.ptu, "close", None)),
            ("robot", getattr(self.robot, "close", None)),
            ("plc", getattr(self.plc, "stop", None)),
        ):
            if closer is None:
                continue
            try:
                async with asyncio.timeout(5.0):
                    await closer()
            except Exception as exc:
                log.warning("close failed", device=name, error=repr(exc))
        for cam in self.cameras.values():
            closer = getattr(cam, "close", None)
            if closer is not None:
                with contextlib.suppress(Exception):
                    await closer()
        if self.tof is not None and getattr(self.tof, "close", None) is not None:
            with contextlib.suppress(Exception):
                await self.tof.close()


@dataclass
class CellContext:
    """What outlives one state: settings, devices, recorder, persisted memory and the cycle's results."""

    settings: Settings
    devices: Devices
    recorder: Any
    store: StateStore
    memory: CellMemory
    recipe_name: str = ""
    recipe: Any = None
    # what the states find out, per pallet and per cycle
    survey: Any = None
    groups_left: int | None = None
    samples: Any = None
    csm: Any = None
    scan: Any = None
    scan_shift: int = 0
    corner: Any = None
    gap: Any = None
    insert_plan: Any = None
    holding_load: bool = False
    cycle_stop_requested: bool = False
    pallet_empty: bool = False
    resample_needed: bool = True
    group_index: int = 0
    cycle_id: str = ""
    cycle_started_s: float = 0.0
    motion_s: float = 0.0
    vision_s: float = 0.0
    retries: dict[str, int] = field(default_factory=dict)
    scratch: dict[str, Any] = field(default_factory=dict)

    def new_cycle(self) -> None:
        """Start bookkeeping for the next group."""
        self.group_index = self.memory.groups_delivered
        self.cycle_id = f"{self.memory.pallet_id}-{self.group_index}-{uuid.uuid4().hex[:6]}"
        self.cycle_started_s = time.monotonic()
        self.motion_s = 0.0
        self.vision_s = 0.0
        self.scan = self.corner = self.gap = self.insert_plan = None
        self.scan_shift = 0
        self.retries.clear()
        logs.bind_context(group=self.group_index, cycle_id=self.cycle_id)
        if self.recorder is not None:
            self.recorder.set_context(group_index=self.group_index, cycle_id=self.cycle_id)

    def decision(self, name: str, inputs: dict[str, Any], outcome: dict[str, Any], reason: str = "") -> None:
        """Record a decision (what, from which inputs, why) to MCAP and the log."""
        logs.get_logger("cellctl.decision").info(name, outcome=outcome, reason=reason)
        if self.recorder is not None:
            self.recorder.decision(name, inputs, outcome, reason, group_index=self.group_index, cycle_id=self.cycle_id)


class StateHandler:
    """One state's work. `run` returns the trigger to fire; it raises a `CellFault` when it cannot go on."""

    state: State
    timeout_s: float = 60.0

    async def run(self, ctx: CellContext) -> str:  # pragma: no cover - abstract
        raise NotImplementedError
