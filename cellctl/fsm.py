"""The cell's state table (DESIGN.md section 3) on `transitions`.

One explicit table, `auto_transitions=False` (no `to_<state>` shortcuts a bug could fire), queued triggers
(a trigger fired from a callback runs after the current transition), and a flat `AsyncMachine`: the
hierarchical machines treat `_` in state names as a nesting separator.

Guards for the PLC conditions are methods of `CellModel` that ask a `Guards` object, which the daemon
implements from the latest PLC sample and robot state. A refused trigger (not in the table for the current
state) raises `transitions.MachineError`; a trigger whose guard fails returns False and leaves the state alone.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol

from transitions import MachineError
from transitions.extensions.asyncio import AsyncMachine

__all__ = ["TRANSITIONS", "TRIGGERS", "CellModel", "Guards", "MachineError", "State", "build_machine", "mermaid"]


class State(enum.IntEnum):
    """The cell's states. The value is the state code written to PLC register 100 (0 = no cell running)."""

    BOOT = 1
    IDLE = 2
    HOME = 3
    SURVEY = 4
    SAMPLE = 5
    CALIBRATE_CSM = 6
    LASER_SCAN = 7
    FIT_CORNER = 8
    LOCATE_GAP = 9
    INSERT = 10
    PRESS = 11
    LIFT = 12
    PLACE = 13
    FAULT = 14

    @property
    def label(self) -> str:
        """The state's name as in DESIGN.md (`calibrate_csm`)."""
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> State:
        """The state with this lower-case name."""
        return cls[label.upper()]


@dataclass(frozen=True)
class Transition:
    """One row of the state table."""

    trigger: str
    source: str  # a state label or "*" for any state
    dest: str
    conditions: tuple[str, ...] = ()
    unless: tuple[str, ...] = ()
    note: str = ""


# The table of DESIGN.md section 3. Rows with the same trigger and source are tried in order: the first whose
# guards pass wins (so `placed` goes home on a cycle stop, re-samples when the target left the CSM model's
# region, and otherwise scans the next layer).
TRANSITIONS: tuple[Transition, ...] = (
    Transition("ready", "boot", "idle", note="drivers connected, self-check passed"),
    Transition("start", "idle", "home", conditions=("start_permitted",), note="START, SAFETY_OK, PALLET_PRESENT"),
    Transition("homed", "home", "survey", note="robot at home, tool empty"),
    Transition("parked", "home", "idle", note="after cycle stop or empty pallet"),
    Transition("surveyed", "survey", "sample", note="ToF workspace found (skipped when no ToF)"),
    Transition("emptied", "survey", "home", note="no group left on the pallet (extension of the table)"),
    Transition("sampled", "sample", "calibrate_csm", note="tool cues observed near the next target"),
    Transition("calibrated", "calibrate_csm", "laser_scan", note="view parameters within limits"),
    Transition("resample", "calibrate_csm", "sample", note="model not good enough: fresh samples (extension)"),
    Transition("scanned", "laser_scan", "fit_corner", note="spots detected, matched, located"),
    Transition("corner_found", "fit_corner", "locate_gap", note="perpendicularity check passed"),
    Transition("rescan", "fit_corner", "laser_scan", note="diagnosis failed, PTU shifted"),
    Transition("rescan", "locate_gap", "laser_scan", note="diagnosis failed, PTU shifted"),
    Transition("gap_found", "locate_gap", "insert", note="gap verified two ways"),
    Transition("inserted", "insert", "press", note="finger in the gap, no contact"),
    Transition("pressed", "press", "lift", note="actuator feedback confirmed"),
    Transition("lifted", "lift", "place", note="load held"),
    Transition("placed", "place", "home", conditions=("home_required",), note="cycle stop or empty pallet"),
    Transition("placed", "place", "sample", conditions=("resample_required",), note="target left the CSM region"),
    Transition("placed", "place", "laser_scan", note="next layer"),
    Transition("fault", "*", "fault", note="daemon's catch point; robot stopped first"),
    Transition("halt", "*", "fault", note="PLC HALT or SAFETY_OK lost: immediate robot stop"),
    Transition(
        "reset",
        "fault",
        "home",
        conditions=("reset_permitted",),
        note="RESET edge, SAFETY_OK, robot known, tool empty",
    ),
)

TRIGGERS: tuple[str, ...] = tuple(dict.fromkeys(t.trigger for t in TRANSITIONS))


class Guards(Protocol):
    """What the guards ask; the daemon answers from the latest PLC sample and robot state."""

    def may_start(self) -> bool: ...  # START set, SAFETY_OK, PALLET_PRESENT, no HALT
    def may_reset(self) -> bool: ...  # RESET edge seen, SAFETY_OK, robot state known, tool empty, no HALT
    def must_go_home(self) -> bool: ...  # CYCLE_STOP requested or pallet empty
    def must_resample(self) -> bool: ...  # the next target lies outside the CSM model's region


class _AllowAll:
    def may_start(self) -> bool:
        return True

    def may_reset(self) -> bool:
        return True

    def must_go_home(self) -> bool:
        return False

    def must_resample(self) -> bool:
        return False


class CellModel:
    """The model `transitions` decorates: holds the current state and answers guards through `guards`."""

    state: str

    def __init__(self, guards: Guards | None = None) -> None:
        self.guards: Guards = guards or _AllowAll()
        self.transitions_done = 0
        self.on_change: Any = None  # optional callable(source_label, dest_label, trigger), after each transition

    def _after_state_change(self, event: Any) -> None:
        self.transitions_done += 1
        if self.on_change is not None:
            self.on_change(event.transition.source, event.transition.dest, event.event.name)

    # Guards, called by transitions with the EventData (send_event=True). Not named `may_<trigger>`:
    # transitions adds those helpers to the model itself.
    def start_permitted(self, event: Any = None) -> bool:
        return self.guards.may_start()

    def reset_permitted(self, event: Any = None) -> bool:
        return self.guards.may_reset()

    def home_required(self, event: Any = None) -> bool:
        return self.guards.must_go_home()

    def resample_required(self, event: Any = None) -> bool:
        return self.guards.must_resample()

    @property
    def current(self) -> State:
        """The current state as an enum."""
        return State.from_label(self.state)

    async def fire(self, trigger: str) -> bool:
        """Fire a trigger by name.

        Returns:
            True when the transition happened, False when a guard refused it.

        Raises:
            MachineError: the trigger is not allowed in the current state.
        """
        # With queued=True the trigger's own return value is True even when a guard refused, so count the
        # transitions that really happened instead.
        before = self.transitions_done
        await getattr(self, trigger)()
        return self.transitions_done > before


def _table_dicts(machine_kind: str = "async") -> list[dict[str, Any]]:
    rows = []
    for t in TRANSITIONS:
        row: dict[str, Any] = {"trigger": t.trigger, "source": t.source, "dest": t.dest}
        if t.conditions:
            row["conditions"] = list(t.conditions)
        if t.unless:
            row["unless"] = list(t.unless)
        rows.append(row)
    return rows


def build_machine(model: CellModel, initial: State = State.BOOT, **callbacks: Any) -> AsyncMachine:
    """The cell's machine on `model`, starting in `initial`.

    Args:
        model: the CellModel to decorate (it gets `state` and one coroutine method per trigger).
        initial: the first state; a restarted daemon always begins in BOOT.
        **callbacks: extra AsyncMachine keywords (set `model.on_change` to hear about every transition).
    """
    return AsyncMachine(
        model=model,
        states=[s.label for s in State],
        transitions=_table_dicts(),
        initial=initial.label,
        auto_transitions=False,
        queued=True,
        send_event=True,
        ignore_invalid_triggers=False,
        after_state_change="_after_state_change",
        **callbacks,
    )


def mermaid() -> str:
    """The state table as Mermaid `stateDiagram-v2` text, with guard names on the edges."""
    lines = ["stateDiagram-v2", f"    [*] --> {State.BOOT.label}"]
    for t in TRANSITIONS:
        label = t.trigger + (f" [{' and '.join(t.conditions)}]" if t.conditions else "")
        if t.source == "*":
            lines.append(f"    %% any state --> {t.dest}: {label}")
            continue
        lines.append(f"    {t.source} --> {t.dest}: {label}")
    for trig in ("fault", "halt"):
        for s in State:
            if s is not State.FAULT:
                lines.append(f"    {s.label} --> fault: {trig}")
    return "\n".join(lines) + "\n"
